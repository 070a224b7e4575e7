"""RoboticSequence's section of the report: its warnings, the forward-transfer references and
tables, the forgetting table, and the figures of every setting (the numbers are
:mod:`~forgetting_bench.testbeds.robotic.report`'s)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from forgetting_bench.report import figures
from forgetting_bench.report.page import figure_block, table_block
from forgetting_bench.report.results import Results
from forgetting_bench.report.tables import interval_table
from forgetting_bench.testbeds.robotic import figures as robotic_figures
from forgetting_bench.testbeds.robotic import report as robotic


def section(results: Results, out: Path) -> list[str]:
    """The RoboticSequence section: its warnings, then (with robotic cells whose sequence can
    be read) its tables and figures."""
    settings = robotic.find_settings(results)
    heading = ["## RoboticSequence (FPC §3)", "", *_warnings(results, settings)]
    if not settings:
        return heading if len(heading) > 2 else []
    lines = [
        *heading,
        "Success of the whole sequence and of each stage evaluated on its own (the env started "
        "at that stage), mean over seeds with 90% bootstrap CIs. The whole sequence's success is "
        "FPC's, the fraction of its stages solved (mean over episodes); the fraction of episodes "
        "that solved every stage is shown beside it. Forward transfer is against each setting's "
        "`scratch` reference (below): (AUC − AUC_scratch) / (1 − AUC_scratch) of success over "
        "fine-tuning; 0 is no better than training from scratch, 1 is solved from the start, "
        "negative is worse than scratch, — is no reference to compare with.",
        "",
    ]
    transfer = robotic.sequence_transfer_table(results, settings)
    per_stage = robotic.stage_transfer_table(results, settings)
    if any(s.reference is not None for s in settings):
        lines += _transfer_blocks(settings, transfer, per_stage, out)
    else:
        lines += [
            "No setting has a `scratch` reference (a `scratch` run on the same sequence that "
            "differs from it only in parameters a scratch run does not depend on): forward "
            "transfer is not computed; run `scratch` too.",
            "",
        ]
    forgetting = robotic.forgetting_table(results, settings)
    if len(forgetting):
        lines += [
            "### Forgetting of the pre-trained stages",
            "",
            "Each pre-trained stage evaluated on its own: its success right after pre-training "
            "(for `scratch`, of the fresh network), its mean over fine-tuning and its largest "
            "drop below that starting level.",
            "",
            *table_block(
                interval_table(forgetting, "setting", "method"), out, "robotic_forgetting"
            ),
        ]
    fpc = transfer[transfer["quantity"] == "success"]
    for index, setting in enumerate(settings):
        lines += _setting_figures(results, setting, index, fpc, per_stage, out)
    return lines


def _warnings(results: Results, settings: list[robotic.Setting]) -> list[str]:
    """How the robotic cells were read (sequences not recorded, cells left out) and the settings
    without a forward-transfer reference, as a list (nothing when all is well)."""
    lines = [f"- warning: {note}" for note in robotic.read_sequences(results).notes]
    unpaired = [s.name for s in settings if s.reference is None]
    if unpaired:
        lines.append(
            f"- warning: robotic settings without a scratch reference: {len(unpaired)} — no "
            "forward transfer (their rows show —): " + ", ".join(f"`{n}`" for n in unpaired)
        )
    return [*lines, ""] if lines else []


def _transfer_blocks(
    settings: list[robotic.Setting], transfer: pd.DataFrame, per_stage: pd.DataFrame, out: Path
) -> list[str]:
    """The references and the forward-transfer tables (whole sequence, per stage)."""
    return [
        "### Forward-transfer references",
        "",
        "A setting is measured against the scratch runs on the same sequence that differ from it "
        "only in parameters a scratch run does not depend on.",
        "",
        *table_block(robotic.reference_table(settings), out, "robotic_references"),
        "### Forward transfer, whole sequence (FPC Table 4's shape)",
        "",
        f"Two rows per setting: `{robotic.WHOLE_SEQUENCE['success']}` is FPC's measure, "
        f"`{robotic.WHOLE_SEQUENCE['all_solved']}` the stricter one.",
        "",
        *table_block(
            interval_table(transfer, "setting", "method"), out, "robotic_forward_transfer"
        ),
        "### Forward transfer per stage (FPC Table 5's shape)",
        "",
        *table_block(interval_table(per_stage, "setting", "method"), out, "robotic_stage_transfer"),
    ]


def _setting_figures(
    results: Results,
    setting: robotic.Setting,
    index: int,
    transfer: pd.DataFrame,
    per_stage: pd.DataFrame,
    out: Path,
) -> list[str]:
    """A setting's heading and figures: success curves, forward-transfer bars (with a
    reference), CKA per layer and the log-likelihood PCA (when the runs recorded them)."""
    seeds = sorted(setting.runs.groupby("label").size().unique())
    lines = [f"### {setting.name} ({'/'.join(map(str, seeds))} seeds per method)", ""]
    panels = robotic.success_panels(results, setting)
    lines += figure_block(
        figures.plot_method_curves(panels, f"{setting.name}: success during fine-tuning"),
        out, f"robotic_curves_{index}.png", f"success curves of {setting.name}",
    )  # fmt: skip
    if setting.reference is not None:
        mine = f"{setting.name} · "
        bars = pd.concat([
            transfer[transfer["setting"].str.startswith(mine)].assign(group="whole sequence"),
            per_stage[per_stage["setting"].str.startswith(mine)].assign(
                group=lambda t: t["stage"]
            ),
        ])  # fmt: skip
        lines += figure_block(
            figures.plot_transfer_bars(bars, f"{setting.name}: forward transfer vs scratch"),
            out, f"robotic_transfer_{index}.png", f"forward transfer of {setting.name}",
        )  # fmt: skip
    cka = robotic.cka_curves(results, setting)
    if len(cka):
        lines += figure_block(
            robotic_figures.plot_cka(
                cka, f"{setting.name}: CKA per layer against the nets training started from"
            ),
            out, f"robotic_cka_{index}.png", f"CKA per layer of {setting.name}",
        )  # fmt: skip
    kl = robotic.curves(results, setting, "kl_prior")
    if len(kl):
        lines += [
            "KL from the policy each method started from, on its probe states: π_pre's "
            "KL(π_pre ‖ π_θ) on π_pre's own states for the agents fine-tuned from it (and "
            "scratch's fresh network), the goal prior's KL(π_ψ ‖ π_θ) on play-data states for "
            "PTGM's high level; CKA above is likewise against π_pre's networks, or PTGM's high "
            "level as its training began.",
            "",
        ]
        lines += figure_block(
            figures.plot_method_curves(
                {"KL to the starting policy": kl}, f"{setting.name}: KL during fine-tuning",
                ylabel="nats", ylim=None, log=True,
            ),
            out, f"robotic_kl_{index}.png", f"KL to the starting policy of {setting.name}",
        )  # fmt: skip
    scatter = robotic.loglik_scatter(results, setting)
    if scatter is not None:
        lines += figure_block(
            robotic_figures.plot_loglik_pca(
                scatter, f"{setting.name}: log-likelihood of π_pre's actions on its states"
            ),
            out, f"robotic_loglik_pca_{index}.png", f"log-likelihood PCA of {setting.name}",
        )  # fmt: skip
    return lines

"""``forgetting-bench report``: a results directory -> a Markdown page with tables and figures.

Everything is read from the run directories; the page links its files relatively, so a report
directory can be moved or copied as a whole. The report is built in a staging directory beside
its target and renamed into place once whole, so a failed build leaves the earlier report (or
nothing), never half a report.
"""

from __future__ import annotations

import os
import secrets
import shutil
from pathlib import Path

import markdown
import pandas as pd

from forgetting_bench.errors import RunDirectoryError
from forgetting_bench.experiment.rundir import now
from forgetting_bench.report import figures, robotic
from forgetting_bench.report.results import Results, load_results
from forgetting_bench.report.tables import interval_table, write_table
from forgetting_bench.report.toys import (
    APPLE_SUMMARY,
    find_sweeps,
    mdp_table,
    sweep_curves,
    sweep_summary,
)
from forgetting_bench.storage import atomic_write_text
from forgetting_bench.testbeds.two_state_mdp import SCENARIOS, value_curve

FIGURES, TABLES, PAGE = "figures", "tables", "report.md"


def _status(results: Results, settings: list[robotic.Setting]) -> list[str]:
    lines = [f"- complete cells: {len(results.runs)}"]
    for label, ids, reasons in (
        ("broken (marked complete, but files damaged or unreadable)", list(results.broken),
         results.broken),
        ("failed", list(results.failed), results.failed),
        ("incomplete (killed or running)", results.incomplete, {}),
        ("missing (listed in matrix.json, never started)", results.missing, {}),
    ):  # fmt: skip
        if ids:
            lines.append(f"- {label}: {len(ids)} — not in the numbers below")
            lines += [f"  - `{i}`" + (f": {reasons[i]}" if i in reasons else "") for i in ids]
    lines += [f"- warning: {note}" for note in results.notes]
    unpaired = [s.name for s in settings if s.reference is None]
    if unpaired:
        lines.append(
            f"- warning: robotic settings without a scratch reference: {len(unpaired)} — no "
            "forward transfer (their rows show —): " + ", ".join(f"`{n}`" for n in unpaired)
        )
    return lines


def _table_block(table: pd.DataFrame, out: Path, name: str) -> list[str]:
    """Write ``table`` in every format; the Markdown and a line of links, for the page."""
    written = write_table(table, out / TABLES, name)
    links = ", ".join(f"[{written[ext]}]({TABLES}/{written[ext]})" for ext in ("md", "csv", "tex"))
    return [written["markdown"], "", f"Tables: {links}", ""]


def _mdp_outcome(row: pd.Series) -> str:
    return (
        f"- {row['scenario']}: from θ0 = {row['theta0']:.3g} (v0 = {row['v0(theta0)']:.3g}) the "
        f"ascent stops after {row['ascent steps']} steps at θ = {row['final theta']:.3g}, "
        f"v0 = {row['final v0']:.3g} of the optimum {row['optimum v0']:.3g}."
    )


def _mdp_section(results: Results, out: Path) -> list[str]:
    table = mdp_table(results)
    if table.empty:
        return []
    runs = results.of("mdp").drop_duplicates("param.scenario")
    paths = {row["param.scenario"]: results.metrics(row["run_id"]) for _, row in runs.iterrows()}
    curves = {s: value_curve(SCENARIOS[s]) for s in paths}
    figures.save_figure(figures.plot_mdp(paths, curves), out / FIGURES / "mdp_value.png")
    return [
        "## Two-state MDP (FPC Fig. 2)",
        "",
        "Fine-tuning is projected gradient ascent on the exact value v0(θ), from the pre-trained "
        "θ0 until the gradient vanishes or points out of [0, 1].",
        "",
        *(_mdp_outcome(row) for _, row in table.iterrows()),
        "",
        *_table_block(table, out, "mdp"),
        f"![v0 and f with the ascent path]({FIGURES}/mdp_value.png)",
        "",
    ]


def _apple_section(results: Results, out: Path) -> list[str]:
    sweeps = find_sweeps(results, "apple")
    if not sweeps:
        return []
    lines = [
        "## AppleRetrieval (FPC App. A.1)",
        "",
        "Pre-trained on phase 2 only, then fine-tuned on the whole task with REINFORCE. "
        "Phase-2 success is the forgetting probe (phase 2 evaluated on its own); forgetting is its "
        "largest drop below the pre-trained level. Cells: mean over seeds [90% bootstrap CI]; "
        "success rates are exact probabilities of the policy at each evaluation point.",
        "",
    ]
    summaries, curves = [], []
    for index, sweep in enumerate(sweeps):
        tidy = sweep_summary(sweep)
        summaries.append((sweep, tidy))
        curves.append((sweep, sweep_curves(results, sweep)))
        name = f"apple_{sweep.method}_{sweep.param}_sweep{index}"
        table = interval_table(tidy, sweep.param, "metric", APPLE_SUMMARY)
        write_table(tidy, out / TABLES, f"{name}_values")
        seeds = sorted(set(tidy["seeds"]))
        lines += [
            f"### {sweep.title} ({'/'.join(map(str, seeds))} seeds)",
            "",
            *_table_block(table, out, name),
        ]
    panels = {
        "phase2_max_drop": APPLE_SUMMARY["phase2_max_drop"],
        "full_final": APPLE_SUMMARY["full_final"],
    }
    figures.save_figure(figures.plot_sweeps(summaries, panels), out / FIGURES / "apple_sweeps.png")
    figures.save_figure(figures.plot_sweep_curves(curves), out / FIGURES / "apple_curves.png")
    lines += [
        f"![forgetting and success against M and c]({FIGURES}/apple_sweeps.png)",
        "",
        f"![phase-2 and full-task success during fine-tuning]({FIGURES}/apple_curves.png)",
        "",
    ]
    return lines


def _robotic_section(results: Results, settings: list[robotic.Setting], out: Path) -> list[str]:
    if not settings:
        return []
    lines = [
        "## RoboticSequence (FPC §3)",
        "",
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
            *_table_block(
                interval_table(forgetting, "setting", "method"), out, "robotic_forgetting"
            ),
        ]
    fpc = transfer[transfer["quantity"] == "success"]
    for index, setting in enumerate(settings):
        lines += _setting_figures(results, setting, index, fpc, per_stage, out)
    return lines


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
        *_table_block(robotic.reference_table(settings), out, "robotic_references"),
        "### Forward transfer, whole sequence (FPC Table 4's shape)",
        "",
        f"Two rows per setting: `{robotic.WHOLE_SEQUENCE['success']}` is FPC's measure, "
        f"`{robotic.WHOLE_SEQUENCE['all_solved']}` the stricter one.",
        "",
        *_table_block(
            interval_table(transfer, "setting", "method"), out, "robotic_forward_transfer"
        ),
        "### Forward transfer per stage (FPC Table 5's shape)",
        "",
        *_table_block(
            interval_table(per_stage, "setting", "method"), out, "robotic_stage_transfer"
        ),
    ]


def _setting_figures(
    results: Results,
    setting: robotic.Setting,
    index: int,
    transfer: pd.DataFrame,
    per_stage: pd.DataFrame,
    out: Path,
) -> list[str]:
    seeds = sorted(setting.runs.groupby("method").size().unique())
    lines = [f"### {setting.name} ({'/'.join(map(str, seeds))} seeds per method)", ""]

    def figure(made, name: str, alt: str) -> None:
        figures.save_figure(made, out / FIGURES / name)
        lines.extend([f"![{alt}]({FIGURES}/{name})", ""])

    panels = robotic.success_panels(results, setting)
    figure(
        figures.plot_method_curves(panels, f"{setting.name}: success during fine-tuning"),
        f"robotic_curves_{index}.png",
        f"success curves of {setting.name}",
    )
    if setting.reference is not None:
        bars = pd.concat([
            transfer[transfer["setting"].str.startswith(f"{setting.name} · ")].assign(
                group="whole sequence"
            ),
            per_stage[per_stage["setting"].str.startswith(f"{setting.name} · ")].assign(
                group=lambda t: t["stage"]
            ),
        ])  # fmt: skip
        figure(
            figures.plot_transfer_bars(bars, f"{setting.name}: forward transfer vs scratch"),
            f"robotic_transfer_{index}.png",
            f"forward transfer of {setting.name}",
        )
    cka = robotic.cka_curves(results, setting)
    if len(cka):
        figure(
            figures.plot_cka(cka, f"{setting.name}: CKA per layer against the pre-trained nets"),
            f"robotic_cka_{index}.png",
            f"CKA per layer of {setting.name}",
        )
    scatter = robotic.loglik_scatter(results, setting)
    if scatter is not None:
        figure(
            figures.plot_loglik_pca(
                scatter, f"{setting.name}: log-likelihood of π_pre's actions on its states"
            ),
            f"robotic_loglik_pca_{index}.png",
            f"log-likelihood PCA of {setting.name}",
        )
    return lines


def build_report(results_dir: Path, out: Path | None = None) -> Path:
    """Write ``report.md`` (and the same page as ``report.html``), with its ``figures/`` and
    ``tables/``, for ``results_dir``; returns the page's path.

    ``out`` defaults to ``results_dir/report``. It is replaced only once the new report is whole,
    and only if it is an earlier report (or empty): :class:`RunDirectoryError` if it is a file,
    a directory of other files, or cannot be written.
    """
    results = load_results(results_dir)
    out = Path(out) if out is not None else Path(results_dir) / "report"
    staging = _staging(out)
    try:
        _write(results, Path(results_dir), staging)
        _replace(staging, out)
    except OSError as error:
        raise RunDirectoryError(f"cannot write the report to {out}: {_reason(error)}") from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return out / PAGE


def _reason(error: OSError) -> str:
    return error.strerror or str(error)


def _staging(out: Path) -> Path:
    """A fresh directory beside ``out`` to build the report in, once ``out`` is known to be a
    place a report may go."""
    if out.exists() and not out.is_dir():
        raise RunDirectoryError(f"cannot write the report to {out}: it is a file, not a directory")
    if out.is_dir() and any(out.iterdir()) and not (out / PAGE).is_file():
        raise RunDirectoryError(
            f"cannot write the report to {out}: it holds other files and no {PAGE}, and only "
            "an earlier report is replaced; give an empty or new directory"
        )
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        # Not mkdtemp: its 0700 would become the report's mode; mkdir honours the umask.
        staging = out.parent / f".{out.name}.staging-{os.getpid()}-{secrets.token_hex(4)}"
        staging.mkdir()
        return staging
    except OSError as error:
        raise RunDirectoryError(f"cannot write the report to {out}: {_reason(error)}") from None


def _replace(staging: Path, out: Path) -> None:
    """Rename ``staging`` to ``out``; an earlier report there is moved aside first, put back if
    the rename fails, and removed after."""
    if not out.exists():
        os.rename(staging, out)
        return
    old = staging.with_name(staging.name + ".old")
    os.rename(out, old)
    try:
        os.rename(staging, out)
    except OSError:
        os.rename(old, out)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _write(results: Results, results_dir: Path, out: Path) -> None:
    settings = robotic.find_settings(results)
    lines = [
        "# forgetting-bench report",
        "",
        f"Results directory `{results_dir.name}`, built {now()}.",
        "",
        *_status(results, settings),
        "",
        *_mdp_section(results, out),
        *_apple_section(results, out),
        *_robotic_section(results, settings, out),
    ]
    text = "\n".join(lines).rstrip() + "\n"
    atomic_write_text(out / PAGE, text)
    atomic_write_text(out / "report.html", _html(text))


def _html(markdown_text: str) -> str:
    """The same page as standalone HTML (links and images stay relative)."""
    body = markdown.markdown(markdown_text, extensions=["tables"])
    return (
        '<!DOCTYPE html>\n<html><head><meta charset="utf-8"><title>forgetting-bench report</title>'
        "<style>body{font-family:sans-serif;max-width:70em;margin:auto;padding:1em}"
        "table{border-collapse:collapse;font-size:90%}td,th{border:1px solid #ccc;"
        "padding:2px 6px}img{max-width:100%}</style></head>\n<body>\n" + body + "\n</body></html>\n"
    )

"""The report section of a discrete testbed (:mod:`~forgetting_bench.testbeds.discrete`): per-part
success curves, forward transfer against scratch and the forgetting of the FAR parts, with 90%
bootstrap CIs over seeds, each method's difference from fine-tuning on them with its own
two-sample CI and the smallest difference the seeds can detect, and every seed's values.

A *setting* is a set of cells that share every parameter (the testbed's ``param.*``) and differ
in method and seed; its ``scratch`` reference is the scratch cells that differ from it only in
the testbed's ``scratch_ignores``. Forward transfer (Continual World, Wołczyk et al. 2021; FPC
App. D) of a curve is ``(AUC − AUC_b) / (1 − AUC_b)`` of the method's mean AUC against the
reference's, the reference's seeds resampled too (a seed's own value, in the per-seed table, is
against the reference's mean). The parts (their names, which are FAR) are the testbed config's,
made from a cell's parameters.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from forgetting_bench.metrics.bootstrap import (
    bootstrap_ci,
    mean_difference,
    transfer_difference_interval,
    transfer_interval,
)
from forgetting_bench.metrics.power import minimum_detectable_difference
from forgetting_bench.metrics.transfer import auc, forward_transfer
from forgetting_bench.report.figures import plot_method_curves
from forgetting_bench.report.page import TABLES, figure_block, table_block
from forgetting_bench.report.results import Results, param_columns
from forgetting_bench.report.tables import interval_row, interval_table, nan_row, write_table
from forgetting_bench.testbeds.discrete import DiscreteConfig


@dataclass(frozen=True)
class Section:
    """The section of testbed ``testbed`` (its cells' config class ``config``)."""

    testbed: str
    config: type[DiscreteConfig]
    heading: str
    intro: str
    """What the setting is, in a sentence or two (before the common explanation)."""
    scratch_ignores: frozenset[str]
    part: str = "part"
    """What a part is called (``room``, ``stage``)."""

    def __call__(self, results: Results, out: Path) -> list[str]:
        """The section's Markdown (empty without cells of the testbed)."""
        runs = results.of(self.testbed)
        if not len(runs):
            return []
        lines = [
            self.heading, "",
            f"{self.intro} Each {self.part}'s success is that of its own goal, from episodes "
            f"started in it; the whole task's is from its start ({self.part} 0's where that is "
            "the task); mean over seeds with 90% bootstrap CIs. "
            "Forward transfer is against the setting's `scratch` cells: (AUC − AUC_scratch) / "
            "(1 − AUC_scratch) of the mean AUCs, its CI resampling both groups' seeds; — is no "
            "reference, or a reference already at 1.",
            "",
        ]  # fmt: skip
        for index, (name, setting) in enumerate(settings_of(runs)):
            lines += self._setting(results, name, setting, runs, out, f"_{index}" if index else "")
        return lines

    def _setting(
        self, results: Results, name: str, setting: pd.DataFrame, runs: pd.DataFrame,
        out: Path, suffix: str,
    ) -> list[str]:  # fmt: skip
        first = results.configs[setting["run_id"].iloc[0]]["params"]
        config = self.config(**first)
        parts = [f"{config.prefix}{k}" for k in range(len(config.parts))]
        labels = {"close": "CLOSE", "far": "FAR"}
        labels |= {
            column: f"{self.part} {k}: {title}" if title != f"{self.part} {k}" else title
            for k, (column, title) in enumerate(zip(parts, config.parts, strict=True))
        }
        labels |= {parts[k]: labels[parts[k]] + " (FAR)" for k in config.far}
        reference = _reference(setting, runs, self.scratch_ignores)
        own = parts
        if config.part0_is_task:  # part 0's curve is the whole task's: one column
            labels["success"], own = f"whole task ({labels[parts[0]]})", parts[1:]
        else:
            labels["success"] = "whole task"
        transfer = _transfer(results, setting, reference, ["success", "close", "far", *own])
        title = self.testbed + (f": {name}" if name else "")
        lines = [f"### {title}", "", "Forward transfer:", ""]
        lines += table_block(
            interval_table(transfer, "method", "curve", labels), out,
            f"{self.testbed}_transfer{suffix}",
        )  # fmt: skip
        lines += [
            f"Forgetting of each FAR {self.part} (its success at the first evaluation point, its "
            "mean over fine-tuning, its largest drop below the first point):",
            "",
        ]
        forgetting = _forgetting(setting, [parts[k] for k in config.far], labels)
        lines += table_block(
            interval_table(forgetting, "measure", "method"), out,
            f"{self.testbed}_forgetting{suffix}",
        )  # fmt: skip
        seeds = per_seed(results, setting, reference)
        if BASELINE in set(setting["method"]):
            lines += [
                f"Each method against fine-tuning: its mean minus `{BASELINE}`'s, with a "
                "two-sample 90% bootstrap CI (forward transfer's three-sample: the scratch "
                "seeds resampled too), and the smallest difference these seeds can detect "
                "(α = 0.10, power 0.8, from the measured spreads):",
                "",
            ]
            lines += table_block(
                interval_table(versus(seeds), "measure", "method"), out,
                f"{self.testbed}_versus{suffix}",
            )  # fmt: skip
        written = write_table(seeds, out / TABLES, f"{self.testbed}_seeds{suffix}")
        lines += [f"Every seed's values: [{written['csv']}]({TABLES}/{written['csv']}).", ""]
        panels = {labels[c]: method_curves(results, setting, c) for c in parts}
        lines += figure_block(
            lambda: plot_method_curves(panels, f"{title}: success per {self.part}"),
            out, f"{self.testbed}_{self.part}s{suffix}.png", f"success per {self.part}",
        )  # fmt: skip
        kl = {"KL(π_pre ‖ π_θ) on retained states": method_curves(results, setting, "kl_prior")}
        lines += figure_block(
            lambda: plot_method_curves(kl, f"{title}: distance from π_pre", "nats", None),
            out, f"{self.testbed}_kl{suffix}.png", "KL to the pre-trained policy",
        )  # fmt: skip
        return lines


def settings_of(runs: pd.DataFrame) -> list[tuple[str, pd.DataFrame]]:
    """The settings, named by the parameters that differ between them (empty for one)."""
    params = param_columns(runs)
    varying = [c for c in params if runs[c].astype(str).nunique() > 1]
    if not varying:
        return [("", runs)]
    groups = runs.groupby([runs[c].astype(str) for c in varying], sort=True)
    return [
        (", ".join(f"{c[len('param.') :]}={v}" for c, v in zip(varying, key, strict=True)), g)
        for key, g in groups
    ]


def _reference(setting: pd.DataFrame, runs: pd.DataFrame, ignores: frozenset[str]) -> pd.DataFrame:
    """The scratch cells of ``runs`` equal to ``setting`` in every parameter a scratch run's
    success depends on (all but ``ignores``)."""
    scratch = runs[runs["method"] == "scratch"]
    first = setting.iloc[0]
    for column in param_columns(runs):
        if column[len("param.") :] not in ignores:
            scratch = scratch[scratch[column].astype(str) == str(first[column])]
    return scratch


def interval(values: np.ndarray) -> dict[str, float]:
    if len(values) == 0:
        return nan_row()
    return interval_row(bootstrap_ci, values)


def auc_of(results: Results, run_id: str, curve: str) -> float:
    metrics = results.metrics(run_id)
    return float(auc(metrics["step"], metrics[curve]))


def _transfer(
    results: Results, setting: pd.DataFrame, reference: pd.DataFrame, curves: list[str]
) -> pd.DataFrame:
    """Tidy ``method, curve, mean, low, high`` of forward transfer per curve (the method's and
    the reference's seeds resampled: :func:`~forgetting_bench.metrics.bootstrap.
    transfer_interval`); NaN without a reference."""
    rows = []
    for method, cells in setting.groupby("method", sort=False):
        for curve in curves:
            values = np.array([auc_of(results, r, curve) for r in cells["run_id"]])
            baseline = [auc_of(results, r, curve) for r in reference["run_id"]]
            ft = interval_row(transfer_interval, values, baseline) if baseline else nan_row()
            rows.append({"method": method, "curve": curve, **ft})
    return pd.DataFrame(rows)


BASELINE = "finetune"
"""The method the others are compared with (FPC's fine-tuning)."""

COMPARED = {"auc.success": "forward transfer: whole task", "auc.far": "forward transfer: FAR",
            "far_mean": "FAR: mean", "far_max_drop": "FAR: max drop"}  # fmt: skip
"""The per-seed values each method is compared with fine-tuning on (:func:`versus`): the AUCs
whose forward transfer is compared, and the FAR parts' summaries."""


def per_seed(results: Results, setting: pd.DataFrame, reference: pd.DataFrame) -> pd.DataFrame:
    """One row per cell of ``setting`` and of its scratch ``reference`` (``reference`` column):
    ``method, seed, run_id``, the AUC of the whole task's and FAR's success (``auc.*``), their
    forward transfer against the reference's mean AUC (``transfer.*``; NaN without one), and the
    FAR parts' summary values."""
    cells = pd.concat([setting, reference]).drop_duplicates("run_id")
    cells = cells.assign(reference=cells["run_id"].isin(set(reference["run_id"])))
    cells = cells.sort_values(["reference", "method", "seed"])
    table = cells[["method", "seed", "run_id", "reference"]].reset_index(drop=True)
    for curve in ("success", "far"):
        table[f"auc.{curve}"] = [auc_of(results, r, curve) for r in table["run_id"]]
        baseline = table.loc[table["reference"], f"auc.{curve}"].mean()
        table[f"transfer.{curve}"] = forward_transfer(table[f"auc.{curve}"].to_numpy(), baseline)
    for column in [c for c in cells if c.startswith("summary.far")]:
        table[column[len("summary.") :]] = cells[column].to_numpy(float)
    return table


def versus(seeds: pd.DataFrame) -> pd.DataFrame:
    """Tidy ``measure, method, mean, low, high`` from :func:`per_seed`'s table: for each
    :data:`COMPARED` measure and method but the baseline and scratch, its mean minus
    :data:`BASELINE`'s (two-sample bootstrap; for forward transfer three-sample, the reference's
    seeds too: :func:`~forgetting_bench.metrics.bootstrap.transfer_difference_interval`), and a
    ``… smallest detectable`` row (:func:`~forgetting_bench.metrics.power.
    minimum_detectable_difference`, no interval)."""
    own = seeds[~seeds["reference"]]
    baseline = own[own["method"] == BASELINE]
    rows = []
    for column, measure in COMPARED.items():
        for method, cells in own.groupby("method", sort=False):
            if method in (BASELINE, "scratch"):
                continue
            a, b = cells[column].to_numpy(float), baseline[column].to_numpy(float)
            if not column.startswith("auc."):
                diff = interval_row(mean_difference, a, b)
                mde = minimum_detectable_difference(a, b)
            elif len(ref := seeds.loc[seeds["reference"], column].to_numpy(float)):
                diff = interval_row(transfer_difference_interval, a, b, ref)
                transfer = "transfer." + column[len("auc.") :]
                mde = minimum_detectable_difference(cells[transfer], baseline[transfer])
            else:
                diff, mde = nan_row(), np.nan
            rows.append({"measure": f"{measure}: − {BASELINE}", "method": method, **diff})
            rows.append({"measure": f"{measure}: smallest detectable", "method": method,
                         "mean": mde, "low": np.nan, "high": np.nan})  # fmt: skip
    return pd.DataFrame(rows, columns=["measure", "method", "mean", "low", "high"])


def _forgetting(setting: pd.DataFrame, far: list[str], labels: dict[str, str]) -> pd.DataFrame:
    """Tidy ``method, measure, mean, low, high``: each FAR part's (and their mean's) success at
    the first evaluation point, mean and largest drop (summary values)."""
    rows = []
    measures = {"reference": "first point", "mean": "mean", "max_drop": "max drop"}
    for method, cells in setting.groupby("method", sort=False):
        for name in [*far, "far"]:
            for key, what in measures.items():
                values = cells[f"summary.{name}_{key}"].to_numpy(float)
                measure = f"{labels[name]}: {what}"
                rows.append({"method": method, "measure": measure, **interval(values)})
    return pd.DataFrame(rows)


def method_curves(results: Results, setting: pd.DataFrame, metric: str) -> pd.DataFrame:
    """Tidy ``method, step, mean, low, high`` of ``metric`` over seeds, per method."""
    rows = []
    for method, cells in setting.groupby("method", sort=False):
        tables = [results.metrics(r) for r in cells["run_id"]]
        steps = tables[0]["step"].to_numpy()
        stacked = np.stack([t[metric].to_numpy(float) for t in tables if len(t) == len(steps)])
        iv = bootstrap_ci(stacked)
        rows.append(pd.DataFrame({"method": method, "step": steps, "mean": iv.estimate,
                                  "low": iv.low, "high": iv.high}))  # fmt: skip
    return pd.concat(rows, ignore_index=True)

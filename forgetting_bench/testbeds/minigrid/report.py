"""MiniGrid's section of the report: per-room success curves, forward transfer against scratch
and the forgetting of the far rooms, with 90% bootstrap CIs over seeds.

A *setting* is a set of cells that share every parameter (the testbed's ``param.*``) and differ
in method and seed; its ``scratch`` reference is the scratch cells that differ from it only in
:data:`~.run.SCRATCH_IGNORES`. Forward transfer (CW; FPC App. D) of a curve is
``(AUC − AUC_b) / (1 − AUC_b)`` per seed, AUC_b the mean over the reference's seeds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from forgetting_bench.metrics.bootstrap import bootstrap_ci
from forgetting_bench.metrics.transfer import auc, forward_transfer
from forgetting_bench.report.figures import plot_method_curves
from forgetting_bench.report.page import figure_block, table_block
from forgetting_bench.report.results import Results, param_columns
from forgetting_bench.report.tables import interval_table
from forgetting_bench.testbeds.minigrid.run import SCRATCH_IGNORES

TESTBED = "minigrid"


def section(results: Results, out: Path) -> list[str]:
    """The MiniGrid section (empty without minigrid cells)."""
    runs = results.of(TESTBED)
    if not len(runs):
        return []
    lines = [
        "## MiniGrid state coverage (FPC's Montezuma setting, SPEC §1.4)",
        "",
        "PPO pre-trained with episodes starting in the far rooms (FAR), fine-tuned with "
        "episodes starting in room 0. Each room's success is that of episodes started in it "
        "(room 0's is the whole task); mean over seeds with 90% bootstrap CIs. Forward transfer "
        "is against the setting's `scratch` cells: (AUC − AUC_scratch) / (1 − AUC_scratch); "
        "— is no reference, or a reference already at 1.",
        "",
    ]
    for index, (name, setting) in enumerate(_settings(runs)):
        rooms = int(setting["param.rooms"].iloc[0])
        far = list(range(rooms - int(setting["param.far_rooms"].iloc[0]), rooms))
        reference = _reference(setting, runs)
        title = f"### {name}" if name else "### MiniGrid"
        curves = ["success", "close", "far", *(f"room{k}" for k in range(rooms))]
        labels = {"success": "whole task (room 0)", "close": "CLOSE rooms", "far": "FAR rooms"}
        labels |= {f"room{k}": f"room {k}" + (" (FAR)" if k in far else "") for k in range(rooms)}
        suffix = f"_{index}" if index else ""
        lines += [title, ""]
        transfer = _transfer(results, setting, reference, curves)
        lines += ["Forward transfer:", ""]
        lines += table_block(
            interval_table(transfer, "method", "curve", labels), out, f"minigrid_transfer{suffix}"
        )
        lines += [
            "Forgetting of each FAR room (its success at the first evaluation point, its mean "
            "over fine-tuning, its largest drop below the first point):",
            "",
        ]
        lines += table_block(
            interval_table(_forgetting(setting, far), "method", "measure"), out,
            f"minigrid_forgetting{suffix}",
        )  # fmt: skip
        panels = {labels[c]: _curves(results, setting, c) for c in ["success", *curves[3:]]}
        lines += figure_block(
            plot_method_curves(panels, f"MiniGrid{': ' + name if name else ''}: success per room"),
            out, f"minigrid_rooms{suffix}.png", "success per room over fine-tuning",
        )  # fmt: skip
        kl = {"KL(π_pre ‖ π_θ) on FAR states": _curves(results, setting, "kl_prior")}
        lines += figure_block(
            plot_method_curves(kl, "MiniGrid: distance from π_pre", "nats", None),
            out, f"minigrid_kl{suffix}.png", "KL to the pre-trained policy",
        )  # fmt: skip
    return lines


def _settings(runs: pd.DataFrame) -> list[tuple[str, pd.DataFrame]]:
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


def _reference(setting: pd.DataFrame, runs: pd.DataFrame) -> pd.DataFrame:
    """The scratch cells of ``runs`` equal to ``setting`` in every parameter a scratch run's
    success depends on."""
    scratch = runs[runs["method"] == "scratch"]
    first = setting.iloc[0]
    for column in param_columns(runs):
        if column[len("param.") :] not in SCRATCH_IGNORES:
            scratch = scratch[scratch[column].astype(str) == str(first[column])]
    return scratch


def _interval(values: np.ndarray) -> dict[str, float]:
    if len(values) == 0 or not np.isfinite(values).all():
        return dict.fromkeys(("mean", "low", "high"), np.nan)
    iv = bootstrap_ci(values)
    return {"mean": float(iv.estimate), "low": float(iv.low), "high": float(iv.high)}


def _auc(results: Results, run_id: str, curve: str) -> float:
    metrics = results.metrics(run_id)
    return float(auc(metrics["step"], metrics[curve]))


def _transfer(
    results: Results, setting: pd.DataFrame, reference: pd.DataFrame, curves: list[str]
) -> pd.DataFrame:
    """Tidy ``method, curve, mean, low, high`` of forward transfer per curve."""
    rows = []
    for method, cells in setting.groupby("method", sort=False):
        for curve in curves:
            baseline = (
                float(np.mean([_auc(results, r, curve) for r in reference["run_id"]]))
                if len(reference)
                else np.nan
            )
            values = np.array([_auc(results, r, curve) for r in cells["run_id"]])
            ft = forward_transfer(values, baseline)
            rows.append({"method": method, "curve": curve, **_interval(ft)})
    return pd.DataFrame(rows)


def _forgetting(setting: pd.DataFrame, far: list[int]) -> pd.DataFrame:
    """Tidy ``method, measure, mean, low, high``: each FAR room's (and their mean's) starting
    success, mean and largest drop (summary values)."""
    rows = []
    measures = {"reference": "first point", "mean": "mean", "max_drop": "max drop"}
    for method, cells in setting.groupby("method", sort=False):
        for name in [*(f"room{k}" for k in far), "far"]:
            label = f"room {name[4:]}" if name != "far" else "FAR rooms"
            for key, what in measures.items():
                values = cells[f"summary.{name}_{key}"].to_numpy(float)
                rows.append({"method": method, "measure": f"{label}: {what}", **_interval(values)})
    return pd.DataFrame(rows)


def _curves(results: Results, setting: pd.DataFrame, metric: str) -> pd.DataFrame:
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

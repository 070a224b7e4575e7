"""AppleRetrieval's figures (plotting only: the numbers come from
:mod:`forgetting_bench.testbeds.apple.report`, which draws them)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

if TYPE_CHECKING:
    from forgetting_bench.testbeds.apple.report import Sweep


def _errorbars(ax: plt.Axes, tidy: pd.DataFrame, x: str, metric: str, label: str) -> None:
    rows = tidy[tidy["metric"] == metric].sort_values(x)
    ax.errorbar(
        rows[x],
        rows["mean"],
        yerr=[rows["mean"] - rows["low"], rows["high"] - rows["mean"]],
        marker="o",
        capsize=3,
        label=label,
    )


def plot_sweeps(sweeps: Sequence[tuple[Sweep, pd.DataFrame]], panels: Mapping[str, str]) -> Figure:
    """One row per sweep; per panel metric, mean over seeds against the swept value with 90% CIs."""
    figure, axes = plt.subplots(
        len(sweeps), len(panels), figsize=(4.6 * len(panels), 3.3 * len(sweeps)), squeeze=False
    )
    for row, (sweep, tidy) in zip(axes, sweeps, strict=True):
        for ax, (metric, label) in zip(row, panels.items(), strict=True):
            _errorbars(ax, tidy, sweep.param, metric, label)
            ax.set(title=sweep.title, xlabel=sweep.param, ylabel=label, ylim=(-0.05, 1.05))
            ax.title.set_fontsize(8)
            if sweep.param == "c":
                ax.set_xscale("log")
    figure.suptitle("AppleRetrieval: forgetting and success (mean over seeds, 90% bootstrap CI)")
    figure.tight_layout()
    return figure


def plot_sweep_curves(
    curves: Sequence[tuple[Sweep, pd.DataFrame]], metrics: Mapping[str, str]
) -> Figure:
    """One row per sweep; per metric, a curve over fine-tuning per swept value, with CI bands."""
    figure, axes = plt.subplots(
        len(curves), len(metrics), figsize=(4.6 * len(metrics), 3.3 * len(curves)), squeeze=False
    )
    for row, (sweep, tidy) in zip(axes, curves, strict=True):
        colours = plt.cm.viridis(np.linspace(0, 0.9, len(sweep.values)))
        for ax, (metric, label) in zip(row, metrics.items(), strict=True):
            for colour, value in zip(colours, sweep.values, strict=True):
                rows = tidy[(tidy["metric"] == metric) & (tidy[sweep.param] == value)]
                ax.plot(
                    rows["step"], rows["mean"], color=colour, label=f"{sweep.param} = {value:g}"
                )
                ax.fill_between(
                    rows["step"], rows["low"], rows["high"], color=colour, alpha=0.2, lw=0
                )
            ax.set(
                title=sweep.title, xlabel="fine-tuning episodes", ylabel=label, ylim=(-0.05, 1.05)
            )
            ax.title.set_fontsize(8)
        row[0].legend(fontsize=7)
    figure.suptitle("AppleRetrieval during fine-tuning (mean over seeds, 90% bootstrap CI)")
    figure.tight_layout()
    return figure

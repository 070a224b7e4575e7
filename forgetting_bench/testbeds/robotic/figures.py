"""RoboticSequence's own figures (plotting only: the numbers come from
:mod:`forgetting_bench.testbeds.robotic.report`); its curves and transfer bars are the generic
ones of :mod:`forgetting_bench.report.figures`."""

from __future__ import annotations

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from forgetting_bench.testbeds.robotic.report import IQM, MEAN, POI, VERSUS, LoglikScatter

INTERVAL_PANELS = {
    MEAN: None,
    VERSUS: 0.0,
    IQM: None,
    POI: 0.5,
}
"""The statistics of :func:`plot_intervals`, in column order, and the value each one's "no
difference" line marks (none for the plain estimates)."""


def plot_intervals(tidy: pd.DataFrame, title: str) -> Figure:
    """rliable's interval plot (Agarwal et al. 2021, ``plot_utils.plot_interval_estimates``):
    one row per method, its point estimate and 90% interval, one row of panels per measure and
    one column per statistic (:data:`INTERVAL_PANELS`); tidy ``measure, statistic, method,
    mean, low, high``. A method without an interval (one seed) shows its point, one whose
    value is undefined (a 0/0 forward transfer, a missing value) "—", and one the statistic
    does not apply to (fine-tuning against itself) nothing."""
    measures = list(dict.fromkeys(tidy["measure"]))
    methods = list(dict.fromkeys(tidy["method"]))
    statistics = [s for s in INTERVAL_PANELS if s in set(tidy["statistic"])]
    figure = plt.figure(
        layout="constrained",
        figsize=(2.9 * len(statistics) + 1.2, (0.28 * len(methods) + 0.8) * len(measures) + 0.4),
    )
    y = np.arange(len(methods))[::-1]  # the first method at the top
    for subfigure, measure in zip(
        np.atleast_1d(figure.subfigures(len(measures), 1)), measures, strict=True
    ):
        subfigure.suptitle(measure, fontsize=9)
        row = subfigure.subplots(1, len(statistics), sharey=True, squeeze=False)[0]
        for ax, statistic in zip(row, statistics, strict=True):
            rows = tidy[(tidy["measure"] == measure) & (tidy["statistic"] == statistic)]
            tidy_rows = rows["method"]  # the methods it applies to ("—" where undefined)
            rows = rows.set_index("method").reindex(methods)
            for i, (method, colour) in enumerate(zip(methods, _colours(methods), strict=True)):
                mean, low, high = rows.loc[method, ["mean", "low", "high"]].astype(float)
                if np.isfinite(low) and np.isfinite(high):
                    ax.barh(y[i], high - low, left=low, height=0.6, color=colour, alpha=0.75)
                if np.isfinite(mean):
                    ax.vlines(mean, y[i] - 0.3, y[i] + 0.3, color="k", alpha=0.6)
                elif method in set(tidy_rows):
                    ax.text(0.01, y[i], "—", transform=ax.get_yaxis_transform(), va="center")
            if INTERVAL_PANELS[statistic] is not None:
                ax.axvline(INTERVAL_PANELS[statistic], color="k", lw=0.8, ls="--")
            ax.set_title(statistic, fontsize=8)
            ax.grid(True, axis="x", alpha=0.25)
            ax.tick_params(labelsize=7)
            ax.spines[["top", "right", "left"]].set_visible(False)
        row[0].set_yticks(y, methods, fontsize=8)
    figure.suptitle(title, fontsize=10)
    return figure


def plot_profiles(tidy: pd.DataFrame, title: str) -> Figure:
    """Performance profiles (rliable, Agarwal et al. 2021): for each measure, the fraction of
    each method's runs scoring above a threshold, with its 90% band; tidy ``measure, method,
    threshold, mean, low, high``."""
    measures = list(dict.fromkeys(tidy["measure"]))
    methods = list(dict.fromkeys(tidy["method"]))
    figure, axes = plt.subplots(1, len(measures), figsize=(4.4 * len(measures), 3.2), squeeze=False)
    for ax, measure in zip(axes[0], measures, strict=True):
        for method, colour in zip(methods, _colours(methods), strict=True):
            rows = tidy[(tidy["measure"] == measure) & (tidy["method"] == method)]
            ax.plot(rows["threshold"], rows["mean"], color=colour, label=method,
                    drawstyle="steps-post")  # fmt: skip
            ax.fill_between(rows["threshold"], rows["low"], rows["high"], color=colour,
                            alpha=0.15, lw=0, step="post")  # fmt: skip
        ax.set(xlabel=f"threshold τ: {measure}", ylabel="fraction of runs > τ", ylim=(-0.02, 1.02))
        ax.xaxis.label.set_fontsize(8)
    axes[0, 0].legend(fontsize=7)
    figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    return figure


def _colours(methods: list[str]) -> list[str]:
    """Each method's colour: matplotlib's cycle in the methods' order, as the curves use."""
    return [f"C{i % 10}" for i in range(len(methods))]


def plot_cka(tidy: pd.DataFrame, title: str) -> Figure:
    """CKA against the pre-trained networks over fine-tuning: one column per method, a row for
    the actor and one for the critics (tidy ``method, network, layer, step, cka``)."""
    methods = list(dict.fromkeys(tidy["method"]))
    networks = list(dict.fromkeys(tidy["network"]))
    figure, axes = plt.subplots(
        len(networks), len(methods), figsize=(3.3 * len(methods), 2.8 * len(networks)),
        squeeze=False, sharex=True, sharey=True,
    )  # fmt: skip
    for row, network in zip(axes, networks, strict=True):
        layers = list(dict.fromkeys(tidy[tidy["network"] == network]["layer"]))
        colours = plt.cm.viridis(np.linspace(0, 0.9, len(layers)))
        for ax, method in zip(row, methods, strict=True):
            rows = tidy[(tidy["method"] == method) & (tidy["network"] == network)]
            for colour, layer in zip(colours, layers, strict=True):
                curve = rows[rows["layer"] == layer]
                ax.plot(curve["step"], curve["cka"], color=colour, label=layer)
            ax.set(title=f"{method}: {network}", ylim=(-0.02, 1.02))
            ax.title.set_fontsize(9)
        row[0].set_ylabel("linear CKA vs the start")
        row[-1].legend(fontsize=6, loc="lower left")
    for ax in axes[-1]:
        ax.set_xlabel("fine-tuning steps")
    figure.suptitle(title)
    figure.tight_layout()
    return figure


def plot_loglik_pca(scatter: LoglikScatter, title: str) -> Figure:
    """FPC Fig. 4: probe states in PCA coordinates coloured by log-likelihood, one row per
    method and one column per chosen step. One symmetric-log colour scale over every panel: the
    values are heavy-tailed (a policy whose standard deviation shrank gives π_pre's actions
    log-likelihoods of -10⁶ and below), so decades, not units, are what the colours show."""
    methods, steps = list(scatter.loglik), scatter.steps
    every = np.concatenate([v.ravel() for v in scatter.loglik.values()])
    every = every[np.isfinite(every)]
    norm = matplotlib.colors.SymLogNorm(linthresh=1.0, vmin=every.min(), vmax=every.max())
    figure, axes = plt.subplots(
        len(methods), len(steps), figsize=(2.6 * len(steps) + 1, 2.4 * len(methods)),
        squeeze=False, sharex=True, sharey=True, layout="constrained",
    )  # fmt: skip
    for row, method in zip(axes, methods, strict=True):
        for ax, step, values in zip(row, steps, scatter.loglik[method], strict=True):
            image = ax.scatter(*scatter.points.T, c=values, s=4, cmap="viridis", norm=norm)
            ax.set_title(f"{method}, step {step:,}", fontsize=8)
            ax.tick_params(labelsize=6)
    pc1, pc2 = scatter.explained
    for ax in axes[-1]:
        ax.set_xlabel(f"PC1 ({pc1:.0%})", fontsize=7)
    for ax in axes[:, 0]:
        ax.set_ylabel(f"PC2 ({pc2:.0%})", fontsize=7)
    figure.colorbar(image, ax=axes, label="log π(a_pre | s) (symmetric log scale)", shrink=0.8)
    figure.suptitle(title)
    return figure

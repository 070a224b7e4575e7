"""RoboticSequence's own figures (plotting only: the numbers come from
:mod:`forgetting_bench.testbeds.robotic.report`); its curves and transfer bars are the generic
ones of :mod:`forgetting_bench.report.figures`."""

from __future__ import annotations

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from forgetting_bench.testbeds.robotic.report import LoglikScatter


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

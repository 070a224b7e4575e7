"""The two-state MDP's figure (plotting only: the numbers come from
:mod:`forgetting_bench.testbeds.mdp.two_state_mdp` and the cells' metrics)."""

from __future__ import annotations

from collections.abc import Mapping

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure


def plot_mdp(paths: Mapping[str, pd.DataFrame], curves: Mapping[str, pd.DataFrame]) -> Figure:
    """v0(theta) and f_theta per scenario, with the gradient-ascent path drawn on the value curve.

    ``paths[scenario]`` has columns ``theta, value`` (one row per ascent step); ``curves[scenario]``
    has ``theta, value, f`` on a grid.
    """
    figure, axes = plt.subplots(1, len(paths), figsize=(5.2 * len(paths), 3.8), squeeze=False)
    for ax, (scenario, path) in zip(axes[0], paths.items(), strict=True):
        curve = curves[scenario]
        ax.plot(curve["theta"], curve["value"], color="C0", label=r"$v_0(\theta)$")
        ax.scatter(
            path["theta"],
            path["value"],
            c=np.arange(len(path)),
            cmap="autumn",
            s=12,
            zorder=3,
            label="ascent path",
        )
        ax.plot(
            path["theta"].iloc[0],
            path["value"].iloc[0],
            "ko",
            mfc="none",
            ms=9,
            label=r"start $\theta_0$",
        )
        ax.plot(path["theta"].iloc[-1], path["value"].iloc[-1], "k*", ms=12, label="end")
        ax.set(title=scenario, xlabel=r"$\theta$", ylabel=r"$v_0(\theta)$", xlim=(-0.02, 1.02))
        twin = ax.twinx()
        twin.plot(curve["theta"], curve["f"], color="C2", ls="--", label=r"$f_\theta$")
        twin.set(ylabel=r"$f_\theta$", ylim=(-0.05, 1.05))
        handles = ax.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
        ax.legend(handles=handles, fontsize=7, loc="best")
    figure.suptitle("Two-state MDP: fine-tuning by gradient ascent on the value")
    figure.tight_layout()
    return figure

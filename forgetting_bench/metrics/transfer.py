"""Area under a success curve and forward transfer against a baseline (CW; FPC App. D).

A curve is ``steps[k]`` (increasing training steps of the evaluation points) and ``success[k]``
in [0, 1]; curves of several seeds share their steps: ``success[seed, k]``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike


def auc(steps: ArrayLike, success: ArrayLike) -> np.ndarray:
    """``(1/T) ∫ p(t) dt`` over the curve's span T, trapezoidal; over the last axis.

    >>> float(auc([0, 10, 20], [0.0, 0.5, 1.0]))
    0.5
    >>> auc([0, 1], [[0.0, 1.0], [1.0, 1.0]]).tolist()
    [0.5, 1.0]
    """
    x = np.asarray(steps, dtype=float)
    y = np.asarray(success, dtype=float)
    if x.ndim != 1 or x.size < 2 or y.shape[-1] != x.size:
        raise ValueError(
            f"need >= 2 steps matching success's last axis, got {x.shape} and {y.shape}"
        )
    if np.any(np.diff(x) <= 0):
        raise ValueError("steps must be strictly increasing")
    return np.trapezoid(y, x, axis=-1) / (x[-1] - x[0])


def forward_transfer(
    auc_method: ArrayLike, auc_baseline: ArrayLike, *, zero_is_undefined: bool = False
) -> np.ndarray:
    """``(AUC − AUC_b) / (1 − AUC_b)``: 0 when no better than the baseline (from scratch), 1 for
    perfect success throughout; negative when worse. NaN where the baseline is already 1, and
    with ``zero_is_undefined`` where both AUCs are 0 (neither learned anything: a 0 there would
    claim "no better than scratch" of a comparison that did not happen).

    >>> float(forward_transfer(0.75, 0.5))
    0.5
    >>> float(forward_transfer(0.25, 0.5))
    -0.5
    >>> forward_transfer([0.0, 0.5], 0.0, zero_is_undefined=True).tolist()
    [nan, 0.5]
    """
    a, b = np.asarray(auc_method, dtype=float), np.asarray(auc_baseline, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        transfer = np.where(b < 1, (a - b) / (1 - b), np.nan)
    return np.where((a == 0) & (b == 0), np.nan, transfer) if zero_is_undefined else transfer

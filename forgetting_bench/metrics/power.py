"""How small a difference an experiment of so many seeds could detect."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats


def minimum_detectable_difference(
    a: ArrayLike, b: ArrayLike, alpha: float = 0.10, power: float = 0.8
) -> float:
    """The smallest true difference of means between two groups of seeds that a two-sided test
    at level ``alpha`` would detect with probability ``power``, at these groups' sizes and
    measured per-seed standard deviations (``a[seed]``, ``b[seed]``):

        MDE = (z_{1−α/2} + z_{power}) · √(s_a² / n_a + s_b² / n_b)

    with s the sample standard deviation (ddof = 1) and z the standard normal quantiles: the
    normal-approximation sample-size formula for two independent means with unequal variances
    (Chow, Shao, Wang & Lokhnygina, Sample Size Calculations in Clinical Research, 3rd ed. 2017,
    §3.2), used for RL seeds by Colas, Sigaud & Oudeyer 2018 (How many random seeds? Statistical
    power analysis in deep reinforcement learning experiments). α = 0.10 two-sided matches the
    report's 90% intervals. At a handful of seeds the normal quantiles understate it (Student's
    t would be larger) and s itself is uncertain: read it as a lower bound. NaN with fewer than
    two seeds in either group.

    >>> round(minimum_detectable_difference([0.0, 0.2, 0.4], [0.1, 0.1, 0.4]), 4)
    0.3798
    """
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if not (0 < alpha < 1 and 0 < power < 1):
        raise ValueError(f"alpha and power must be in (0, 1), got {alpha} and {power}")
    if min(x.size, y.size) < 2:
        return float("nan")
    z = stats.norm.ppf(1 - alpha / 2) + stats.norm.ppf(power)
    return float(z * np.sqrt(x.var(ddof=1) / x.size + y.var(ddof=1) / y.size))

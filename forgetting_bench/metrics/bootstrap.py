"""Percentile bootstrap confidence intervals over seeds (rliable / Continual World style).

Scores are arrays whose axis 0 is the seed: ``scores[seed, ...]``; the interval is computed
independently for every trailing index.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats


@dataclass(frozen=True)
class Interval:
    """A point estimate and its confidence interval, each of the scores' trailing shape."""

    estimate: np.ndarray
    low: np.ndarray
    high: np.ndarray


def bootstrap_ci(
    scores: ArrayLike,
    confidence: float = 0.9,
    n_resamples: int = 4000,
    seed: int = 0,
) -> Interval:
    """Mean over seeds with a percentile bootstrap interval (``scipy.stats.bootstrap``).

    ``scores[seed, ...]``; with a single seed the bounds are NaN (no spread to resample).

    >>> iv = bootstrap_ci([0.5, 0.5, 0.5])
    >>> float(iv.estimate), float(iv.low), float(iv.high)
    (0.5, 0.5, 0.5)
    """
    x = _seeds(scores)
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    estimate = x.mean(axis=0)
    if x.shape[0] == 1:
        nan = np.full_like(estimate, np.nan)
        return Interval(estimate, nan, nan.copy())
    return _percentile((x,), np.mean, estimate, confidence, n_resamples, seed)


def bootstrap_difference(
    a: ArrayLike,
    b: ArrayLike,
    confidence: float = 0.9,
    n_resamples: int = 4000,
    seed: int = 0,
) -> Interval:
    """``mean(a) − mean(b)`` over two independent groups of seeds (two ways of running the same
    cells, say), with a two-sample percentile bootstrap interval: each group resampled on its
    own. ``a[seed, ...]``, ``b[seed, ...]``, at least two seeds each.

    >>> iv = bootstrap_difference([0.6, 0.6], [0.5, 0.5])
    >>> round(float(iv.estimate), 6), round(float(iv.low), 6), round(float(iv.high), 6)
    (0.1, 0.1, 0.1)
    """
    x, y = _seeds(a), _seeds(b)
    if min(len(x), len(y)) < 2:
        raise ValueError(f"need at least two seeds in each group, got {len(x)} and {len(y)}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")

    def difference(u: np.ndarray, v: np.ndarray, axis: int) -> np.ndarray:
        return u.mean(axis=axis) - v.mean(axis=axis)

    estimate = x.mean(axis=0) - y.mean(axis=0)
    return _percentile((x, y), difference, estimate, confidence, n_resamples, seed)


def _seeds(scores: ArrayLike) -> np.ndarray:
    """``scores`` as a float array with a seed axis, refusing an empty one."""
    x = np.asarray(scores, dtype=float)
    if x.ndim == 0 or x.shape[0] == 0:
        raise ValueError(f"need scores[seed, ...] with at least one seed, got shape {x.shape}")
    return x


def _percentile(
    samples: tuple[np.ndarray, ...],
    statistic: Callable[..., np.ndarray],
    estimate: np.ndarray,
    confidence: float,
    n_resamples: int,
    seed: int,
) -> Interval:
    """``statistic``'s percentile interval over ``samples``, each resampled along its seeds."""
    result = stats.bootstrap(
        samples,
        statistic,
        n_resamples=n_resamples,
        confidence_level=confidence,
        method="percentile",
        axis=0,
        vectorized=True,
        rng=np.random.default_rng(seed),
    )
    ci = result.confidence_interval
    return Interval(estimate, np.asarray(ci.low, dtype=float), np.asarray(ci.high, dtype=float))

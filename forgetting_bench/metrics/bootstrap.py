"""Percentile bootstrap confidence intervals over seeds (rliable / Continual World style).

Scores are arrays whose axis 0 is the seed: ``scores[seed, ...]``; the interval is computed
independently for every trailing index. A statistic of several groups of seeds (a method's and
its scratch reference's, say) resamples each group on its own, as Continual World's forward
transfer does (Wołczyk et al. 2021): :func:`bootstrap_statistic`, on ``scipy.stats.bootstrap``'s
multi-sample resampling.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats

from forgetting_bench.metrics.transfer import forward_transfer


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
    return bootstrap_statistic((scores,), _mean, confidence, n_resamples, seed)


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
    return bootstrap_statistic((x, y), difference_of_means, confidence, n_resamples, seed)


def mean_difference(a: ArrayLike, b: ArrayLike, seed: int = 0) -> Interval:
    """``mean(a) − mean(b)`` with a two-sample percentile bootstrap interval, as
    :func:`bootstrap_difference`, but a group of one seed is held as it is (the reports' method
    − fine-tuning, where a setting may have one seed).

    >>> iv = mean_difference([0.6, 0.6], [0.5])
    >>> round(float(iv.estimate), 6), round(float(iv.low), 6), round(float(iv.high), 6)
    (0.1, 0.1, 0.1)
    """
    return bootstrap_statistic((a, b), difference_of_means, seed=seed)


def transfer_interval(
    auc_method: ArrayLike,
    auc_reference: ArrayLike,
    confidence: float = 0.9,
    n_resamples: int = 4000,
    seed: int = 0,
) -> Interval:
    """Forward transfer of the method's mean AUC against the reference's mean AUC,
    ``(AUC − AUC_b) / (1 − AUC_b)`` (Continual World, Wołczyk et al. 2021; FPC App. D, Wołczyk,
    Cupiał et al. 2024), with a two-sample percentile bootstrap interval: the method's seeds and
    the reference's resampled independently, so the reference's spread widens the interval as
    it should. ``auc_method[seed]``, ``auc_reference[seed]``; a group of one seed is held as it
    is (nothing to resample).

    Undefined (NaN estimate and bounds) where both mean AUCs are 0, or the reference's is 1
    (:func:`~forgetting_bench.metrics.transfer.forward_transfer` with ``zero_is_undefined``).

    >>> iv = transfer_interval([0.75, 0.75], [0.5, 0.5])
    >>> float(iv.estimate), float(iv.low), float(iv.high)
    (0.5, 0.5, 0.5)
    >>> np.isnan(transfer_interval([0.0, 0.0], [0.0, 0.0]).estimate)
    np.True_
    """
    a, b = _seeds(auc_method), _seeds(auc_reference)
    if np.isnan(forward_transfer(a.mean(), b.mean(), zero_is_undefined=True)):
        nan = np.asarray(np.nan)
        return Interval(nan, nan.copy(), nan.copy())

    def transfer(u: np.ndarray, v: np.ndarray, axis: int) -> np.ndarray:
        return forward_transfer(u.mean(axis=axis), v.mean(axis=axis))

    return bootstrap_statistic((a, b), transfer, confidence, n_resamples, seed)


def transfer_difference_interval(
    auc_method: ArrayLike,
    auc_other: ArrayLike,
    auc_reference: ArrayLike,
    confidence: float = 0.9,
    n_resamples: int = 4000,
    seed: int = 0,
) -> Interval:
    """Forward transfer of a method minus that of another (fine-tuning, say), both against the
    same reference: ``(mean AUC − mean AUC_o) / (1 − mean AUC_b)``, with a three-sample
    percentile bootstrap interval (the method's, the other's and the reference's seeds each
    resampled on its own: the reference cancels in the numerator, not in the denominator).
    ``auc_*[seed]``; NaN where :func:`transfer_interval` is undefined for either.

    >>> iv = transfer_difference_interval([0.75, 0.75], [0.5, 0.5], [0.5, 0.5])
    >>> float(iv.estimate), float(iv.low), float(iv.high)
    (0.5, 0.5, 0.5)
    """
    a, o, b = _seeds(auc_method), _seeds(auc_other), _seeds(auc_reference)
    means = np.array([a.mean(), o.mean()])
    if np.isnan(forward_transfer(means, b.mean(), zero_is_undefined=True)).any():
        nan = np.asarray(np.nan)
        return Interval(nan, nan.copy(), nan.copy())

    def difference(u: np.ndarray, w: np.ndarray, v: np.ndarray, axis: int) -> np.ndarray:
        reference = v.mean(axis=axis)
        return forward_transfer(u.mean(axis=axis), reference) - forward_transfer(
            w.mean(axis=axis), reference
        )

    return bootstrap_statistic((a, o, b), difference, confidence, n_resamples, seed)


def bootstrap_statistic(
    samples: Sequence[ArrayLike],
    statistic: Callable[..., np.ndarray],
    confidence: float = 0.9,
    n_resamples: int = 4000,
    seed: int = 0,
) -> Interval:
    """``statistic(*samples, axis=0)`` with a percentile bootstrap interval in which every
    sample (``sample[seed, ...]``) is resampled on its own (``scipy.stats.bootstrap``, unpaired;
    rliable's stratified bootstrap when the samples are one task's seeds each, Agarwal et al.
    2021). ``statistic`` must be vectorised: it reduces the seed axis ``axis`` of each sample.

    A sample of one seed has nothing to resample: it is held as it is (doubled, for scipy, which
    needs two observations: every resample of ``[v, v]`` is ``v``, so statistics of the empirical
    distribution, means and ranks, see it unchanged). If every sample has one seed, the bounds
    are NaN.

    >>> def difference(x, y, axis):
    ...     return x.mean(axis=axis) - y.mean(axis=axis)
    >>> iv = bootstrap_statistic(([1.0, 3.0], [2.0]), difference)
    >>> float(iv.estimate), float(iv.low), float(iv.high)
    (0.0, -1.0, 1.0)
    """
    xs = [_seeds(s) for s in samples]
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    estimate = np.asarray(statistic(*xs, axis=0), dtype=float)
    if all(len(x) == 1 for x in xs):
        nan = np.full_like(estimate, np.nan)
        return Interval(estimate, nan, nan.copy())
    xs = [np.repeat(x, 2, axis=0) if len(x) == 1 else x for x in xs]
    result = stats.bootstrap(
        xs,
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


def percentile_coverage(n: int, confidence: float = 0.9) -> float:
    """The approximate true coverage of a nominal ``confidence`` percentile bootstrap interval
    of a mean from ``n`` seeds, for normally distributed per-seed values.

    The percentile interval of a mean is close to ``mean ± z · σ̂ / √n`` with σ̂ the plug-in
    (divide-by-n) standard deviation, i.e. ``mean ± z √((n − 1)/n) · s / √n``, where an exact
    interval needs Student's ``t_{n−1}`` in place of ``z √((n − 1)/n)``; so the coverage is about
    ``P(|T_{n−1}| < z √((n − 1)/n))`` (the bootstrap's "narrowness bias", Hesterberg 2015, What
    teachers should know about the bootstrap, The American Statistician 69(4)). Simulated here
    (4,000 normal samples, 2,000 resamples each), a 90% interval covered 0.61 at n = 3, 0.78 at
    n = 5, 0.85 at n = 10 and 0.88 at n = 20: the approximation is close from n = 5 and
    optimistic below.

    >>> round(percentile_coverage(3), 2), round(percentile_coverage(5), 2)
    (0.69, 0.78)
    >>> round(percentile_coverage(1000), 3)
    0.9
    """
    if n < 2:
        return float("nan")
    z = stats.norm.ppf(0.5 + confidence / 2)
    return float(2 * stats.t.cdf(z * np.sqrt((n - 1) / n), df=n - 1) - 1)


def _mean(x: np.ndarray, axis: int) -> np.ndarray:
    return x.mean(axis=axis)


def difference_of_means(u: np.ndarray, v: np.ndarray, axis: int = 0) -> np.ndarray:
    """``mean(u) − mean(v)`` along ``axis``: :func:`bootstrap_statistic`'s statistic of a
    two-sample difference (:func:`bootstrap_difference` refuses groups of one seed;
    :func:`mean_difference` does not)."""
    return u.mean(axis=axis) - v.mean(axis=axis)


def _seeds(scores: ArrayLike) -> np.ndarray:
    """``scores`` as a float array with a seed axis, refusing an empty one."""
    x = np.asarray(scores, dtype=float)
    if x.ndim == 0 or x.shape[0] == 0:
        raise ValueError(f"need scores[seed, ...] with at least one seed, got shape {x.shape}")
    return x

"""The aggregates RL papers report with their intervals (rliable, Agarwal et al. 2021):
interquartile mean, probability of improvement and performance profiles, each with a
stratified-bootstrap interval.

Scores are ``scores[seed, task]`` (a 1-D array is one task); the stratified bootstrap resamples
the seeds of each task on their own, as rliable's ``StratifiedBootstrap`` does. The IQM and the
probability of improvement are rliable's own functions (``rliable.metrics``); the performance
profile, which rliable computes in ``rliable.library``, is its score distribution (the fraction
of runs above τ) written out here. The intervals are drawn with
:func:`~forgetting_bench.metrics.bootstrap.bootstrap_statistic` (``scipy.stats.bootstrap``, one
sample per task and algorithm) rather than ``rliable.library.get_interval_estimates``, for two
reasons measured here with rliable 1.2.0: it cannot be imported next to pandas 3 (rliable pins
``arch < 8``, and arch 7's import calls a pandas decorator pandas 3 changed), and its resampling
draws from NumPy's global generator whatever ``random_state`` it is given (``np.random.choice``
in ``update_indices``), so an explicit seed is not honoured. The resampled statistics are the
same quantities vectorised (rliable's take one resample per call: its probability of
improvement about 0.5 ms a resample, 2 s for one 4,000-resample interval); the tests hold the
intervals equal to those of rliable's functions on the same draws.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from rliable import metrics as rly
from scipy import stats

from forgetting_bench.metrics.bootstrap import Interval, bootstrap_statistic


def iqm(
    scores: ArrayLike, confidence: float = 0.9, n_resamples: int = 4000, seed: int = 0
) -> Interval:
    """Interquartile mean over all seeds and tasks (the 25% trimmed mean,
    ``rliable.metrics.aggregate_iqm``), with a stratified-bootstrap interval.

    >>> iv = iqm([0.0, 1.0, 2.0, 3.0, 100.0, 4.0, 5.0, 6.0])
    >>> float(iv.estimate)  # the middle half, 2..5: the outlier is trimmed
    3.5
    """
    x = _tasks(scores)

    def resampled(*tasks: np.ndarray, axis: int) -> np.ndarray:
        pooled = np.concatenate([np.moveaxis(t, axis, -1) for t in tasks], axis=-1)
        return stats.trim_mean(pooled, 0.25, axis=-1)

    interval = bootstrap_statistic(tuple(x.T), resampled, confidence, n_resamples, seed)
    return Interval(np.asarray(rly.aggregate_iqm(x), float), interval.low, interval.high)


def probability_of_improvement(
    x: ArrayLike, y: ArrayLike, confidence: float = 0.9, n_resamples: int = 4000, seed: int = 0
) -> Interval:
    """P(X > Y): the probability that a run of algorithm X scores above a run of Y on a task
    (ties count half), averaged over tasks (``rliable.metrics.probability_of_improvement``: the
    Mann-Whitney U over n_x n_y), with a stratified-bootstrap interval in which X's and Y's
    seeds of each task are resampled independently. ``x[seed, task]``, ``y[seed, task]``, the
    same tasks.

    >>> float(probability_of_improvement([2.0, 3.0], [1.0, 2.0]).estimate)  # 3 of 4 pairs, 1 tie
    0.875
    """
    a, b = _tasks(x), _tasks(y)
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"x and y need the same tasks, got {a.shape[1]} and {b.shape[1]}")
    m = a.shape[1]

    def resampled(*columns: np.ndarray, axis: int) -> np.ndarray:
        per_task = [
            stats.mannwhitneyu(u, v, alternative="greater", axis=axis).statistic
            / (u.shape[axis] * v.shape[axis])
            for u, v in zip(columns[:m], columns[m:], strict=True)
        ]
        return np.mean(per_task, axis=0)

    interval = bootstrap_statistic((*a.T, *b.T), resampled, confidence, n_resamples, seed)
    estimate = rly.probability_of_improvement(a, b)
    return Interval(np.asarray(estimate, float), interval.low, interval.high)


def performance_profile(
    scores: ArrayLike,
    thresholds: ArrayLike,
    confidence: float = 0.9,
    n_resamples: int = 4000,
    seed: int = 0,
) -> Interval:
    """The score distribution's performance profile: for each threshold τ, the fraction of runs
    (seeds × tasks) scoring above τ (rliable's ``create_performance_profile`` with its default
    ``use_score_distribution``), with stratified-bootstrap intervals; each of the thresholds'
    shape.

    >>> performance_profile([0.1, 0.5, 0.9, 0.9], [0.0, 0.5, 1.0]).estimate.tolist()
    [1.0, 0.5, 0.0]
    """
    x, taus = _tasks(scores), np.asarray(thresholds, dtype=float)
    if taus.ndim != 1:
        raise ValueError(f"thresholds must be 1-D, got shape {taus.shape}")

    def profile(*tasks: np.ndarray, axis: int) -> np.ndarray:
        pooled = np.concatenate([np.moveaxis(t, axis, -1) for t in tasks], axis=-1)
        above = pooled[..., None] > taus  # [..., run, threshold]
        return np.moveaxis(above.mean(axis=-2), -1, 0)  # [threshold, ...]

    interval = bootstrap_statistic(tuple(x.T), profile, confidence, n_resamples, seed)
    return Interval((x[..., None] > taus).mean(axis=(0, 1)), interval.low, interval.high)


def _tasks(scores: ArrayLike) -> np.ndarray:
    """``scores`` as ``[seed, task]`` (a 1-D array is one task), at least one seed."""
    x = np.asarray(scores, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[0] == 0 or x.shape[1] == 0:
        raise ValueError(f"need scores[seed, task] with a seed and a task, got shape {x.shape}")
    return x

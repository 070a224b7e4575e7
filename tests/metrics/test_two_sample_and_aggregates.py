"""Two-sample forward transfer, rliable's aggregates, the minimum detectable difference and the
percentile bootstrap's undercoverage (issue 32, item 2)."""

from __future__ import annotations

import numpy as np
import pytest
from rliable import metrics as rly
from scipy import stats

from forgetting_bench.metrics.aggregates import iqm, performance_profile, probability_of_improvement
from forgetting_bench.metrics.bootstrap import (
    bootstrap_ci,
    percentile_coverage,
    transfer_difference_interval,
    transfer_interval,
)
from forgetting_bench.metrics.power import minimum_detectable_difference
from forgetting_bench.metrics.transfer import forward_transfer

METHOD = np.array([0.42, 0.55, 0.47, 0.61, 0.50])
"""A method's AUCs over five seeds."""
REFERENCE = np.array([0.10, 0.30, 0.18, 0.26, 0.05])
"""Its scratch reference's AUCs, varying as the main:laptop scratch row does (±0.1)."""


def _numpy_percentiles(*groups: np.ndarray, statistic, draws: int = 40_000) -> np.ndarray:
    """Brute force: every group resampled on its own with numpy, the statistic of the means,
    its 5th and 95th percentiles."""
    rng = np.random.default_rng(123)
    means = [rng.choice(g, size=(draws, len(g))).mean(axis=1) for g in groups]
    return np.percentile(statistic(*means), [5, 95])


def test_forward_transfer_resamples_the_reference_too() -> None:
    two = transfer_interval(METHOD, REFERENCE)
    # Today's report: the method's seeds resampled, the reference's mean taken as exact.
    one = bootstrap_ci(forward_transfer(METHOD, REFERENCE.mean()))
    assert float(two.estimate) == pytest.approx(float(one.estimate))
    assert float(two.estimate) == pytest.approx((0.51 - 0.178) / (1 - 0.178))
    assert float(two.high - two.low) > 1.25 * float(one.high - one.low)  # 0.152 vs 0.117
    low, high = _numpy_percentiles(METHOD, REFERENCE, statistic=forward_transfer)
    assert float(two.low) == pytest.approx(low, abs=0.01)
    assert float(two.high) == pytest.approx(high, abs=0.01)


def test_the_difference_from_finetuning_resamples_all_three_groups() -> None:
    finetune = np.array([0.30, 0.52, 0.35, 0.44, 0.28])
    iv = transfer_difference_interval(METHOD, finetune, REFERENCE)
    assert float(iv.estimate) == pytest.approx((METHOD.mean() - finetune.mean()) / (1 - 0.178))

    def difference(a, f, b):
        return forward_transfer(a, b) - forward_transfer(f, b)

    low, high = _numpy_percentiles(METHOD, finetune, REFERENCE, statistic=difference)
    assert float(iv.low) == pytest.approx(low, abs=0.01)
    assert float(iv.high) == pytest.approx(high, abs=0.01)


def test_forward_transfer_is_undefined_where_both_aucs_are_zero() -> None:
    for iv in (
        transfer_interval([0.0, 0.0, 0.0], [0.0, 0.0]),
        transfer_difference_interval([0.0, 0.0], [0.3, 0.4], [0.0, 0.0]),
    ):
        assert np.isnan([iv.estimate, iv.low, iv.high]).all()
    # Only both zero: a method that learned where scratch did not has a transfer.
    assert float(transfer_interval([0.2, 0.4], [0.0, 0.0]).estimate) == pytest.approx(0.3)
    per_seed = forward_transfer([0.0, 0.3], 0.0, zero_is_undefined=True)
    assert np.isnan(per_seed[0]) and per_seed[1] == pytest.approx(0.3)
    assert forward_transfer(0.0, 0.0) == 0.0  # the other testbeds' reports keep their 0


def test_a_reference_of_one_seed_is_held_as_it_is() -> None:
    iv = transfer_interval(METHOD, [0.178])
    one = bootstrap_ci(forward_transfer(METHOD, 0.178))
    np.testing.assert_allclose([iv.low, iv.high], [one.low, one.high], rtol=1e-12)
    assert np.isnan(transfer_interval([0.5], [0.2]).low)


def test_minimum_detectable_difference_hand_computed() -> None:
    a, b = [0.0, 0.2, 0.4], [0.1, 0.1, 0.4]
    # s_a² = 0.04, s_b² = 0.03; (z_0.95 + z_0.80) = 1.644854 + 0.841621 = 2.486475.
    expected = 2.486475 * np.sqrt(0.04 / 3 + 0.03 / 3)
    assert minimum_detectable_difference(a, b) == pytest.approx(expected, rel=1e-6)
    assert minimum_detectable_difference(a, b) == pytest.approx(0.37982, abs=1e-5)
    # Four times the seeds: half the difference.
    assert minimum_detectable_difference(a * 4, b * 4) < 0.55 * expected
    assert np.isnan(minimum_detectable_difference([0.5], b))


def test_percentile_intervals_from_few_seeds_undercover() -> None:
    assert percentile_coverage(3) == pytest.approx(0.689, abs=0.002)
    assert percentile_coverage(5) == pytest.approx(0.785, abs=0.002)
    assert percentile_coverage(5) < percentile_coverage(10) < percentile_coverage(20) < 0.9
    assert percentile_coverage(10_000) == pytest.approx(0.9, abs=1e-3)


def test_iqm_of_a_known_array_is_rliables_and_trims_the_outlier() -> None:
    scores = np.array([0.0, 1.0, 2.0, 3.0, 100.0, 4.0, 5.0, 6.0])
    assert float(iqm(scores).estimate) == 3.5  # mean of 2, 3, 4, 5
    table = np.random.default_rng(4).random((6, 3))  # [seed, task]
    assert float(iqm(table).estimate) == pytest.approx(rly.aggregate_iqm(table))


def test_aggregates_intervals_are_rliables_statistics_under_scipys_stratified_resampling() -> None:
    rng = np.random.default_rng(5)
    x, y = rng.random((7, 2)), np.round(rng.random((6, 2)), 1)  # ties in y

    def rliable_iqm(*columns):
        return rly.aggregate_iqm(np.stack(columns, axis=1))

    def rliable_poi(*columns):
        return rly.probability_of_improvement(np.stack(columns[:2], 1), np.stack(columns[2:], 1))

    for ours, data, theirs in (
        (iqm(x, n_resamples=500, seed=9), (*x.T,), rliable_iqm),
        (probability_of_improvement(x, y, n_resamples=500, seed=9), (*x.T, *y.T), rliable_poi),
    ):
        # rliable's own functions, one resample per call, on the same draws.
        reference = stats.bootstrap(
            data, theirs, n_resamples=500, confidence_level=0.9, method="percentile",
            vectorized=False, rng=np.random.default_rng(9),
        ).confidence_interval  # fmt: skip
        assert float(ours.low) == pytest.approx(reference.low, abs=1e-12)
        assert float(ours.high) == pytest.approx(reference.high, abs=1e-12)
    assert float(probability_of_improvement(x, y).estimate) == pytest.approx(
        rly.probability_of_improvement(x, y)
    )


def test_probability_of_improvement_hand_computed_and_seeded() -> None:
    # Pairs (x, y): 2>1, 2=2 (half), 3>1, 3>2: 3.5 of 4.
    assert float(probability_of_improvement([2.0, 3.0], [1.0, 2.0]).estimate) == 0.875
    assert float(probability_of_improvement([1.0, 2.0], [1.0, 2.0]).estimate) == 0.5
    x, y = np.random.default_rng(6).random(15), np.random.default_rng(7).random(15)
    a, b, c = (probability_of_improvement(x, y, seed=s) for s in (1, 1, 2))
    assert (a.low, a.high) == (b.low, b.high) != (c.low, c.high)


def test_performance_profile_is_the_fraction_of_runs_above_each_threshold() -> None:
    scores = np.array([[0.1, 0.5], [0.9, 0.9], [0.3, 0.7]])  # [seed, task]
    taus = np.array([0.0, 0.4, 0.8, 1.0])
    profile = performance_profile(scores, taus)
    np.testing.assert_allclose(profile.estimate, [1.0, 4 / 6, 2 / 6, 0.0])
    assert profile.low.shape == taus.shape
    assert (profile.low <= profile.estimate).all() and (profile.estimate <= profile.high).all()
    assert profile.low[0] == profile.high[0] == 1.0 and profile.low[-1] == profile.high[-1] == 0

from __future__ import annotations

import numpy as np
import pytest

from forgetting_bench.metrics.bootstrap import bootstrap_ci, bootstrap_difference


def test_the_interval_of_a_constant_is_that_constant() -> None:
    iv = bootstrap_ci(np.full((7, 3), 0.1))
    np.testing.assert_allclose([iv.estimate, iv.low, iv.high], 0.1, rtol=1e-12)


def test_the_seed_is_honoured_and_matters() -> None:
    scores = np.random.default_rng(1).random(12)
    a, b, c = (
        bootstrap_ci(scores, seed=3),
        bootstrap_ci(scores, seed=3),
        bootstrap_ci(scores, seed=4),
    )
    assert (a.low, a.high) == (b.low, b.high)
    assert (a.low, a.high) != (c.low, c.high)


def test_percentile_interval_matches_a_hand_rolled_bootstrap() -> None:
    scores = np.random.default_rng(2).normal(size=20)
    iv = bootstrap_ci(scores, confidence=0.9, n_resamples=4000)
    means = np.random.default_rng(5).choice(scores, size=(20000, 20)).mean(axis=1)
    low, high = np.percentile(means, [5, 95])
    assert iv.low == pytest.approx(low, abs=0.03) and iv.high == pytest.approx(high, abs=0.03)
    assert iv.estimate == pytest.approx(scores.mean())
    wider = bootstrap_ci(scores, confidence=0.99)
    assert wider.low < iv.low and wider.high > iv.high


def test_trailing_axes_are_independent_and_one_seed_has_no_interval() -> None:
    scores = np.stack([np.zeros(5), np.linspace(0, 1, 5)], axis=1)  # [seed, task]
    iv = bootstrap_ci(scores)
    assert iv.low.shape == (2,) and iv.low[0] == iv.high[0] == 0.0 and iv.low[1] < iv.high[1]
    single = bootstrap_ci([[0.3, 0.4]])
    np.testing.assert_array_equal(single.estimate, [0.3, 0.4])
    assert np.isnan(single.low).all() and np.isnan(single.high).all()
    with pytest.raises(ValueError, match="at least one seed"):
        bootstrap_ci([])


def test_a_difference_resamples_each_group_on_its_own() -> None:
    rng = np.random.default_rng(3)
    a, b = rng.normal(0.6, 0.1, size=10), rng.normal(0.4, 0.2, size=14)
    iv = bootstrap_difference(a, b)
    assert iv.estimate == pytest.approx(a.mean() - b.mean())
    resampled = np.random.default_rng(7).choice(a, size=(20000, 10)).mean(
        axis=1
    ) - np.random.default_rng(8).choice(b, size=(20000, 14)).mean(axis=1)
    low, high = np.percentile(resampled, [5, 95])
    assert iv.low == pytest.approx(low, abs=0.01) and iv.high == pytest.approx(high, abs=0.01)
    with pytest.raises(ValueError, match="at least two seeds in each group, got 10 and 1"):
        bootstrap_difference(a, [0.5])

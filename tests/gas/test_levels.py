"""Nested action levels: nesting, mapping back, and pooling (issue 17's pooling tests)."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium import spaces

from forgetting_bench.errors import ConfigError
from forgetting_bench.gas.levels import Levels, Nesting

BINS = (2, 3, 5, 9)


@pytest.fixture(params=["points", "grid"])
def nesting(request: pytest.FixtureRequest) -> Nesting:
    if request.param == "points":
        return Nesting.points(BINS, -2.0, 1.0)
    return Nesting.grid((3, 5, 9), low=(-1.0, 0.0), high=(1.0, 4.0))


def test_points_are_gas_bins() -> None:
    n = Nesting.points(BINS)
    assert [n.size(level) for level in range(4)] == [2, 3, 5, 9]
    np.testing.assert_allclose(n.values(0)[:, 0], [-1, 1])
    np.testing.assert_allclose(n.values(1)[:, 0], [-1, 0, 1])
    np.testing.assert_allclose(n.values(3)[:, 0], np.linspace(-1, 1, 9))
    assert n.embed(1).tolist() == [0, 4, 8]


def test_coarse_actions_are_fine_actions_and_map_back(nesting: Nesting) -> None:
    fine = nesting.values(-1)
    for level in range(nesting.levels):
        embed = nesting.embed(level)
        np.testing.assert_allclose(nesting.values(level), fine[embed])
        assert nesting.coarsen(level, embed).tolist() == list(range(nesting.size(level)))
        assert nesting.mask(level).sum() == nesting.size(level)
        if level:  # each level's actions are the previous level's and more
            assert set(nesting.embed(level - 1)) < set(embed)
    outside = np.flatnonzero(~nesting.mask(0))[:1]
    with pytest.raises(ValueError, match="not at level 0"):
        nesting.coarsen(0, outside)


def test_pooling_is_a_distribution_and_composes(nesting: Nesting) -> None:
    p = np.random.default_rng(0).dirichlet(np.ones(nesting.finest))
    np.testing.assert_allclose(nesting.pool(-1), np.eye(nesting.finest))
    for level in range(nesting.levels - 1):
        w = nesting.pool(level)
        assert w.shape == (nesting.size(level), nesting.finest) and (w >= 0).all()
        np.testing.assert_allclose(w.sum(axis=0), 1.0)
        # pooling the finest into level + 1, then into level, is pooling it into level
        coarser = Nesting(
            tuple(b[: level + 2] for b in nesting.bins), nesting.low, nesting.high
        ).pool(level)
        np.testing.assert_allclose(coarser @ nesting.pool(level + 1), w, atol=1e-12)
        # every axis keeps its mean action
        np.testing.assert_allclose(
            nesting.values(level).T @ (w @ p), nesting.values(-1).T @ p, atol=1e-12
        )


def test_pooling_shares_a_midpoint_between_its_neighbours() -> None:
    w = Nesting.points((2, 3)).pool(0)
    np.testing.assert_allclose(w, [[1, 0.5, 0], [0, 0.5, 1]])


def test_grid_pools_each_axis() -> None:
    x, grid = Nesting.points((3, 5, 9)), Nesting.grid((3, 5, 9), (-1, -1), (1, 1))
    np.testing.assert_allclose(grid.pool(0), np.kron(x.pool(0), x.pool(0)))
    assert grid.size(0) == 9 and grid.finest == 81


@pytest.mark.parametrize("bins", [(3, 4), (3, 2), (1, 2), (2, 3, 4), ()])
def test_not_nested_is_refused(bins: tuple[int, ...]) -> None:
    with pytest.raises(ConfigError, match="bins"):
        Nesting.points(bins)
    with pytest.raises(ConfigError, match="bins"):
        Levels.box(spaces.Box(-1, 1, (2,)), bins)


def test_levels_of_a_box() -> None:
    box = spaces.Box(np.array([-1.0, 0.0], np.float32), np.array([1.0, 2.0], np.float32))
    levels = Levels.box(box, (2, 3, 5), holds=(4, 2, 1))
    assert levels.space == spaces.MultiDiscrete([5, 5])
    np.testing.assert_allclose(levels.action(np.array([0, 4])), [-1.0, 2.0])
    np.testing.assert_allclose(levels.action(np.array([2, 1])), [0.0, 0.5])
    assert levels.mask(0).tolist() == [1, 0, 0, 0, 1] * 2
    with pytest.raises(ConfigError, match="holds"):
        Levels.box(box, (2, 3), holds=(2, 0))
    with pytest.raises(ConfigError, match="unbounded"):
        Levels.box(spaces.Box(-np.inf, np.inf, (1,)), (2, 3))

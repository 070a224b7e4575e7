"""Tests of the two-state MDP: the closed form, its gradient, and where fine-tuning ends."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch

from forgetting_bench.config import from_mapping
from forgetting_bench.errors import ConfigError, UnknownNameError
from forgetting_bench.testbeds.mdp.two_state_mdp import (
    SCENARIOS,
    MDPConfig,
    Scenario,
    bellman_value,
    gradient_ascent,
    imperfect_cloning_f,
    run_mdp,
    state_coverage_f,
    value,
    value_curve,
    value_gradient,
)

SC, IC = SCENARIOS["state-coverage"], SCENARIOS["imperfect-cloning"]
KINKS = {"state-coverage": (0.5,), "imperfect-cloning": (0.975,)}


@pytest.fixture(scope="module")
def paths() -> dict[str, pd.DataFrame]:
    """The default ascent of each scenario, computed once (imperfect-cloning takes ~4500 steps)."""
    return {name: gradient_ascent(scenario) for name, scenario in SCENARIOS.items()}


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_closed_form_matches_bellman_system(name: str) -> None:
    scenario = SCENARIOS[name]
    grid = np.linspace(0.0, 1.0, 101)  # includes both kinks and both bounds
    closed = value(grid, scenario)
    solved = np.array([bellman_value(t, scenario)[0] for t in grid])
    np.testing.assert_allclose(closed, solved, rtol=0, atol=1e-12)


def test_closed_form_matches_bellman_system_for_random_scenarios() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        r0, r1 = rng.uniform(-2, 2, size=2)
        f_at_0, f_at_1 = rng.uniform(0, 1, size=2)
        gamma = rng.uniform(0.5, 0.99)
        scenario = Scenario(
            name="random",
            f=lambda t, a=f_at_0, b=f_at_1: a + (b - a) * t,
            r0=r0,
            r1=r1,
            theta0=0.5,
            gamma=gamma,
        )
        for theta in rng.uniform(0, 1, size=5):
            assert value(theta, scenario) == pytest.approx(
                bellman_value(theta, scenario)[0], abs=1e-10
            )


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_optimum_is_ten_at_theta_one(name: str) -> None:
    scenario = SCENARIOS[name]
    assert scenario.f(1.0) == pytest.approx(1.0)
    assert scenario.optimum_value == pytest.approx(10.0)
    assert value(1.0, scenario) == pytest.approx(10.0)
    # Both states earn reward 1 forever at θ = 1.
    assert bellman_value(1.0, scenario) == pytest.approx((10.0, 10.0))
    assert value(np.linspace(0, 1, 1001), scenario).max() == pytest.approx(10.0)


def test_closed_form_at_hand_computed_points() -> None:
    # state-coverage, θ = 0.2: f = 0.6; numerator 0.2 + 0.9·0.2·(−1)·0.4 = 0.128;
    # denominator 1 − 0.54 + 0.18 = 0.64; v0 = 10·0.128/0.64 = 2.
    assert value(0.2, SC) == pytest.approx(2.0, abs=1e-12)
    # state-coverage, θ = 0.5: f = 0; v0 = 10·(0.5 − 0.45)/(1 + 0.45) = 10/29.
    assert value(0.5, SC) == pytest.approx(10 / 29, abs=1e-12)
    # imperfect-cloning, θ = 0: never leaves s0, reward 0.99 forever: 0.99/(1 − 0.9) = 9.9.
    assert value(0.0, IC) == pytest.approx(9.9, abs=1e-12)
    # imperfect-cloning at the kink θ = 0.975: f = 0.95; numerator 0.975 + 0.99·0.025·0.145;
    # denominator 1 − 0.855 + 0.8775 = 1.0225.
    assert value(0.975, IC) == pytest.approx(10 * (0.975 + 0.99 * 0.025 * 0.145) / 1.0225)


def test_f_functions_per_spec() -> None:
    theta = np.array([0.0, 0.25, 0.5, 0.975, 1.0])
    np.testing.assert_allclose(state_coverage_f(theta), [1.0, 0.5, 0.0, 0.95, 1.0])
    eps = 0.05
    expected = np.where(theta <= 1 - eps / 2, -eps / (1 - eps / 2) * theta + 1, 2 * theta - 1)
    np.testing.assert_allclose(imperfect_cloning_f(theta), expected, atol=1e-15)
    assert IC.theta0 == pytest.approx(0.95)
    assert (SC.r0, SC.r1, SC.theta0, SC.gamma) == (0.0, -1.0, 0.0, 0.9)
    assert (IC.r0, IC.r1, IC.gamma) == (0.99, 0.0, 0.9)


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_value_works_on_arrays_and_tensors(name: str) -> None:
    scenario = SCENARIOS[name]
    grid = np.linspace(0, 1, 12).reshape(3, 4)
    as_array = value(grid, scenario)
    assert isinstance(as_array, np.ndarray) and as_array.shape == (3, 4)
    as_tensor = value(torch.tensor(grid, dtype=torch.float64), scenario)
    assert isinstance(as_tensor, torch.Tensor) and as_tensor.shape == (3, 4)
    np.testing.assert_allclose(as_tensor.numpy(), as_array, atol=1e-14)


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_gradient_matches_central_difference_away_from_kinks(name: str) -> None:
    scenario, h = SCENARIOS[name], 1e-6
    for theta in np.linspace(0.01, 0.99, 50):
        if any(abs(theta - kink) < 1e-3 for kink in KINKS[name]):
            continue
        numeric = (value(theta + h, scenario) - value(theta - h, scenario)) / (2 * h)
        assert value_gradient(theta, scenario) == pytest.approx(numeric, rel=1e-6, abs=1e-6)


def test_gradient_at_start_of_state_coverage_is_100() -> None:
    # Near θ = 0, f = 1 − 2θ and v0 = 10(θ − 1.8θ²)/(0.1 + 2.7θ), whose slope at 0 is 10/0.1.
    assert value_gradient(0.0, SC) == pytest.approx(100.0, rel=1e-12)


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_ascent_ends_at_a_local_maximum(name: str, paths: dict[str, pd.DataFrame]) -> None:
    scenario, path = SCENARIOS[name], paths[name]
    final = path["theta"].iloc[-1]
    v_final = value(final, scenario)
    for delta in (1e-4, 1e-3, 1e-2):
        for neighbour in (final - delta, final + delta):
            if 0 <= neighbour <= 1:
                assert v_final >= value(neighbour, scenario) - 1e-12
    assert abs(path["gradient"].iloc[-1]) < 1e-6


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_ascent_path_is_well_formed(name: str, paths: dict[str, pd.DataFrame]) -> None:
    path = paths[name]
    assert list(path.columns) == ["step", "theta", "value", "gradient"]
    np.testing.assert_array_equal(path["step"], np.arange(len(path)))
    assert path["theta"].iloc[0] == SCENARIOS[name].theta0
    assert path["theta"].between(0, 1).all()
    assert (np.diff(path["value"]) >= -1e-12).all()  # ascent never loses value
    np.testing.assert_allclose(path["value"], value(path["theta"].to_numpy(), SCENARIOS[name]))


def test_state_coverage_fine_tuning_stalls_far_from_the_optimum(
    paths: dict[str, pd.DataFrame],
) -> None:
    path = paths["state-coverage"]
    # On θ ≤ 0.5, dv0/dθ ∝ 0.1 − 0.36θ − 4.86θ², zero at θ = 1/9, where f = 7/9 and
    # v0 = 10·(1/9 − 0.9·(1/9)·(2/9))/0.4 = 20/9.
    assert path["theta"].iloc[-1] == pytest.approx(1 / 9, abs=1e-6)
    assert path["value"].iloc[-1] == pytest.approx(20 / 9, abs=1e-9)
    assert 140 <= len(path) - 1 <= 160  # 147 updates at lr = 1e-3


def test_imperfect_cloning_fine_tuning_walks_away_from_the_optimum(
    paths: dict[str, pd.DataFrame],
) -> None:
    path = paths["imperfect-cloning"]
    # θ0 = 0.95 is 0.05 from the optimum θ = 1, but v0 falls towards the kink at 0.975, so the
    # gradient points down and the ascent crosses almost the whole interval.
    assert path["gradient"].iloc[0] == pytest.approx(-0.4681, abs=1e-4)
    assert (np.diff(path["theta"]) < 0).all()
    assert path["value"].iloc[0] == pytest.approx(9.58226, abs=1e-5)
    assert path["theta"].iloc[-1] == pytest.approx(0.079516, abs=1e-5)
    assert path["value"].iloc[-1] == pytest.approx(9.928890, abs=1e-6)
    # That interior point is the best θ left of the kink: a dense grid agrees.
    grid = np.linspace(0, 0.975, 100_001)
    assert path["value"].iloc[-1] >= value(grid, IC).max() - 1e-9
    assert 4000 <= len(path) - 1 <= 5000  # 4504 updates at lr = 1e-3


def test_large_learning_rate_overshoots_to_the_optimum() -> None:
    # Documented artefact: θ1 = 100·lr ≥ 0.5 leaves the basin of the interior maximum.
    path = gradient_ascent(SC, lr=0.01)
    assert path["theta"].tolist() == [0.0, 1.0]
    assert path["value"].iloc[-1] == pytest.approx(10.0)


def test_ascent_stops_at_max_steps() -> None:
    path = gradient_ascent(IC, max_steps=10)
    assert len(path) == 11
    summary = run_mdp(MDPConfig(scenario="imperfect-cloning", max_steps=10), seed=0).summary
    assert summary["steps"] == 10 and summary["converged"] is False


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"lr": 0.0}, "lr must be > 0"),
        ({"lr": -1e-3}, "lr must be > 0"),
        ({"tol": 0.0}, "tol must be > 0"),
        ({"max_steps": 0}, "max_steps must be an integer >= 1"),
    ],
)
def test_config_rejects_bad_values(overrides: dict[str, float], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        MDPConfig(**overrides)


def test_config_rejects_unknown_scenario() -> None:
    with pytest.raises(UnknownNameError, match="known: imperfect-cloning, state-coverage"):
        MDPConfig(scenario="state-coverag")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="valid: state-coverage, imperfect-cloning"):
        from_mapping(MDPConfig, {"scenario": "nope"})
    config = from_mapping(MDPConfig, {"scenario": "imperfect-cloning", "lr": 1})
    assert config.lr == 1.0 and isinstance(config.lr, float)


def test_scenario_validates_gamma_and_theta0() -> None:
    with pytest.raises(ConfigError, match="gamma"):
        Scenario(name="x", f=state_coverage_f, r0=0, r1=0, theta0=0, gamma=1.0)
    with pytest.raises(ConfigError, match="theta0"):
        Scenario(name="x", f=state_coverage_f, r0=0, r1=0, theta0=1.5)


def test_run_mdp_summary_and_determinism() -> None:
    config = MDPConfig()
    result = run_mdp(config, seed=0)
    summary = result.summary
    assert {
        "scenario",
        "theta0",
        "initial_value",
        "final_theta",
        "final_value",
        "optimum_value",
        "steps",
        "converged",
    } <= summary.keys()
    json.dumps(summary)  # JSON-ready
    assert summary["scenario"] == "state-coverage"
    assert summary["converged"] is True
    assert summary["steps"] == len(result.metrics) - 1
    assert summary["final_value"] == pytest.approx(20 / 9)
    assert summary["optimum_value"] == pytest.approx(10.0)
    assert summary["gap_to_optimum"] == pytest.approx(10 - 20 / 9)
    # FAR is forgotten: the stay probability in s1 falls from 1 to f(1/9) = 7/9.
    assert (summary["initial_f"], summary["final_f"]) == pytest.approx((1.0, 7 / 9))
    assert result.metrics.columns[0] == "step"
    # The ascent is deterministic: the seed changes nothing.
    other = run_mdp(config, seed=123)
    assert other.summary == summary
    pd.testing.assert_frame_equal(other.metrics, result.metrics)


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_value_curve(name: str) -> None:
    curve = value_curve(SCENARIOS[name], n=11)
    assert list(curve.columns) == ["theta", "value", "f"]
    np.testing.assert_allclose(curve["theta"], np.linspace(0, 1, 11))
    np.testing.assert_allclose(curve["value"], value(curve["theta"].to_numpy(), SCENARIOS[name]))
    assert curve["f"].between(0, 1).all()
    assert len(value_curve(SCENARIOS[name])) == 501

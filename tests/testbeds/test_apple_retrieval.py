"""Tests of AppleRetrieval: the dynamics step by step, the gymnasium env, the exact evaluation."""

from __future__ import annotations

import subprocess
import sys

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy.special import expit

from forgetting_bench.errors import ConfigError
from forgetting_bench.testbeds.apple.env import (
    ENV_ID,
    LEFT,
    RIGHT,
    AppleRetrievalEnv,
    apple_observation,
    apple_step,
    outcome_probabilities,
)


def step(x: int, phase: int, action: int, M: int = 3) -> tuple[int, int, float, bool]:
    nx, nphase, reward, success = apple_step(x, phase, action, M)
    return int(nx), int(nphase), float(reward), bool(success)


# --- the dynamics ---------------------------------------------------------------------------


def test_phase1_right_is_correct_and_reaching_the_apple_starts_phase2() -> None:
    assert step(0, 1, RIGHT) == (1, 1, 1.0, False)
    assert step(1, 1, RIGHT) == (2, 1, 1.0, False)
    assert step(2, 1, RIGHT) == (3, 2, 1.0, False)  # the step onto x = M is still phase 1's


def test_phase1_left_costs_and_the_home_wall_blocks() -> None:
    assert step(2, 1, LEFT) == (1, 1, -1.0, False)
    assert step(0, 1, LEFT) == (0, 1, -1.0, False)


def test_phase2_left_is_correct_and_reaching_home_is_success() -> None:
    assert step(3, 2, LEFT) == (2, 2, 1.0, False)
    assert step(1, 2, LEFT) == (0, 2, 1.0, True)
    assert step(2, 2, RIGHT) == (3, 2, -1.0, False)
    assert step(3, 2, RIGHT) == (3, 2, -1.0, False)  # the apple-side wall


def test_apple_step_broadcasts_and_matches_scalar_steps() -> None:
    rng = np.random.default_rng(0)
    M = 4
    phase = rng.integers(1, 3, size=(5, 7))
    x = np.where(phase == 1, rng.integers(0, M, size=(5, 7)), rng.integers(1, M + 1, size=(5, 7)))
    action = rng.integers(0, 2, size=(5, 7))
    nx, nphase, reward, success = apple_step(x, phase, action, M)
    assert nx.shape == nphase.shape == reward.shape == success.shape == (5, 7)
    for i, j in np.ndindex(5, 7):
        expected = step(int(x[i, j]), int(phase[i, j]), int(action[i, j]), M)
        assert (int(nx[i, j]), int(nphase[i, j]), float(reward[i, j]), bool(success[i, j])) == (
            expected
        )
    # Scalars broadcast against arrays, whichever argument is the array.
    assert apple_step(np.array([0, 1]), 1, RIGHT, M)[0].tolist() == [1, 2]
    nx, nphase, reward, success = apple_step(1, np.array([1, 2]), LEFT, M)
    assert (nx.tolist(), nphase.tolist(), reward.tolist(), success.tolist()) == (
        [0, 0],
        [1, 2],
        [-1.0, 1.0],
        [False, True],
    )


def test_observation_is_minus_c_in_phase1_and_plus_c_in_phase2() -> None:
    assert apple_observation(np.array([1, 2, 1]), 0.3).tolist() == [-0.3, 0.3, -0.3]


# --- the gymnasium environment --------------------------------------------------------------


def test_env_full_episode_of_the_optimal_policy() -> None:
    env = AppleRetrievalEnv(M=3, c=0.5)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.tolist() == [-0.5]
    assert info == {"phase": 1, "x": 0, "success": False}
    trace = []
    for action in [RIGHT] * 3 + [LEFT] * 3:
        obs, reward, terminated, truncated, info = env.step(action)
        trace.append((float(obs[0]), reward, terminated, truncated, info["x"], info["phase"]))
    assert trace == [
        (-0.5, 1.0, False, False, 1, 1),
        (-0.5, 1.0, False, False, 2, 1),
        (0.5, 1.0, False, False, 3, 2),
        (0.5, 1.0, False, False, 2, 2),
        (0.5, 1.0, False, False, 1, 2),
        (0.5, 1.0, True, False, 0, 2),
    ]
    assert info["success"] is True


def test_env_truncates_at_max_steps() -> None:
    env = AppleRetrievalEnv(M=3)
    env.reset(seed=0)
    total = 0.0
    for t in range(1, 101):
        _, reward, terminated, truncated, info = env.step(LEFT)  # into the home wall
        total += reward
        assert not terminated
        assert truncated == (t == 100)
        assert info == {"phase": 1, "x": 0, "success": False}
    assert total == -100.0


def test_env_phase2_only_starts_at_the_apple() -> None:
    env = AppleRetrievalEnv(M=4, c=2.0, max_steps=7, start_phase=2)
    obs, info = env.reset()
    assert obs.tolist() == [2.0] and info == {"phase": 2, "x": 4, "success": False}
    for _ in range(3):
        assert env.step(LEFT)[2:4] == (False, False)
    obs, reward, terminated, truncated, info = env.step(LEFT)
    assert (reward, terminated, truncated, info["success"]) == (1.0, True, False, True)


def test_registered_id_makes_the_env_and_passes_check_env() -> None:
    env = gymnasium.make(ENV_ID, M=5, c=0.3, start_phase=2)
    assert env.spec is not None and env.spec.id == "forgetting_bench/AppleRetrieval-v0"
    inner = env.unwrapped
    assert isinstance(inner, AppleRetrievalEnv) and (inner.M, inner.c) == (5, 0.3)
    assert env.observation_space == gymnasium.spaces.Box(-0.3, 0.3, (1,), np.float32)
    assert env.action_space == gymnasium.spaces.Discrete(2)
    check_env(inner, skip_render_check=True)
    check_env(gymnasium.make(ENV_ID, M=2, c=7.0).unwrapped, skip_render_check=True)


def test_importing_twice_does_not_register_twice() -> None:
    # In a fresh interpreter, so that reloading does not replace the class other tests hold;
    # gymnasium warns when an id is registered again, and -W error turns that into a failure.
    code = (
        "import importlib, gymnasium\n"
        "import forgetting_bench.testbeds.apple.env as m\n"
        "importlib.reload(m)\n"
        "assert m.ENV_ID in gymnasium.registry\n"
    )
    subprocess.run([sys.executable, "-W", "error", "-c", code], check=True)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"M": 0}, "M=0"),
        ({"c": 0.0}, "c=0.0"),
        ({"max_steps": 0}, "max_steps=0"),
        ({"start_phase": 3}, "start_phase=3"),
    ],
)
def test_env_rejects_invalid_arguments(kwargs: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        AppleRetrievalEnv(**kwargs)


# --- exact outcome probabilities ------------------------------------------------------------


def test_deterministic_policy_succeeds_exactly_when_the_time_suffices() -> None:
    # π(right) = 1 in phase 1 and 0 in phase 2: the full task takes exactly 2M steps.
    w, b = -60.0, 0.0
    at_limit = outcome_probabilities(w, b, M=50, c=1.0, max_steps=100)
    assert at_limit["full_success"] == pytest.approx(1.0, abs=1e-12)
    assert at_limit["reach_phase2"] == pytest.approx(1.0, abs=1e-12)
    assert at_limit["phase2_success"] == pytest.approx(1.0, abs=1e-12)
    too_far = outcome_probabilities(w, b, M=51, c=1.0, max_steps=100)
    assert too_far["full_success"] == pytest.approx(0.0, abs=1e-12)
    assert too_far["reach_phase2"] == pytest.approx(1.0, abs=1e-12)
    assert too_far["phase2_success"] == pytest.approx(1.0, abs=1e-12)
    # The policy that always goes right never returns; the one that always goes left never leaves.
    assert outcome_probabilities(0.0, 60.0, M=3, c=1.0)["full_success"] == pytest.approx(
        0, abs=1e-12
    )
    left = outcome_probabilities(0.0, -60.0, M=3, c=1.0)
    assert left["reach_phase2"] == pytest.approx(0, abs=1e-12)
    assert left["phase2_success"] == pytest.approx(1, abs=1e-12)


@pytest.mark.parametrize(("w", "b", "c", "T"), [(-1.0, 0.2, 0.5, 12), (0.5, -0.4, 2.0, 7)])
def test_one_cell_world_matches_geometric_closed_forms(
    w: float, b: float, c: float, T: int
) -> None:
    # With M = 1 each phase is a geometric wait: phase 1 ends w.p. p1 per step, phase 2 w.p. 1-p2.
    p1, p2 = expit(-w * c + b), expit(w * c + b)
    got = outcome_probabilities(w, b, M=1, c=c, max_steps=T)
    assert got["phase2_success"] == pytest.approx(1 - p2**T, rel=1e-12)
    assert got["reach_phase2"] == pytest.approx(1 - (1 - p1) ** T, rel=1e-12)
    full = sum((1 - p1) ** (k - 1) * p1 * (1 - p2 ** (T - k)) for k in range(1, T))
    assert got["full_success"] == pytest.approx(full, rel=1e-12)


def test_batched_evaluation_matches_single_policies_exactly() -> None:
    rng = np.random.default_rng(1)
    w, b = rng.normal(size=(3, 4)), rng.normal(size=(3, 4))
    batch = outcome_probabilities(w, b, M=6, c=0.3, max_steps=40)
    for key, values in batch.items():
        assert values.shape == (3, 4)
        assert np.all((values >= 0) & (values <= 1))
        for i, j in np.ndindex(3, 4):
            # Bit-identical: a seed's numbers must not depend on its batch-mates.
            assert values[i, j] == outcome_probabilities(w[i, j], b[i, j], 6, 0.3, 40)[key]
    assert np.all(batch["full_success"] <= batch["reach_phase2"])


def _env_monte_carlo(w: float, b: float, env: AppleRetrievalEnv, n: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    wins = 0
    for _ in range(n):
        obs, _ = env.reset()
        done = False
        while not done:
            action = int(rng.random() < expit(w * float(obs[0]) + b))
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        wins += info["success"]
    return wins / n


def test_exact_probabilities_match_monte_carlo_with_the_env() -> None:
    w, b, M, c, T, n = -1.5, 0.2, 4, 0.5, 15, 2000
    exact = outcome_probabilities(w, b, M, c, T)
    for start_phase, key in ((1, "full_success"), (2, "phase2_success")):
        env = AppleRetrievalEnv(M=M, c=c, max_steps=T, start_phase=start_phase)
        estimate = _env_monte_carlo(w, b, env, n, seed=start_phase)
        p = float(exact[key])
        assert 0.2 < p < 0.95  # an informative test: not a near-certain outcome
        assert abs(estimate - p) < 4.5 * np.sqrt(p * (1 - p) / n), (key, estimate, p)


def test_exact_probabilities_match_a_large_vectorised_monte_carlo() -> None:
    # Many episodes at the paper's M = 30 and 100 steps, simulated with apple_step itself; the
    # policies are chosen so that each outcome is far from certain for at least one of them.
    w, b = np.array([-1.5, -1.5, -0.3]), np.array([0.2, 0.8, 0.2])
    M, c, T, n = 30, 1.0, 100, 20_000
    exact = outcome_probabilities(w, b, M, c, T)
    rng = np.random.default_rng(7)
    x = np.zeros((3, n), dtype=np.int64)
    phase = np.ones((3, n), dtype=np.int64)
    alive = np.ones((3, n), dtype=bool)
    reached, success = np.zeros((3, n), dtype=bool), np.zeros((3, n), dtype=bool)
    for _ in range(T):
        right = rng.random((3, n)) < expit(w[:, None] * apple_observation(phase, c) + b[:, None])
        nx, nphase, _, done = apple_step(x, phase, right.astype(np.int64), M)
        x, phase = np.where(alive, nx, x), np.where(alive, nphase, phase)
        reached |= phase == 2
        success |= alive & done
        alive &= ~done
    for key, hits in (("full_success", success), ("reach_phase2", reached)):
        p = exact[key]
        sigma = np.sqrt(p * (1 - p) / n)
        assert np.all(np.abs(hits.mean(axis=1) - p) < 4.5 * sigma + 1e-9), (key, hits.mean(1), p)
    np.testing.assert_allclose(exact["full_success"][:2], [0.710, 0.188], atol=5e-4)
    assert exact["reach_phase2"][2] == pytest.approx(0.404, abs=5e-4)

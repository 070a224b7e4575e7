"""GrowingActions: levels drawn per decision, actions held, masks enforced."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

from forgetting_bench.gas.env import DECIDE, LEVEL, MASK, GrowingActions
from forgetting_bench.gas.levels import Levels
from forgetting_bench.testbeds.gas.point import PointReachEnv


class Recorder(gym.Env[np.ndarray, np.ndarray]):
    """Records the actions it is given; ends after ``length`` steps; masks fine index 1 of the
    first part when ``masked``."""

    def __init__(self, length: int = 20, masked: bool = False) -> None:
        self.observation_space = spaces.Box(0, 100, (1,), np.float32)
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)
        self.length, self.masked, self.actions = length, masked, []
        if masked:
            self.action_masks = lambda: np.array([1, 0, 1, 1, 1] + [1] * 5, bool)

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.actions = []
        return np.zeros(1, np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.actions.append(np.array(action))
        obs = np.full(1, len(self.actions), np.float32)
        return obs, 1.0, False, len(self.actions) >= self.length, {}


LEVELS = Levels.box(spaces.Box(-1, 1, (2,), np.float32), (2, 3, 5), holds=(4, 2, 1))


def test_actions_are_held_for_their_level() -> None:
    env = GrowingActions(Recorder(), LEVELS, mixture=np.array([1.0, 0.0, 0.0]))
    obs, _ = env.reset(seed=0)
    decides = []
    for t in range(12):
        decides.append(int(obs[DECIDE][0]))
        assert obs[LEVEL][0] == 0
        # every step proposes a different action; only those at decisions are taken
        obs, *_ = env.step(np.array([0, 4]) if t % 2 == 0 else np.array([4, 0]))
    assert decides == [1, 0, 0, 0] * 3
    taken = np.array(env.unwrapped.actions)
    np.testing.assert_allclose(taken[:4], [[-1, 1]] * 4)  # step 0's action, held 4 steps
    np.testing.assert_allclose(taken[4:8], [[-1, 1]] * 4)  # step 4's (t even again)


def test_an_action_outside_the_level_is_refused() -> None:
    env = GrowingActions(Recorder(), LEVELS, mixture=np.array([1.0, 0.0, 0.0]))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="not one of level 0's valid actions"):
        env.step(np.array([2, 0]))  # fine index 2 (the value 0) is a level-1 action


def test_environment_masks() -> None:
    env = GrowingActions(Recorder(masked=True), LEVELS)  # the finest level
    obs, _ = env.reset(seed=0)
    assert obs[MASK].tolist() == [1, 0, 1, 1, 1] + [1] * 5
    with pytest.raises(ValueError, match="valid actions"):
        env.step(np.array([1, 0]))
    env.step(np.array([3, 0]))


def test_levels_follow_the_mixture_and_the_seed() -> None:
    def levels(seed: int) -> list[int]:
        env = GrowingActions(Recorder(length=10_000), LEVELS, mixture=np.array([0.2, 0.3, 0.5]))
        obs, _ = env.reset(seed=seed)
        drawn = []
        for _ in range(6000):
            if obs[DECIDE][0]:
                drawn.append(int(obs[LEVEL][0]))
            obs, *_ = env.step(np.array([0, 0]))
        return drawn

    drawn = levels(1)
    assert drawn == levels(1) and drawn != levels(2)
    frequencies = np.bincount(drawn, minlength=3) / len(drawn)
    np.testing.assert_allclose(frequencies, [0.2, 0.3, 0.5], atol=0.03)
    with pytest.raises(ValueError, match="sums to"):
        GrowingActions(Recorder(), LEVELS, mixture=np.array([0.5, 0.4, 0.0]))


@pytest.mark.filterwarnings("ignore:.*is different from the unwrapped version")
def test_passes_gymnasium_checks() -> None:
    check_env(PointReachEnv(), skip_render_check=True)
    env = GrowingActions(PointReachEnv(), Levels.box(PointReachEnv().action_space, (2, 3, 5, 9)))
    check_env(env, skip_render_check=True)

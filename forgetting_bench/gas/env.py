"""GrowingActions: an environment acted on at a level of a growing action space, drawn per
decision from a mixture over the levels.

At a *decision* the wrapper draws a level ℓ from its mixture (:meth:`GrowingActions.set_mixture`;
its schedule moves the mass to the finer levels, :mod:`forgetting_bench.gas.schedules`). The
agent's action, one fine index per part of the action
(:class:`~forgetting_bench.gas.levels.Levels`), must be one of level ℓ's actions and, for an
environment with ``action_masks()``, a valid one; the environment is then stepped with its value
for ``holds[ℓ]`` steps, the agent's actions in between ignored, and the next decision follows (or
the episode ends first).

Observations are dicts: ``observation`` (the environment's), ``level`` (ℓ of the action being
taken or held), ``decide`` (1 at a decision, else 0) and, where the environment has
``action_masks()``, ``mask`` (its valid fine actions, per part, concatenated). Rewards,
terminations and truncations are the environment's, step by step; ``info["gas_level"]`` is the
level of the action just executed.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from forgetting_bench.gas.levels import Levels
from forgetting_bench.seeding import derive_seed

OBSERVATION, LEVEL, DECIDE, MASK = "observation", "level", "decide", "mask"


class GrowingActions(gym.Wrapper):
    """``env`` acted on at levels of ``levels``, drawn from ``mixture`` per decision.

    :param env: a Gymnasium environment; its action space is the one ``levels`` discretises
        (``levels.action`` must return actions of it).
    :param levels: the action levels.
    :param mixture: ``(levels,)`` probabilities of the levels (default: the finest alone).
    """

    def __init__(self, env: gym.Env, levels: Levels, mixture: np.ndarray | None = None) -> None:
        super().__init__(env)
        self.levels = levels
        self.action_space = levels.space
        observation = {
            OBSERVATION: env.observation_space,
            LEVEL: spaces.Box(0, levels.levels - 1, (1,), np.int64),
            DECIDE: spaces.Box(0, 1, (1,), np.int64),
        }
        self._masked = hasattr(env.unwrapped, "action_masks")
        if self._masked:
            observation[MASK] = spaces.MultiBinary(int(levels.space.nvec.sum()))
        self.observation_space = spaces.Dict(observation)
        self._level_masks = [levels.mask(level) for level in range(levels.levels)]
        self.set_mixture(np.eye(levels.levels)[-1] if mixture is None else mixture)
        self._rng = np.random.default_rng()
        self._level, self._held, self._action = 0, 0, None

    def set_mixture(self, mixture: np.ndarray) -> None:
        """The levels' probabilities from the next decision on."""
        mixture = np.asarray(mixture, float)
        if mixture.shape != (self.levels.levels,) or (mixture < 0).any():
            raise ValueError(f"mixture {mixture}: {self.levels.levels} probabilities needed")
        if not np.isclose(mixture.sum(), 1.0):
            raise ValueError(f"mixture {mixture} sums to {mixture.sum()}, not 1")
        self.mixture = mixture / mixture.sum()

    def _decide(self) -> None:
        self._level = int(self._rng.choice(self.levels.levels, p=self.mixture))
        self._held, self._action = 0, None

    def _observation(self, obs: Any) -> dict[str, Any]:
        out = {
            OBSERVATION: obs,
            LEVEL: np.array([self._level]),
            DECIDE: np.array([int(self._action is None)]),
        }
        if self._masked:
            out[MASK] = np.asarray(self.env.unwrapped.action_masks(), np.int8)  # type: ignore[attr-defined]
        return out

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng(derive_seed(seed, "gas-levels"))
        obs, info = self.env.reset(seed=seed, options=options)
        self._decide()
        return self._observation(obs), info

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, Any], SupportsFloat, bool, bool, dict[str, Any]]:
        if self._action is None:
            fine = np.asarray(action, np.int64).reshape(len(self.levels.parts))
            allowed = self._level_masks[self._level]
            if self._masked:
                allowed = allowed & np.asarray(self.env.unwrapped.action_masks(), bool)  # type: ignore[attr-defined]
            if not allowed[self.levels.offsets + fine].all():
                raise ValueError(
                    f"action {fine.tolist()} is not one of level {self._level}'s valid actions"
                )
            self._action = self.levels.action(fine)
        obs, reward, terminated, truncated, info = self.env.step(self._action)
        info["gas_level"] = self._level
        self._held += 1
        if self._held >= self.levels.holds[self._level]:  # type: ignore[index]
            self._decide()
        return self._observation(obs), reward, terminated, truncated, info

"""Meta-World v3 tasks as stages of a RoboticSequence, with FPC's changes to them.

Meta-World is imported only when a stage is built (it is the ``metaworld`` extra); the task names
are listed here so that sequence files validate without it.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from forgetting_bench.errors import ConfigError, UnknownNameError

METAWORLD_V3_TASKS: tuple[str, ...] = (
    "assembly-v3", "basketball-v3", "bin-picking-v3", "box-close-v3", "button-press-topdown-v3",
    "button-press-topdown-wall-v3", "button-press-v3", "button-press-wall-v3", "coffee-button-v3",
    "coffee-pull-v3", "coffee-push-v3", "dial-turn-v3", "disassemble-v3", "door-close-v3",
    "door-lock-v3", "door-open-v3", "door-unlock-v3", "hand-insert-v3", "drawer-close-v3",
    "drawer-open-v3", "faucet-open-v3", "faucet-close-v3", "hammer-v3", "handle-press-side-v3",
    "handle-press-v3", "handle-pull-side-v3", "handle-pull-v3", "lever-pull-v3",
    "pick-place-wall-v3", "pick-out-of-hole-v3", "pick-place-v3", "plate-slide-v3",
    "plate-slide-side-v3", "plate-slide-back-v3", "plate-slide-back-side-v3", "peg-insert-side-v3",
    "peg-unplug-side-v3", "soccer-v3", "stick-push-v3", "stick-pull-v3", "push-v3", "push-wall-v3",
    "push-back-v3", "reach-v3", "reach-wall-v3", "shelf-place-v3", "sweep-into-v3", "sweep-v3",
    "window-open-v3", "window-close-v3",
)  # fmt: skip
"""The 50 Meta-World v3 task ids (``metaworld.env_dict.ALL_V3_ENVIRONMENTS``; a test keeps the
two in step)."""

METAWORLD_OBS_DIM = 39
"""Length of a Meta-World observation: hand, gripper and objects now and one step before (18
each), then the goal position (3)."""
GOAL = slice(36, 39)
"""The goal position in a Meta-World observation."""


@dataclass(frozen=True)
class StageOptions:
    """FPC's changes to a Meta-World task; every default is FPC's value."""

    random_positions: bool = True
    """Fresh object and goal positions at every reset (Meta-World's ``_freeze_rand_vec = False``),
    drawn from the stage's own seeded generator; False keeps one configuration, chosen by the
    seed of the last seeded reset."""
    goal_observable: bool = True
    """Show the goal position in the observation (the scripted experts read it there)."""
    unbounded_goal: bool = True
    """Give the goal slice of the observation space bounds ±inf: Meta-World bounds it by each
    task's goal range, and stitched tasks must share one space."""


def _require_metaworld() -> Any:
    try:
        import metaworld.env_dict
    except ImportError:
        raise ConfigError(
            "Meta-World is not installed: pip install 'forgetting-bench[metaworld]'"
        ) from None
    return metaworld.env_dict


def check_task(task: str) -> str:
    """``task`` if it is a Meta-World v3 task id, else :class:`UnknownNameError` listing them."""
    if task not in METAWORLD_V3_TASKS:
        raise UnknownNameError("Meta-World v3 task", task, list(METAWORLD_V3_TASKS))
    return task


class MetaWorldStage(gym.Env[np.ndarray, np.ndarray]):
    """One Meta-World v3 task, seedable and with FPC's options.

    ## Description

    The Meta-World task ``task`` (e.g. ``push-wall-v3``). Unlike the raw env, ``reset(seed=s)``
    seeds it: with ``random_positions`` the object and goal positions of every later reset are
    drawn from a generator seeded by ``s``, so the same seed gives the same sequence of episodes.
    Meta-World itself ignores ``reset(seed=...)``.

    ## Observation

    Meta-World's 39 numbers (see :data:`METAWORLD_OBS_DIM`), float64.

    ## Action

    ``Box(-1, 1, (4,), float32)``: end-effector displacement (x, y, z) and gripper effort.

    ## Reward

    Meta-World's v2 reward for the task, in [0, 10].

    ## Episode end

    Never by the stage itself: ``info["success"]`` reports success, and the stitched env applies
    the time limit. Meta-World refuses more than ``max_steps`` steps per episode.

    ## Arguments

    * ``task``: a Meta-World v3 task id (:data:`METAWORLD_V3_TASKS`).
    * ``options``: :class:`StageOptions`.
    * ``max_steps``: the most steps in one episode (Meta-World's ``max_path_length``).

    ## Version history

    * v0: initial version (Meta-World 3.x).
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium's convention)

    def __init__(
        self, task: str, options: StageOptions = StageOptions(), max_steps: int = 500
    ) -> None:
        env_dict = _require_metaworld()
        self.task = check_task(task)
        self.options = options
        env = env_dict.ALL_V3_ENVIRONMENTS[task]()
        # What Meta-World's own goal-observable constructor does, without its global np.random use.
        env._partially_observable = not options.goal_observable
        env._set_task_called = True
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        env.max_path_length = max_steps
        vars(env).pop("sawyer_observation_space", None)  # a cached_property: recompute it
        env.reset()  # draws the first configuration (from an unseeded generator until seeded)
        env._freeze_rand_vec = not options.random_positions
        self._env = env
        space = env.sawyer_observation_space
        low, high = space.low.copy(), space.high.copy()
        if options.goal_observable and options.unbounded_goal:
            low[GOAL], high[GOAL] = -np.inf, np.inf
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float64)
        self.action_space = env.action_space

    @property
    def unwrapped_metaworld(self) -> Any:
        """The Meta-World env inside (for its scripted expert and introspection)."""
        return self._env

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is None:
            return self._env.reset()
        self._env.seed(seed)
        # With fixed positions the seed still chooses the one configuration, drawn now and kept.
        self._env._freeze_rand_vec = False
        try:
            return self._env.reset()
        finally:
            self._env._freeze_rand_vec = not self.options.random_positions

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, _, _, info = self._env.step(action)
        info["success"] = bool(info["success"])
        return obs, float(reward), False, False, info

    def close(self) -> None:
        self._env.close()


class ScriptedExpert:
    """Meta-World's scripted policy of one task, with optional Gaussian action noise.

    Call it with a Meta-World observation (39 numbers) to get an action in [-1, 1]^4.
    """

    def __init__(
        self, task: str, noise_std: float = 0.0, rng: np.random.Generator | None = None
    ) -> None:
        _require_metaworld()
        from metaworld.policies import ENV_POLICY_MAP

        self.task = check_task(task)
        self.policy = ENV_POLICY_MAP[task]()
        self.noise_std = noise_std
        self.rng = rng if rng is not None else np.random.default_rng()

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():
            # The policies warn on every clipped action ("Constant(s) may be too high").
            warnings.simplefilter("ignore", UserWarning)
            action = self.policy.get_action(obs[:METAWORLD_OBS_DIM])
        if self.noise_std > 0:
            action = action + self.rng.normal(0.0, self.noise_std, size=action.shape)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

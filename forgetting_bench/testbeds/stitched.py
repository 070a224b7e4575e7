"""StitchedEnv (FPC Algorithm 2): several environments solved in sequence within one episode.

Generic over any gymnasium environments with equal observation shapes and one action space that
report ``info["success"]``; RoboticSequence (:mod:`forgetting_bench.testbeds.robotic.env`)
stitches Meta-World stages with it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from forgetting_bench.config import require


@dataclass(frozen=True)
class StitchOptions:
    """FPC's changes to the plain multi-task setting; every default is FPC's value."""

    time_limit: int = 200
    """T: steps allowed per stage; the episode ends when a stage is not solved within T."""
    success_bonus: float | None = 1.5
    """β: on a stage's success its last reward r_t becomes β·r_t·(T − t) (t: steps taken in the
    stage), roughly the reward it would have collected until the limit, so that finishing a stage
    never looks worse than dawdling in it. None keeps r_t."""
    timestep_feature: bool = True
    """Append the normalised stage timestep t/T (0 at a stage's start) to the observation."""
    stage_one_hot: bool = True
    """Append a one-hot of the current stage to the observation (multi-head networks select
    their output head with it)."""
    terminal_on_success: bool = True
    """Solving the last stage ends the episode as ``terminated`` (no bootstrapping); False ends
    it as ``truncated``."""
    terminal_on_timeout: bool = True
    """Hitting the time limit ends the episode as ``terminated`` (FPC: no bootstrapping past
    the limit); False ends it as ``truncated`` (gymnasium's usual convention)."""

    def __post_init__(self) -> None:
        require(self.time_limit >= 1, f"invalid time_limit={self.time_limit!r}; valid: >= 1")
        require(
            self.success_bonus is None or self.success_bonus >= 0,
            f"invalid success_bonus={self.success_bonus!r}; valid: a number >= 0, or None",
        )


class StitchedEnv(gym.Env[np.ndarray, Any]):
    """Solve ``stages`` one after the other within one episode (FPC Algorithm 2).

    ## Description

    The episode starts in stage ``start_stage`` (default 0) with that stage's environment reset.
    Each step acts in the current stage. When the stage reports ``info["success"]``, the next
    stage begins: its environment is reset, its observation is returned and the stage timestep
    starts again at 0. A stage switch is not the end of the episode.

    ## Observation

    The stage's observation, then (options) the normalised stage timestep t/T and a one-hot of
    the stage (``one_hot_size`` entries, the current stage at ``stage_ids[stage]``). The bounds
    are the element-wise union of the stages' bounds, so every stage shares one space.

    ## Action

    The stages' common action space.

    ## Reward

    The stage's reward; on a stage's success, β·r·(T − t) instead (``success_bonus``).

    ## Episode end

    When the last stage (``end_stage − 1``) is solved (``terminated``, or ``truncated`` if
    ``terminal_on_success`` is False); when a stage is not solved within T steps (``terminated``,
    or ``truncated`` if ``terminal_on_timeout`` is False); or when a stage's own environment ends
    its episode without success (with that stage's flags).

    ## Info

    ``stage`` (index of the stage the *next* action acts in), ``stage_step`` (t), ``stage_success``
    (this step solved a stage), ``stages_solved`` (in this episode), ``score`` (stages solved as a
    fraction of those played, ``end_stage − start_stage``) and ``success`` (all of them solved),
    besides the stage's own info keys.

    ## Arguments

    * ``stages``: the environments, in order.
    * ``options``: :class:`StitchOptions`.
    * ``start_stage``, ``end_stage``: the stages played, ``range(start_stage, end_stage)``
      (default: all); ``reset(options={"start_stage": k, "end_stage": k + 1})`` overrides them
      for one episode (per-stage evaluation).
    * ``stage_ids``, ``one_hot_size``: where each stage sits in the one-hot (default: its index,
      in ``len(stages)`` entries); a stitched env of a subset of a sequence's stages keeps the
      positions they have in the whole sequence.
    * ``stage_names``: names for ``info`` and errors.

    Seeding: ``reset(seed=s)`` derives one seed per stage from ``s``
    (:class:`numpy.random.SeedSequence`) and passes it to that stage's next reset, so the same
    seed and actions give the same episodes.

    ## Version history

    * v0: initial version, after FPC Algorithm 2.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium's convention)

    def __init__(
        self,
        stages: Sequence[gym.Env],
        options: StitchOptions = StitchOptions(),
        start_stage: int = 0,
        end_stage: int | None = None,
        stage_ids: Sequence[int] | None = None,
        one_hot_size: int | None = None,
        stage_names: Sequence[str] | None = None,
    ) -> None:
        require(len(stages) >= 1, "StitchedEnv needs at least one stage")
        self.stages = list(stages)
        self.options = options
        n = len(self.stages)
        self.stage_names = (
            list(stage_names) if stage_names is not None else [f"stage{i}" for i in range(n)]
        )
        self.stage_ids = list(stage_ids) if stage_ids is not None else list(range(n))
        self.one_hot_size = one_hot_size if one_hot_size is not None else n
        require(
            len(self.stage_names) == n and len(self.stage_ids) == n,
            f"stage_names and stage_ids need one entry per stage ({n})",
        )
        require(
            all(0 <= i < self.one_hot_size for i in self.stage_ids),
            f"stage_ids {self.stage_ids} must lie in 0..{self.one_hot_size - 1}",
        )
        self._range = self._check_range(start_stage, end_stage)
        self._episode = self._range

        first = self.stages[0]
        for name, stage in zip(self.stage_names, self.stages, strict=True):
            require(
                stage.action_space == first.action_space,
                f"stage {name!r} has action space {stage.action_space}, "
                f"unlike {first.action_space} of {self.stage_names[0]!r}",
            )
            space = stage.observation_space
            require(
                isinstance(space, gym.spaces.Box) and space.shape == first.observation_space.shape,
                f"stage {name!r} has observation space {space}; stitching needs Boxes of one shape",
            )
        self.action_space = first.action_space
        self.stage_obs_dim = int(np.prod(first.observation_space.shape))
        low = np.min([s.observation_space.low.ravel() for s in self.stages], axis=0)
        high = np.max([s.observation_space.high.ravel() for s in self.stages], axis=0)
        extra = int(options.timestep_feature) + (self.one_hot_size if options.stage_one_hot else 0)
        self.observation_space = gym.spaces.Box(
            np.concatenate([low, np.zeros(extra)]),
            np.concatenate([high, np.ones(extra)]),
            dtype=np.float64,
        )
        self._stage = self._range[0]
        self._t = 0
        self._solved = 0
        self._pending_seeds: list[int | None] = [None] * n

    @property
    def one_hot_slice(self) -> slice | None:
        """Where the stage one-hot sits in the observation (None without it)."""
        if not self.options.stage_one_hot:
            return None
        start = self.stage_obs_dim + int(self.options.timestep_feature)
        return slice(start, start + self.one_hot_size)

    @property
    def stage(self) -> int:
        """Index (into ``stages``) of the stage the next action acts in."""
        return self._stage

    def _check_range(self, start: int, end: int | None) -> tuple[int, int]:
        n = len(self.stages)
        end = n if end is None else end
        require(
            all(isinstance(i, int | np.integer) and not isinstance(i, bool) for i in (start, end))
            and 0 <= start < end <= n,
            f"invalid stages {start}..{end}; valid: 0 <= start_stage < end_stage <= {n}",
        )
        return start, end

    def _observation(self, stage_obs: np.ndarray) -> np.ndarray:
        # Filled in place: this runs every step, and concatenating pieces costs several times more.
        obs = np.zeros(self.observation_space.shape)
        d = self.stage_obs_dim
        obs[:d] = np.ravel(stage_obs)
        if self.options.timestep_feature:
            obs[d] = self._t / self.options.time_limit
        if self.options.stage_one_hot:
            obs[self.one_hot_slice.start + self.stage_ids[self._stage]] = 1.0
        return obs

    def _reset_stage(self) -> tuple[np.ndarray, dict[str, Any]]:
        seed, self._pending_seeds[self._stage] = self._pending_seeds[self._stage], None
        self._t = 0
        return self.stages[self._stage].reset(seed=seed)

    def _info(self, stage_info: dict[str, Any], stage_success: bool) -> dict[str, Any]:
        played = self._episode[1] - self._episode[0]
        return {
            **stage_info,
            "stage": self._stage,
            "stage_name": self.stage_names[self._stage],
            "stage_step": self._t,
            "stage_success": stage_success,
            "stages_solved": self._solved,
            "score": self._solved / played,
            "success": self._solved == played,
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            children = np.random.SeedSequence(seed).generate_state(len(self.stages))
            self._pending_seeds = [int(s) for s in children]
        options = options or {}
        unknown = set(options) - {"start_stage", "end_stage"}
        require(
            not unknown, f"unknown reset options {sorted(unknown)}; valid: end_stage, start_stage"
        )
        self._episode = self._check_range(
            options.get("start_stage", self._range[0]), options.get("end_stage", self._range[1])
        )
        self._stage, self._solved = self._episode[0], 0
        obs, info = self._reset_stage()
        return self._observation(obs), self._info(info, False)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        opts = self.options
        obs, reward, terminated, truncated, info = self.stages[self._stage].step(action)
        self._t += 1
        reward = float(reward)
        success = bool(info.get("success", False))
        if success:
            if opts.success_bonus is not None:
                reward = opts.success_bonus * reward * (opts.time_limit - self._t)
            self._solved += 1
            if self._stage + 1 == self._episode[1]:
                terminated, truncated = opts.terminal_on_success, not opts.terminal_on_success
            else:
                done_info = info
                self._stage += 1
                obs, info = self._reset_stage()
                info = {**done_info, **info}
                terminated = truncated = False
        elif self._t >= opts.time_limit:
            # A stage's own termination stays a termination (a learner must not bootstrap it).
            terminated = terminated or opts.terminal_on_timeout
            truncated = not terminated
        return (
            self._observation(obs),
            reward,
            bool(terminated),
            bool(truncated),
            self._info(info, success),
        )

    def close(self) -> None:
        for stage in self.stages:
            stage.close()

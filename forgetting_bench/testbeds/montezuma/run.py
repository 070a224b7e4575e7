"""One Montezuma's Revenge state-coverage run (FPC §3's Montezuma setting): a matrix
cell of testbed ``montezuma``.

PPO with Random Network Distillation (:class:`~forgetting_bench.agents.rnd.RNDPPO`, Burda et al.
2018's settings) is pre-trained on the game from Room 7 onwards (episodes start in Room 7 and
end on entering a room before it: :mod:`.env`), then fine-tuned from the game's start in Room 1,
which it has never seen. The parts are Room 1 (the whole task's start; success: its key) and
Room 7 (FAR; success: leaving it alive for a new room or collecting an item), each probed by
starting episodes there that end at the success or at the first life lost. The pre-trained agent
and the Room 7 states it visits (what BC and EWC retain, and the probes' states) are a cached
artefact. The cell (methods, probes, checkpoints) is
:mod:`forgetting_bench.testbeds.discrete`'s.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from gymnasium.wrappers import ClipReward

from forgetting_bench.agents.families import RND_FAMILY, PPOFamily
from forgetting_bench.config import require, require_positive
from forgetting_bench.testbeds import discrete
from forgetting_bench.testbeds.montezuma.env import ENTRY, make_montezuma

CODE = ("testbeds/montezuma/env.py", "testbeds/montezuma/run.py")
"""The testbed's code a pre-trained artefact depends on (with :data:`.discrete.CODE`)."""

PRETRAIN_FIELDS = ("sticky", "max_steps", "noop_max", "probe_steps", "rnd_features",
                   "rnd_width", "width", "depth", "n_envs", "n_steps", "minibatches",
                   "pretrain_steps", "eval_episodes", "retained_states",
                   "probe_states")  # fmt: skip
"""The config fields that shape the pre-trained artefact (its key)."""

SCRATCH_IGNORES = frozenset({"pretrain_steps", "retained_states", "probe_states"})
"""The parameters a ``scratch`` run's success does not depend on."""

ROOMS = (1, 7)
"""The parts: Room 1 (where the game starts) and Room 7 (FAR)."""


@dataclass(frozen=True)
class MontezumaConfig(discrete.DiscreteConfig):
    """A fine-tuning run on Montezuma's Revenge (module docstring). Burda et al.'s rollout is
    128 environments × 128 steps; the default here is 8 × 128 (a CPU's)."""

    width: int = 256
    """Width of the layer(s) on NatureCNN's features (policy and values)."""
    depth: int = 1
    """Layers on NatureCNN's features."""
    minibatches: int = 4
    """Minibatches per epoch (Burda et al.: 4)."""
    steps: int = 102_400
    eval_every: int = 10_240
    eval_episodes: int = 10
    probe_states: int = 128
    sticky: float = 0.25
    """Sticky actions' probability (Machado et al. 2018; Burda et al.)."""
    max_steps: int = 4_500
    """Agent steps per training episode (18,000 frames)."""
    noop_max: int = 30
    """The most no-ops after arriving in Room 7 (each a 4-frame step)."""
    probe_steps: int = 500
    """A probe episode's time limit (agent steps)."""
    rnd_features: int = 512
    """RND's embedding size (Burda et al.: 512)."""
    rnd_width: int = 512
    """The width of RND's predictor head (Burda et al.: 512)."""
    pretrain_steps: int = 102_400
    """RND-PPO pre-training steps from Room 7."""
    retained_states: int = 2_000
    """Room 7 states of π_pre kept for BC and EWC (84 × 84 × 4 frames: 28 KB each)."""

    testbed: ClassVar[str] = "montezuma"
    # The parts' metrics are part0 (Room 1) and part1 (Room 7): "room0" would misname them.
    packages: ClassVar[tuple[str, ...]] = ("ale-py", "opencv-python-headless")
    family: ClassVar[PPOFamily] = RND_FAMILY

    def __post_init__(self) -> None:
        super().__post_init__()
        require_positive(self, "minibatches", "max_steps", "probe_steps", "rnd_features",
                         "rnd_width", "retained_states")  # fmt: skip
        require(0 <= self.sticky < 1, f"invalid sticky={self.sticky!r}; valid: 0 <= sticky < 1")
        require(self.noop_max >= 0, f"invalid noop_max={self.noop_max!r}; valid: >= 0")
        require(self.pretrain_steps >= 0, f"invalid pretrain_steps={self.pretrain_steps}")
        rollout = self.n_envs * self.n_steps
        require(
            rollout % self.minibatches == 0,
            f"invalid minibatches={self.minibatches}; valid: a divisor of n_envs × n_steps = "
            f"{rollout}",
        )

    @property
    def parts(self) -> tuple[str, ...]:
        return tuple(f"room {room}" for room in ROOMS)

    @property
    def far(self) -> tuple[int, ...]:
        return (1,)

    def hyperparameters(self) -> dict[str, Any]:
        """Burda et al.'s (the family's), with minibatches of ``rollout / minibatches``."""
        return dict(batch_size=self.n_envs * self.n_steps // self.minibatches)

    def policy_kwargs(self) -> dict[str, Any]:
        return super().policy_kwargs() | dict(
            rnd_features=self.rnd_features, rnd_width=self.rnd_width
        )

    def make_env(self, start_room: int, probe: bool = False, confined: bool = False):
        """The game from ``start_room``; a probe's episodes end at the success or a life lost,
        within ``probe_steps``; ``confined`` ones on entering a CLOSE room (:mod:`.env`)."""
        return make_montezuma(
            start_room, self.sticky, self.probe_steps if probe else self.max_steps,
            self.noop_max, end_on_success=probe, end_on_life_loss=probe, confined=confined,
        )  # fmt: skip

    def training_env(self, start_room: int = 1, confined: bool = False):
        """Training episodes from ``start_room``, rewards clipped to [−1, 1] (Burda et al.)."""

        def make():
            return ClipReward(self.make_env(start_room, confined=confined), -1.0, 1.0)

        return discrete.vector_env(make, self.n_envs)

    def pretraining_env(self):
        """π_pre's training episodes: from Room 7, confined to the FAR rooms (FPC pre-trains on
        the game from Room 7 on)."""
        return self.training_env(ROOMS[1], confined=True)

    def pretrain(self, seed: int) -> Path:
        return discrete.cached_artefact(
            self, seed, PRETRAIN_FIELDS, CODE,
            lambda inputs, out: _pretrain(self, seed, inputs, out),
        )  # fmt: skip

    def part_success(
        self, model: Any, seed: int, trained_on: np.ndarray | None = None
    ) -> list[float]:
        """Each room's success: probe episode ``i`` of Room ``r`` seeded from ``(seed, r, i)``
        (its starts differ by the sticky actions and the lasers' phase, as pre-training's:
        ``trained_on`` is not needed)."""
        success = []
        for room in ROOMS:
            env = self.make_env(room, probe=True)
            starts = discrete.seeded_starts(env, seed, f"montezuma/room{room}", self.eval_episodes)
            success.append(discrete.success_rate(model, starts))
        return success

    def resolved(self) -> dict[str, Any]:
        """The rooms, the Room 7 start (:data:`.env.ENTRY`), the parts and the agent, recorded in
        each cell's ``config.json``."""
        return {
            "game": "montezuma_revenge", "rooms": list(ROOMS),
            "entry": {str(room): list(entry) for room, entry in ENTRY.items()},
            "parts": self.describe_parts(), "agent": discrete.resolved_agent(self),
        }  # fmt: skip


def _pretrain(config: MontezumaConfig, seed: int, inputs: dict[str, Any], out: Path) -> None:
    """RND-PPO from Room 7 for ``pretrain_steps``, its episodes confined to the FAR rooms
    (ended on entering a CLOSE one, as FPC pre-trains from Room 7 on); then the Room 7 states
    π_pre visits (while there: the probe's episodes)."""
    discrete.pretrain_rl(
        config, seed, inputs, out, "CnnPolicy", config.pretraining_env(),
        config.make_env(ROOMS[1], probe=True, confined=True), np.uint8,
    )  # fmt: skip

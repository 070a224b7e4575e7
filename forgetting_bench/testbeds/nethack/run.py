"""One NetHack imperfect-cloning run (FPC §3's NetHack setting): a matrix cell of
testbed ``nethack``.

π_pre is a behavioural clone of an expert's games read from NLD-layout trajectory files
(:mod:`.nld`): those of this testbed's descending bot (:mod:`.bot`), which NLE records as it
plays, or NLD-AA's, when ``nld_database`` names a database of them. FPC's clone is imperfect
where its games start and better deeper down; here the cloning budget (``clone_games`` games,
``clone_epochs`` passes) is what leaves it imperfect. Fine-tuning is PPO on the game's score
from a new game, with the methods of :mod:`forgetting_bench.testbeds.discrete`: BC, EWC and
kickstarting (FPC's: coefficient 0.5) regularise towards π_pre on the cloned frames, which
they retain with the expert's actions.

The parts are the dungeon levels 1 .. ``levels``. Level 1 is evaluated from new games, each
deeper level from the games the bot saved when it first arrived there (:class:`.env.SavedGame`:
FPC's per-level evaluation from saved games, with ``eval_episodes`` saves a level where FPC has
200); success is descending from it, alive, within ``probe_steps``. The clone, its data and its
evaluation are a cached artefact shared by every cell of the same seed.
"""

from __future__ import annotations

import functools
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from gymnasium.wrappers import TransformReward

from forgetting_bench.config import require, require_positive
from forgetting_bench.methods import MethodConfig
from forgetting_bench.seeding import derive_seed
from forgetting_bench.storage import atomic_write_json, content_key
from forgetting_bench.testbeds import discrete
from forgetting_bench.testbeds.nethack.encoder import NetHackEncoder

if TYPE_CHECKING:
    from forgetting_bench.testbeds.nethack import nld
    from forgetting_bench.testbeds.nethack.env import NetHackLevels, SavedGame

# NLE (the `nethack` extra) is imported where a game is played (.env, .bot, .nld): configs,
# matrices and reports are read without it.

CODE = tuple(f"testbeds/nethack/{name}.py"
             for name in ("env", "observation", "bot", "nld", "encoder", "run"))  # fmt: skip
"""The testbed's code a clone depends on (with :data:`.discrete.CODE`)."""

CLONE_FIELDS = ("max_steps", "width", "depth", "features", "n_envs", "n_steps", "levels",
                "probe_steps", "clone_games", "clone_epochs", "eval_episodes",
                "retained_states", "probe_states", "nld_database", "nld_dataset")  # fmt: skip
"""The config fields that shape the clone's artefact (its key)."""

SCRATCH_IGNORES = frozenset({"clone_games", "clone_epochs", "retained_states", "probe_states",
                             "nld_database", "nld_dataset"})  # fmt: skip
"""The parameters a ``scratch`` run's success does not depend on."""

REWARD_SCALE = 1 / 50
"""Training rewards are the score's change times this (a new deepest level: 1)."""

SEARCH_GAMES = 50
"""The most bot games per save a level needs, when looking for the levels' saved games."""


@dataclass(frozen=True)
class NetHackConfig(discrete.DiscreteConfig):
    """A fine-tuning run of a clone of NetHack games (module docstring)."""

    width: int = 256
    """Width of the layer(s) on the encoder's features (policy and value)."""
    depth: int = 1
    features: int = 256
    """The encoder's output (:class:`~.encoder.NetHackEncoder`)."""
    steps: int = 102_400
    eval_every: int = 10_240
    eval_episodes: int = 10
    """Games per level per evaluation (the saves each deeper level is evaluated from)."""
    probe_states: int = 256
    levels: int = 3
    """The parts: dungeon levels 1 .. ``levels``."""
    max_steps: int = 3_000
    """Steps of a training episode, and of a bot game."""
    probe_steps: int = 1_000
    """Steps a probe episode has to descend."""
    clone_games: int = 20
    """The cloning budget: the expert's games BC learns from."""
    clone_epochs: int = 10
    """Passes of BC over them (:func:`~.discrete.behavioural_cloning`)."""
    retained_states: int = 1_000
    """Cloned frames kept (with the expert's actions) for BC and EWC; the probes' are others
    (:func:`~.discrete.probe_side`)."""
    nld_database: str = ""
    """An NLD database (``nle.dataset``'s SQLite file) to clone from instead of the bot."""
    nld_dataset: str = "nld-aa"
    """The dataset in ``nld_database`` (its first ``clone_games`` games are cloned)."""

    testbed: ClassVar[str] = "nethack"
    prefix: ClassVar[str] = "level"
    packages: ClassVar[tuple[str, ...]] = ("nle",)

    def __post_init__(self) -> None:
        super().__post_init__()
        require_positive(self, "features", "max_steps", "probe_steps", "clone_games",
                         "retained_states")  # fmt: skip
        require(self.levels >= 2, f"invalid levels={self.levels}; valid: >= 2")
        require(self.clone_epochs >= 0, f"invalid clone_epochs={self.clone_epochs}; valid: >= 0")

    @property
    def parts(self) -> tuple[str, ...]:
        return tuple(f"Dlvl {level}" for level in range(1, self.levels + 1))

    @property
    def far(self) -> tuple[int, ...]:
        return tuple(range(1, self.levels))

    def hyperparameters(self) -> dict[str, Any]:
        """The discrete cells' PPO (:data:`~.discrete.PPO_SETTINGS`) with lr 2e-4 (NLE's
        baseline's, for a convolutional encoder)."""
        return discrete.PPO_SETTINGS | dict(learning_rate=2e-4)

    def policy_kwargs(self) -> dict[str, Any]:
        return super().policy_kwargs() | NetHackEncoder.policy_kwargs(self.features)

    def make_env(self, probe: bool = False, savedir: str | None = None) -> NetHackLevels:
        from forgetting_bench.testbeds.nethack.env import NetHackLevels

        return NetHackLevels(self.probe_steps if probe else self.max_steps, probe, savedir)

    def training_env(self):
        """New games, rewards scaled by :data:`REWARD_SCALE`."""
        make = lambda: TransformReward(self.make_env(), lambda r: r * REWARD_SCALE)  # noqa: E731
        return discrete.vector_env(make, self.n_envs)

    def pretrain(self, seed: int) -> Path:
        return discrete.cached_artefact(
            self, seed, CLONE_FIELDS, CODE, lambda inputs, out: _clone(self, seed, inputs, out)
        )

    def part_success(
        self, model: Any, seed: int, trained_on: np.ndarray | None = None
    ) -> list[float]:
        """Level 1's success on new games seeded from ``seed``; each deeper level's on the
        bot's saves there (:func:`level_games`: games of their own, none cloned, so
        ``trained_on`` is not needed)."""
        env = self.make_env(probe=True)
        first = discrete.seeded_starts(env, seed, "nethack/level1", self.eval_episodes)
        restored = [
            ((env, env.reset(options={"game": game})[0]) for game in games)
            for games in level_games(self, seed)
        ]
        try:
            return [discrete.success_rate(model, episodes) for episodes in (first, *restored)]
        finally:
            env.close()

    def check(self, method: MethodConfig) -> None:
        """Refuse what :meth:`.discrete.DiscreteConfig.check` does, and an ``nld_database`` that
        is no file (here, not in the config: a report reads cells made elsewhere)."""
        super().check(method)
        require(
            not self.nld_database or Path(self.nld_database).is_file(),
            f"invalid nld_database={self.nld_database!r}: no such file (valid: an NLD database, "
            "made by nle.dataset)",
        )

    def resolved(self) -> dict[str, Any]:
        """The expert, the parts and the agent, recorded in each cell's ``config.json``."""
        expert = "the descending bot (testbeds/nethack/bot.py)"
        if self.nld_database:
            expert = f"NLD dataset {self.nld_dataset!r} of {self.nld_database}"
        return {
            "game": "NetHackScore-v0 (NLE)", "expert": expert, "reward_scale": REWARD_SCALE,
            "parts": self.describe_parts(), "agent": discrete.resolved_agent(self),
        }  # fmt: skip


@functools.lru_cache(maxsize=4)
def level_games(config: NetHackConfig, seed: int) -> list[list[SavedGame]]:
    """For levels 2 .. ``levels``: ``eval_episodes`` saved games each, where the bot first
    arrived on it, from its games seeded ``(seed, "nethack/evaluation-game", i)`` for i = 0, 1,
    ... until every level has them (at most :data:`SEARCH_GAMES` games per save)."""
    from forgetting_bench.testbeds.nethack.bot import play

    env, n = config.make_env(), config.eval_episodes
    saves: dict[int, list[SavedGame]] = {level: [] for level in range(2, config.levels + 1)}
    for i in range(SEARCH_GAMES * n):
        if all(len(games) >= n for games in saves.values()):
            break
        game = play(env, derive_seed(seed, "nethack/evaluation-game", i), config.max_steps)
        for level, games in saves.items():
            if level in game["arrivals"] and len(games) < n:
                games.append(game["arrivals"][level])
    env.close()
    missing = {level: n - len(games) for level, games in saves.items() if len(games) < n}
    require(
        not missing,
        f"invalid levels={config.levels}: the bot reached level(s) {sorted(missing)} too few "
        f"times in {SEARCH_GAMES * n} games of max_steps={config.max_steps}; valid: fewer "
        "levels or longer games",
    )
    return [saves[level] for level in sorted(saves)]


def expert_games(config: NetHackConfig, seed: int, directory: Path) -> nld.Trajectories:
    """The expert's frames: the first ``clone_games`` games of ``nld_database``, or the bot's
    ``clone_games`` games, seeded ``(seed, "nethack/clone-game", i)``, recorded by NLE in
    ``directory`` and read back from there as an NLD dataset."""
    from forgetting_bench.testbeds.nethack import nld
    from forgetting_bench.testbeds.nethack.bot import play

    if config.nld_database:
        return nld.load(Path(config.nld_database), config.nld_dataset, config.clone_games)
    env = config.make_env(savedir=str(directory / "nle" / "bot"))
    for i in range(config.clone_games):
        play(env, derive_seed(seed, "nethack/clone-game", i), config.max_steps)
    env.close()
    nld.index(directory / "nle", "bot", directory / "nld.db")
    return nld.load(directory / "nld.db", "bot")


def _clone(config: NetHackConfig, seed: int, inputs: dict[str, Any], out: Path) -> None:
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as directory:
        data = expert_games(config, seed, Path(directory))
    model = discrete.fresh_agent(config, seed, "MlpPolicy", config.training_env(), "clone")
    loss = discrete.behavioural_cloning(
        model.policy, data.observations, data.actions, config.clone_epochs,
        derive_seed(seed, "nethack/bc"),
    )  # fmt: skip
    model.save(out / "model.zip")
    rng = np.random.default_rng(derive_seed(seed, "nethack/retained"))
    probe = discrete.probe_side(data.observations, derive_seed(seed, "nethack/probe-side"))
    kept = {}
    for name, side, n in (("", ~probe, config.retained_states),
                          ("probe_", probe, config.probe_states)):  # fmt: skip
        frames = np.flatnonzero(side)
        keep = np.sort(rng.choice(frames, min(n, len(frames)), replace=False))
        observations = data.observations[keep]
        kept |= {
            f"{name}observations": observations, f"{name}expert_actions": data.actions[keep],
            f"{name}actions": discrete.sampled_actions(
                model, observations, derive_seed(seed, f"nethack/{name}prior")
            ),
        }  # fmt: skip
    np.savez(out / "states.npz", **kept)
    parts = config.part_success(model, derive_seed(seed, "nethack/clone-evaluation"))
    atomic_write_json(out / "summary.json", {
        "parts": parts, "expert_frames": len(data.actions), "dropped_frames": data.dropped,
        "expert_games": len(np.unique(data.games)), "bc_loss": loss,
        "wall_seconds": round(time.perf_counter() - start, 1),
        "key": content_key(inputs), "key_inputs": inputs,
    })  # fmt: skip

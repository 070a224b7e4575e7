"""NetHackLevels: NetHack (the NetHack Learning Environment's) seen through its terminal, started
from a new game or from a saved game, with the dungeon level and a level's success in ``info``,
for FPC's *imperfect-cloning gap* (FPC §3).

**What the agent sees: the terminal.** The NetHack Learning Dataset (NLD-AA, the expert data
FPC clones) records only the terminal: its characters, colours and cursor, and the keys
pressed. A policy cloned from it must read what NLD has, so the observation here is made from
the terminals alone (:class:`.observation.Observer`), online as in a dataset (:mod:`.nld`):

- the map: the terminal's rows 1–21 (characters and colours, 21 × 80 each), and the trail of
  the cells the agent has stood on since it arrived on its level;
- the crop: the 9 × 9 cells of the map around the cursor, where the game puts it on the agent
  (FPC's and NLE's baselines' "glyph crop", made of characters), and the previous step's
  cells in the same window (the terminal hides what the agent stands on: :mod:`.observation`);
- the status: the two bottom lines parsed (:func:`.observation.status`) into NLE's
  ``blstats``' main fields, read as a player reads them, and whether ``--More--`` is shown.

These are concatenated, in that order, into one float vector (:data:`.observation.LAYOUT`);
:class:`~.encoder.NetHackEncoder` splits it again. The top line (messages) is not encoded.

**Saved games.** NLE 1.3 cannot save and restore a game (NetHack-LE/nle#12), but a game is
deterministic given its three seeds (core, display, level generation) and the keys pressed.
A :class:`SavedGame` is those: restoring it replays its actions (NLE runs about 9,000 steps
a second). FPC evaluates each dungeon level from games saved when its expert arrived there;
so does this testbed, with the games of its bot (:mod:`.bot`).

**Success** of an episode is descending: reaching a dungeon level deeper than the one it
started on, alive. A probe (``probe=True``) ends there, and at death or ``max_steps``.

Actions: NetHackScore's 23 (:data:`ACTIONS`: ``--More--``, eight one-step and eight
far moves, up, down, wait, kick, eat, search). Reward: the change of the in-game score
(NetHackScore's; descending to a new deepest level is worth 50). The character is NLE's
default, a neutral human monk; the moon's phase is fixed so that a game does not depend on
the date it is played on. ``info["dlvl"]`` is the dungeon level, ``info["success"]`` whether
the episode has descended.

Version history: v0, the first; v1, the trail, the previous cells in the crop's window
(v0: around the previous cursor) and ``more``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from nle import nethack
from nle.env.tasks import TASK_ACTIONS, NetHackScore

from forgetting_bench.testbeds.nethack.observation import Observer, observation_space

ACTIONS = tuple(int(a) for a in TASK_ACTIONS)
"""The keys of the 23 actions, in NetHackScore's order (the action is an index into it)."""

KEYS = ("glyphs", "blstats", "tty_chars", "tty_colors", "tty_cursor")
"""NLE's observations kept: the terminal (the agent's) and the glyphs and ``blstats`` (the
bot's, and the success's)."""


@dataclass(frozen=True)
class SavedGame:
    """A game as its seeds (NLE's core, display and level-generation seeds) and the actions
    (indices into :data:`ACTIONS`) played since it began; :meth:`NetHackLevels.reset` with
    ``options={"game": saved}`` restores it by replaying them."""

    seeds: tuple[int, int, int]
    actions: tuple[int, ...] = ()

    @classmethod
    def new(cls, rng: np.random.Generator) -> SavedGame:
        """A new game, its seeds drawn from ``rng``."""
        return cls(tuple(int(s) for s in rng.integers(0, 2**31, 3)))  # type: ignore[arg-type]


class NetHackLevels(gym.Env):
    """NetHack seen through its terminal, from a new or a saved game (module docstring).

    ``max_steps`` bounds an episode (agent steps since its start, replayed ones not counted);
    ``probe`` ends it at the success; ``savedir`` makes NLE write each episode's ttyrec and
    the games' xlogfile there (the NLD layout: :mod:`.nld`).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(
        self, max_steps: int = 5_000, probe: bool = False, savedir: str | None = None
    ) -> None:
        self.max_steps, self.probe = max_steps, probe
        self.nle = NetHackScore(
            observation_keys=KEYS, max_episode_steps=10**9, savedir=savedir,
            save_ttyrec_every=1 if savedir else 0, fix_moon_phase=True,
        )  # fmt: skip
        self.action_space = gym.spaces.Discrete(len(ACTIONS))
        self.observation_space = observation_space()
        self.raw: dict[str, np.ndarray] = {}
        self.game = SavedGame((0, 0, 0))
        self._played: list[int] = []
        self.start_level = 1
        self.observer = Observer()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        game = (options or {}).get("game") or SavedGame.new(self.np_random)
        core, display, levels = game.seeds
        self.nle.seed(core, display, reseed=False, lgen=levels)
        self.raw, _ = self.nle.reset()
        self.observer = Observer()
        obs = self._observe()
        for action in game.actions:  # observed as played: the trail, the previous cells
            self.raw, _, terminated, truncated, _ = self.nle.step(action)
            if terminated or truncated:
                raise ValueError(f"a saved game ended while it was replayed: {game.seeds}")
            obs = self._observe()
        self.game, self._played = game, []
        self.start_level = self.level
        return obs, self._info(False)

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.raw, reward, terminated, _, _ = self.nle.step(int(action))
        self._played.append(int(action))
        success = not terminated and self.level > self.start_level
        terminated = terminated or (self.probe and success)
        truncated = not terminated and len(self._played) >= self.max_steps
        return self._observe(), float(reward), terminated, truncated, self._info(success)

    def save(self) -> SavedGame:
        """The game as it is now."""
        return SavedGame(self.game.seeds, self.game.actions + tuple(self._played))

    @property
    def level(self) -> int:
        """The dungeon level the agent is on."""
        return int(self.raw["blstats"][nethack.NLE_BL_DEPTH])

    def quit(self) -> None:
        """End the game as NetHack ends one that is quit (its xlogfile then records it: what a
        dataset of its ttyrecs needs, :mod:`.nld`)."""
        self.nle._quit_game(self.nle.last_observation, False)

    def close(self) -> None:
        self.nle.close()

    def _observe(self) -> np.ndarray:
        raw = self.raw
        return self.observer.observe(raw["tty_chars"], raw["tty_colors"], raw["tty_cursor"])

    def _info(self, success: bool) -> dict[str, Any]:
        return {"dlvl": self.level, "success": success}

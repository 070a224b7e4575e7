"""Trajectories in the NetHack Learning Dataset's layout (NLD, Hambro et al. 2022): what FPC's
NetHack agent is cloned from (NLD-AA), read into the testbed's observations and actions.

An NLD dataset is a directory of games, each a ttyrec (``*.ttyrec3.bz2``: the terminal's
frames and the keys pressed) with an ``xlogfile`` line (how the game ended), indexed by an
SQLite database that ``nle.dataset`` builds and reads. NLE writes the same files for the games
it plays (``savedir``), so :func:`index` makes a dataset of any NLE output directory, this
testbed's bot's included; NLD-AA itself is indexed by ``nle.dataset.populate_db``'s
``add_altorg_directory`` into a database :func:`load` reads the same way.

:func:`load` turns each frame into its observation (an :class:`.observation.Observer` per game,
fed the game's kept frames in order, as the agent is fed its steps) and its key into the action
of :data:`.env.ACTIONS` it is.
Frames whose key is none of them (a human's other commands; the space and escape NLE presses
itself past ``--More--`` and questions, which the agent never sees), and frames where the
game asks a yes/no question (``[yn]``, ``[ynq]``: its ``y`` is an answer, not a move), are
dropped and counted.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from pathlib import Path

import nle.dataset as nld
import numpy as np

from forgetting_bench.testbeds.nethack.env import ACTIONS
from forgetting_bench.testbeds.nethack.observation import OBSERVATION_SIZE, Observer

SEQUENCE = 256
"""Frames read per batch."""

_ACTION = np.full(256, -1, np.int64)
_ACTION[list(ACTIONS)] = np.arange(len(ACTIONS))


@dataclass(frozen=True)
class Trajectories:
    """Frames of a dataset with their actions: ``observations`` (n, OBSERVATION_SIZE) float32,
    ``actions`` (n,) int64, ``games`` (n,) the NLD game id of each; ``dropped``: frames whose
    key is no action."""

    observations: np.ndarray
    actions: np.ndarray
    games: np.ndarray
    dropped: int


def index(directory: Path, name: str, database: Path) -> None:
    """Add the NLE output under ``directory`` (its subdirectories' ttyrecs and xlogfiles) to
    ``database`` (created if missing) as the dataset ``name``."""
    with contextlib.redirect_stdout(io.StringIO()):  # nle.dataset prints what it adds
        if not nld.db.exists(str(database)):
            nld.db.create(str(database))
        nld.populate_db.add_nledata_directory(str(directory), name, str(database))


def load(database: Path, name: str, games: int | None = None) -> Trajectories:
    """Every frame of dataset ``name`` in ``database`` whose key is an action, in the order of
    the games' ids; of its first ``games`` games only, if given."""
    with nld.db.db(filename=str(database)) as connection:
        ids = sorted(row[1] for row in nld.db.get_games(name, connection))
    dataset = nld.TtyrecDataset(
        name, batch_size=1, seq_length=SEQUENCE, dbfilename=str(database), shuffle=False,
        gameids=ids[:games],
    )  # fmt: skip
    observations, actions, games, dropped = [], [], [], 0
    observers: dict[int, Observer] = {}
    for batch in dataset:
        ids, keys = batch["gameids"][0], batch["keypresses"][0]
        for t in np.flatnonzero(ids):  # id 0: padding after the last game
            action = _ACTION[keys[t]]
            if action < 0 or b"[yn" in bytes(batch["tty_chars"][0, t, 0]):
                dropped += 1
                continue
            game = int(ids[t])
            if game not in observers:
                observers[game] = Observer()
            observations.append(observers[game].observe(
                batch["tty_chars"][0, t], batch["tty_colors"][0, t], batch["tty_cursor"][0, t]
            ))  # fmt: skip
            actions.append(action)
            games.append(game)
    return Trajectories(
        np.asarray(observations, np.float32).reshape(-1, OBSERVATION_SIZE),
        np.asarray(actions, np.int64), np.asarray(games, np.int64), dropped,
    )  # fmt: skip

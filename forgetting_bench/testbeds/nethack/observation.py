"""What the NetHack agent observes, made of the terminal alone (:mod:`.env` says why): the map,
the trail, the crop around the cursor, the previous step's cells there, and the status lines
parsed; no NLE needed (the config and the encoder read the layout without the ``nethack``
extra).

Two parts hold what the terminal of one step does not show, read from the terminals before it
(as NLE's baselines' recurrent core would have to):

- **The previous step's cells around the cursor.** The terminal hides what the agent stands
  on: on the down stairs it shows ``@``, not ``>``. The cells of the step before, in the same
  window, show the stairs it has just stepped onto at the crop's centre.
- **The trail**: the map cells the agent has stood on since it arrived on its dungeon level
  (the cursor's cells on terminals without ``--More--``, cleared when the status line's
  ``Dlvl`` changes). It is what an explorer remembers and the map does not show, and what the
  bot's exploration depends on (:mod:`.bot`): without it a memoryless clone could not copy
  where the bot goes next.

:class:`Observer` turns a game's terminals, in order, into observations (:data:`LAYOUT`).
"""

from __future__ import annotations

import re

import gymnasium as gym
import numpy as np

ROWS, COLUMNS = 21, 80
"""The map's rows (the terminal's 1–21) and columns."""

CROP = 9
"""The crop's side (cells)."""

STATUS = ("strength", "dexterity", "constitution", "intelligence", "wisdom", "charisma",
          "depth", "gold", "hit_points", "max_hit_points", "energy", "max_energy",
          "armour_class", "experience_level", "time", "hungry", "weak", "more")  # fmt: skip
"""The status features, as the bottom lines show them (``hungry``, ``weak``: 0 or 1), and
``more``: whether the terminal shows ``--More--`` (the message line itself is not encoded)."""

MAP_SIZE, CROP_SIZE = ROWS * COLUMNS, CROP * CROP

LAYOUT = {
    "chars": MAP_SIZE, "colours": MAP_SIZE, "trail": MAP_SIZE,
    "crop_chars": CROP_SIZE, "crop_colours": CROP_SIZE,
    "previous_chars": CROP_SIZE, "previous_colours": CROP_SIZE, "status": len(STATUS),
}  # fmt: skip
"""The observation's parts, in order, and their lengths: the map's characters and colours
(21 × 80 each) and the trail (1 on a cell stood on), the crop's characters and colours, the
previous step's characters and colours in the crop's window, and the status."""

OBSERVATION_SIZE = sum(LAYOUT.values())

_DEPTH, _MORE = STATUS.index("depth"), STATUS.index("more")


def observation_space() -> gym.spaces.Box:
    """The observations' space: a cell's character (0–255) and colour (0–31, NLE's), the
    status' values as NetHack keeps them (32-bit integers)."""
    cells = OBSERVATION_SIZE - len(STATUS)
    low = np.concatenate([np.zeros(cells), np.full(len(STATUS), -(2.0**31))])
    high = np.concatenate([np.full(cells, 255.0), np.full(len(STATUS), 2.0**31)])
    return gym.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)


_FIELDS = {
    name: re.compile(pattern)
    for name, pattern in {
        "strength": r"St:(\d+)", "dexterity": r"Dx:(\d+)", "constitution": r"Co:(\d+)",
        "intelligence": r"In:(\d+)", "wisdom": r"Wi:(\d+)", "charisma": r"Ch:(\d+)",
        "depth": r"Dlvl:(\d+)", "gold": r"\$:(\d+)", "hit_points": r"HP:(-?\d+)\(",
        "max_hit_points": r"HP:-?\d+\((\d+)\)", "energy": r"Pw:(\d+)\(",
        "max_energy": r"Pw:\d+\((\d+)\)", "armour_class": r"AC:(-?\d+)",
        "experience_level": r"(?:Xp|Exp|HD):(\d+)", "time": r"T:(\d+)",
    }.items()
}  # fmt: skip


def status(tty_chars: np.ndarray) -> np.ndarray:
    """The :data:`STATUS` features (float32) read from the terminal (24 × 80 characters): the
    fields from its two bottom lines (a field they do not show is 0; NetHack shows St 18/xx as
    18), ``more`` from all of it."""
    text = " ".join(bytes(row).decode("latin-1") for row in tty_chars[-2:])
    values = [float(m.group(1)) if (m := pattern.search(text)) else 0.0
              for pattern in _FIELDS.values()]  # fmt: skip
    words = text.split()
    values += [float("Hungry" in words), float("Weak" in words or "Fainting" in words)]
    values.append(float(b"--More--" in tty_chars.tobytes()))
    return np.asarray(values, np.float32)


def shows_more(features: np.ndarray) -> bool:
    """Whether ``features`` (:func:`status`) say the terminal shows ``--More--``."""
    return bool(features[_MORE])


class Trail:
    """The map cells the agent has stood on since it arrived on its level (module docstring),
    as a (ROWS, COLUMNS) float32 array of 0 and 1: :attr:`cells`."""

    def __init__(self) -> None:
        self.cells = np.zeros((ROWS, COLUMNS), np.float32)
        self.depth = 0.0

    def update(self, tty_cursor: np.ndarray, features: np.ndarray) -> None:
        """Mark the cursor's cell, after clearing the trail if ``features``' depth (a terminal's
        :func:`status`) is another level's; a terminal that shows ``--More--`` (its cursor on
        the message) or no depth changes nothing."""
        depth = float(features[_DEPTH])
        if not depth or shows_more(features):
            return
        if depth != self.depth:
            self.cells, self.depth = np.zeros_like(self.cells), depth
        row, column = int(tty_cursor[0]) - 1, int(tty_cursor[1])
        if 0 <= row < ROWS and 0 <= column < COLUMNS:
            self.cells[row, column] = 1.0


def _window(grid: np.ndarray, row: int, column: int) -> np.ndarray:
    """The :data:`CROP` × :data:`CROP` cells of ``grid`` (the map) centred on (row, column),
    clamped into the map, padded with 0 beyond it."""
    half = CROP // 2
    padded = np.pad(grid, half)
    r = min(max(row, 0), ROWS - 1) + half
    c = min(max(column, 0), COLUMNS - 1) + half
    return padded[r - half : r + half + 1, c - half : c + half + 1]


class Observer:
    """The observations (:data:`LAYOUT`) of one game's terminals, in the order they were shown:
    it keeps the previous terminal's map and the :class:`Trail`."""

    def __init__(self) -> None:
        self.trail = Trail()
        self._previous: tuple[np.ndarray, np.ndarray] | None = None

    def observe(
        self, tty_chars: np.ndarray, tty_colors: np.ndarray, tty_cursor: np.ndarray
    ) -> np.ndarray:
        """The observation of the next terminal, ``tty_chars`` and ``tty_colors`` (24 × 80) and
        ``tty_cursor`` (row, column); at a game's first, its previous cells are its own."""
        chars = tty_chars[1 : 1 + ROWS].astype(np.float32)
        colours = tty_colors[1 : 1 + ROWS].astype(np.float32)
        features = status(tty_chars)
        self.trail.update(tty_cursor, features)
        previous_chars, previous_colours = self._previous or (chars, colours)
        self._previous = chars, colours
        row, column = int(tty_cursor[0]) - 1, int(tty_cursor[1])
        parts = [chars, colours, self.trail.cells,
                 *(_window(grid, row, column)
                   for grid in (chars, colours, previous_chars, previous_colours)),
                 features]  # fmt: skip
        return np.concatenate([p.ravel() for p in parts]).astype(np.float32)

"""What the NetHack agent observes, made of the terminal alone (:mod:`.env` says why): the map,
the crop around the cursor, the previous step's crop, and the status lines parsed; no NLE
needed (the config and the encoder read the layout without the ``nethack`` extra).

The previous step's crop is there because the terminal hides what the agent stands on: on the
down stairs it shows ``@``, not ``>``. With the crop of the step before, a policy sees the
stairs it has just stepped onto (as NLE's baselines do with their recurrent core); without it,
a clone of the bot, which descends as soon as it arrives on the stairs, could not tell when to.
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
          "armour_class", "experience_level", "time", "hungry", "weak")  # fmt: skip
"""The status features, as the bottom lines show them (``hungry``, ``weak``: 0 or 1)."""

MAP_SIZE, CROP_SIZE = ROWS * COLUMNS, CROP * CROP

FRAME_SIZE = 2 * MAP_SIZE + 2 * CROP_SIZE + len(STATUS)
"""One terminal's encoding (:func:`encode`): map characters and colours, crop characters and
colours, status."""

OBSERVATION_SIZE = FRAME_SIZE + 2 * CROP_SIZE
"""The observation's length (:func:`observe`): map characters and colours, crop characters and
colours, the previous step's crop characters and colours, status."""

_CROP_END = 2 * MAP_SIZE + 2 * CROP_SIZE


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
    """The :data:`STATUS` features (float32) read from the terminal's two bottom lines; a field
    the lines do not show is 0 (NetHack shows St 18/xx as 18)."""
    text = " ".join(bytes(row).decode("latin-1") for row in tty_chars[-2:])
    values = [float(m.group(1)) if (m := pattern.search(text)) else 0.0
              for pattern in _FIELDS.values()]  # fmt: skip
    words = text.split()
    values += [float("Hungry" in words), float("Weak" in words or "Fainting" in words)]
    return np.asarray(values, np.float32)


def encode(tty_chars: np.ndarray, tty_colors: np.ndarray, tty_cursor: np.ndarray) -> np.ndarray:
    """The frame (:data:`FRAME_SIZE`) of one terminal: ``tty_chars`` and ``tty_colors``
    (24 × 80), ``tty_cursor`` (row, column)."""
    chars = tty_chars[1 : 1 + ROWS].astype(np.float32)
    colours = tty_colors[1 : 1 + ROWS].astype(np.float32)
    half = CROP // 2
    row, column = int(tty_cursor[0]) - 1, int(tty_cursor[1])
    crops = []
    for grid in (chars, colours):
        padded = np.pad(grid, half)
        r = min(max(row, 0), ROWS - 1) + half
        c = min(max(column, 0), COLUMNS - 1) + half
        crops.append(padded[r - half : r + half + 1, c - half : c + half + 1])
    parts = [chars, colours, *crops, status(tty_chars)]
    return np.concatenate([p.ravel() for p in parts]).astype(np.float32)


def observe(frame: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """The observation at ``frame`` (:func:`encode`) after ``previous``, the frame of the step
    before (at an episode's start: ``frame`` itself)."""
    crop = slice(2 * MAP_SIZE, _CROP_END)
    return np.concatenate([frame[:_CROP_END], previous[crop], frame[_CROP_END:]])

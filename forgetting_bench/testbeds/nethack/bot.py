"""The expert of the NetHack testbed: a bot that descends (FPC clones NLD-AA's human experts,
which cannot be downloaded here).

:class:`DescendingBot` acts on what the agent's observation shows (:mod:`.observation`), so
that a memoryless clone can copy it: the map as displayed (NLE's glyphs, which the terminal's
characters and colours draw), the previous step's display under it, the trail of the cells it
has stood on on this level, and whether ``--More--`` is shown. It plays the dungeon's main
line: at ``--More--`` it confirms; if it has just stepped onto the down stairs it descends; if
the map shows them it walks there (the shortest path over walkable cells); otherwise it walks
to the nearest cell off its trail next to unexplored rock, and when there is none (or in 5% of
its steps) it searches (70%) or moves at random. It does not see the cell it stands on
unless it has just stepped onto it (the previous display), and leaves a cell it does not see
as it would a door (never diagonally).

:func:`play` records a game: the saved game at the bot's arrival on each level (what each
level is evaluated from) and, in an env with a ``savedir``, its ttyrec (what π_pre is cloned
from, read back by :mod:`.nld`).
"""

from __future__ import annotations

from collections import deque

import numpy as np
from nle import nethack

from forgetting_bench.seeding import derive_seed
from forgetting_bench.testbeds.nethack.env import ACTIONS, NetHackLevels, SavedGame
from forgetting_bench.testbeds.nethack.observation import Trail, shows_more, status

MORE, DOWN, SEARCH = (ACTIONS.index(ord(key)) for key in ("\r", ">", "s"))
"""The actions the bot takes besides moving."""

MOVES = {(-1, 0): "k", (0, 1): "l", (1, 0): "j", (0, -1): "h",
         (-1, 1): "u", (1, 1): "n", (1, -1): "b", (-1, -1): "y"}  # fmt: skip
"""The one-step moves: (row, column) offset → NetHack's key."""

_MOVE_ACTIONS = {offset: ACTIONS.index(ord(key)) for offset, key in MOVES.items()}

STONE, DOWNSTAIRS = 0, 24
"""NetHack 3.6's map symbols (``defsym`` order) for unexplored rock and the down stairs."""

_WALKABLE = {12, 13, 14, 15, 16, *range(19, 32), 33}
"""Doorways and doors (closed ones open when walked into), floor, corridors, stairs, ladders,
altars, graves, thrones, sinks, fountains, ice."""

_DOORS = {13, 14, 15, 16}
"""Doors, which cannot be entered or left diagonally."""


def _symbols() -> tuple[np.ndarray, np.ndarray]:
    """For every glyph: its map symbol (−1 if it is none) and whether the bot may walk on it
    (a walkable symbol, or an object or monster standing on the floor)."""
    glyphs = range(nethack.MAX_GLYPH)
    symbol = np.asarray([g - nethack.GLYPH_CMAP_OFF if nethack.glyph_is_cmap(g) else -1
                         for g in glyphs])  # fmt: skip
    walkable = np.asarray([
        s in _WALKABLE or (s < 0 and (nethack.glyph_is_object(g) or nethack.glyph_is_monster(g)))
        for g, s in zip(glyphs, symbol, strict=True)
    ])  # fmt: skip
    return symbol, walkable


SYMBOL, WALKABLE = _symbols()


class DescendingBot:
    """The bot (module docstring); its random choices drawn from ``seed``. What it keeps between
    steps is what the observation holds: the previous step's display and the trail."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.trail = Trail()
        self.previous: np.ndarray | None = None

    def act(self, raw: dict[str, np.ndarray]) -> int:
        """The action at NLE's observation ``raw`` (:data:`.env.KEYS`), the game's next."""
        features = status(raw["tty_chars"])
        self.trail.update(raw["tty_cursor"], features)
        previous, self.previous = self.previous, raw["glyphs"].copy()
        if shows_more(features):
            return MORE
        blstats = raw["blstats"]
        here = (int(blstats[nethack.NLE_BL_Y]), int(blstats[nethack.NLE_BL_X]))
        under = SYMBOL[previous[here]] if previous is not None else -1
        if under == DOWNSTAIRS:
            return DOWN
        symbols = SYMBOL[raw["glyphs"]]
        # The display shows the bot, not its cell: unless it has just stepped onto it, the
        # cell may be a door, which is not left diagonally.
        symbols[here] = under if under >= 0 else min(_DOORS)
        walkable = WALKABLE[raw["glyphs"]]
        stairs = {tuple(p) for p in np.argwhere(symbols == DOWNSTAIRS)}
        step = self._step(symbols, walkable, here, stairs.__contains__) if stairs else None
        if step is None and self.rng.random() > 0.05:
            unexplored = symbols == STONE
            step = self._step(symbols, walkable, here, lambda p: self._frontier(p, unexplored))
        if step is not None:
            return _MOVE_ACTIONS[step]
        if self.rng.random() < 0.7:
            return SEARCH
        return int(self.rng.choice(list(_MOVE_ACTIONS.values())))

    def _frontier(self, cell: tuple[int, int], unexplored: np.ndarray) -> bool:
        r, c = cell
        return not self.trail.cells[cell] and bool(unexplored[max(r - 1, 0) : r + 2,
                                                          max(c - 1, 0) : c + 2].any())  # fmt: skip

    @staticmethod
    def _step(
        symbols: np.ndarray, walkable: np.ndarray, start: tuple[int, int], goal
    ) -> tuple[int, int] | None:
        """The first move of a shortest path over ``walkable`` cells (doors, by their map
        ``symbols``, not entered or left diagonally) from ``start`` to a cell where ``goal``
        holds (breadth-first), or ``None`` if none is reachable."""
        rows, columns = walkable.shape
        previous = {start: start}
        queue = deque([start])
        while queue:
            cell = queue.popleft()
            if cell != start and goal(cell):
                while previous[cell] != start:
                    cell = previous[cell]
                return cell[0] - start[0], cell[1] - start[1]
            for dr, dc in MOVES:
                nxt = (cell[0] + dr, cell[1] + dc)
                if not (0 <= nxt[0] < rows and 0 <= nxt[1] < columns) or nxt in previous:
                    continue
                if not walkable[nxt]:
                    continue
                diagonal = dr and dc
                if diagonal and (symbols[cell] in _DOORS or symbols[nxt] in _DOORS):
                    continue
                previous[nxt] = cell
                queue.append(nxt)
        return None


def play(env: NetHackLevels, seed: int, steps: int, game: SavedGame | None = None) -> dict:
    """The bot plays a game of ``env`` (new, drawn from ``seed``, or ``game``) for at most
    ``steps`` steps (or ``env``'s ``max_steps``), then quits it if it is not over. Returns
    ``arrivals`` (dungeon level → the saved game when the bot first arrived there; the game's
    start for its first level), ``deepest`` and ``steps``."""
    _, info = env.reset(seed=seed, options={"game": game} if game else None)
    bot = DescendingBot(derive_seed(seed, "nethack/bot"))
    arrivals = {info["dlvl"]: env.save()}
    terminated = truncated = False
    played = 0
    while not (terminated or truncated) and played < steps:
        _, _, terminated, truncated, info = env.step(bot.act(env.raw))
        played += 1
        if not terminated and info["dlvl"] not in arrivals:
            arrivals[info["dlvl"]] = env.save()
    if not terminated:
        env.quit()
    return {"arrivals": arrivals, "deepest": max(arrivals), "steps": played}

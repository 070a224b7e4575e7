"""Schedules of a growing action space: which levels the agent acts at, as training goes on.

A schedule sets the *frontier* ``g``, a real number from 0 (the coarsest level) to ``L − 1`` (the
finest), and the mixture over levels follows from it (:func:`frontier_mixture`): the mass
``1 − keep`` is shared between the two levels around ``g`` (all of it on level ``g`` when ``g`` is
a whole number), and ``keep`` stays on the coarsest level (0: growing leaves it; > 0: it stays in
the mixture, FPC's question of whether growth forgets the coarse skills). Growing moves the
frontier, and so the mass, to the finer levels.

- :class:`Fixed`: a constant frontier (``L − 1``: the finest level alone). Under population-based
  training (:mod:`forgetting_bench.testbeds.gas.pbt`) the frontier is a hyperparameter that PBT
  mutates.
- :class:`Linear`: from 0 to ``L − 1`` between two step counts.
- :class:`Triggered`: one level further each time the agent's recent performance (the mean
  return of its last ``window`` episodes) reaches ``threshold``, at most once per ``window``
  episodes.

A schedule is called with the training's step count and the returns of the episodes ended so
far, and returns the frontier; :meth:`Schedule.state_dict` is what a checkpoint must keep of it.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from forgetting_bench.errors import ConfigError


def frontier_mixture(frontier: float, levels: int, keep: float = 0.0) -> np.ndarray:
    """``(levels,)``: the mixture over levels at ``frontier`` (module docstring)."""
    if not 0 <= frontier <= levels - 1:
        raise ValueError(f"frontier {frontier}: between 0 and {levels - 1}")
    if not 0 <= keep <= 1:
        raise ValueError(f"keep {keep}: a probability, 0 .. 1")
    low = int(np.floor(frontier))
    mixture = np.zeros(levels)
    mixture[low] = 1.0 - (frontier - low)
    if low + 1 < levels:
        mixture[low + 1] = frontier - low
    mixture *= 1.0 - keep
    mixture[0] += keep
    return mixture


@dataclass
class Schedule(ABC):
    """Where the frontier is; ``levels`` is ``L``, ``keep`` the coarsest level's kept mass."""

    levels: int
    keep: float = 0.0

    def __post_init__(self) -> None:
        if self.levels < 1:
            raise ConfigError(f"levels {self.levels}: at least 1")
        if not 0 <= self.keep <= 1:
            raise ConfigError(f"keep {self.keep}: a probability, 0 .. 1")

    @abstractmethod
    def frontier(self, steps: int, returns: Sequence[float]) -> float:
        """The frontier after ``steps`` environment steps, given the returns of the episodes
        ended so far, in order (a schedule may keep state: call it once per update)."""

    def state_dict(self) -> dict[str, Any]:
        """What a resumed run needs (nothing, for a schedule of the step count alone)."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state:
            raise ValueError(f"{type(self).__name__} keeps no state; got {sorted(state)}")


@dataclass
class Fixed(Schedule):
    """A constant frontier (default: the finest level)."""

    level: float | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.level is None:
            self.level = float(self.levels - 1)
        if not 0 <= self.level <= self.levels - 1:
            raise ConfigError(f"level {self.level}: between 0 and {self.levels - 1}")

    def frontier(self, steps: int, returns: Sequence[float]) -> float:
        assert self.level is not None
        return self.level


@dataclass
class Linear(Schedule):
    """The frontier from 0 at ``start`` steps to ``L − 1`` at ``end`` steps, linearly."""

    start: int = 0
    end: int = 1

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0 <= self.start < self.end:
            raise ConfigError(f"start {self.start}, end {self.end}: need 0 ≤ start < end")

    def frontier(self, steps: int, returns: Sequence[float]) -> float:
        progress = np.clip((steps - self.start) / (self.end - self.start), 0.0, 1.0)
        return float(progress * (self.levels - 1))


@dataclass
class Triggered(Schedule):
    """One level further when the mean return of the last ``window`` episodes reaches
    ``threshold``, with at least ``window`` episodes at each level."""

    threshold: float = 0.0
    window: int = 10
    level: int = 0
    grown_at: list[int] = field(default_factory=list)
    """The step counts at which it grew."""
    _since: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.window < 1:
            raise ConfigError(f"window {self.window}: at least 1 episode")

    def frontier(self, steps: int, returns: Sequence[float]) -> float:
        episodes = len(returns)
        if (
            self.level < self.levels - 1
            and episodes - self._since >= self.window
            and np.mean(returns[-self.window :]) >= self.threshold
        ):
            self.level += 1
            self._since = episodes
            self.grown_at.append(steps)
        return float(self.level)

    def state_dict(self) -> dict[str, Any]:
        return {"level": self.level, "since": self._since, "grown_at": list(self.grown_at)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.level, self._since = int(state["level"]), int(state["since"])
        self.grown_at = [int(s) for s in state["grown_at"]]

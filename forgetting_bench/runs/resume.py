"""Resuming a run that trains in chunks between evaluation points: what it has measured so far
(:class:`Record`) and the newest checkpoint that loads (:func:`resume`).

A testbed's run writes, at every evaluation point but the last, a checkpoint holding its
learner's state and its :class:`Record`; called again after a kill, it resumes from the newest
whole checkpoint that loads, discarding (and saying so on stderr) any that is damaged or fails
to load, and truncating the SB3 log to the step it resumes from.
"""

from __future__ import annotations

import json
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from forgetting_bench.agents.sb3_logging import truncate_log
from forgetting_bench.errors import CheckpointError
from forgetting_bench.runs.checkpoints import Checkpoints
from forgetting_bench.runs.rundir import CHECKPOINTS, SB3_LOG
from forgetting_bench.storage import atomic_write_text


@dataclass
class Record:
    """What a run has measured so far: a metrics row and, for a learner that has them, the
    per-state log-likelihoods ``(2, n)`` (the expert's and π_pre's actions) per evaluation
    point; kept in checkpoints."""

    rows: list[dict] = field(default_factory=list)
    logliks: list[np.ndarray] = field(default_factory=list)

    def add(self, row: dict, loglik: np.ndarray | None) -> None:
        self.rows.append(row)
        if loglik is not None:
            self.logliks.append(loglik)

    def arrays(self) -> dict[str, np.ndarray]:
        if not self.logliks:
            return {}
        stacked = np.stack(self.logliks)
        return {"expert_loglik": stacked[:, 0], "prior_loglik": stacked[:, 1]}

    def save(self, directory: Path) -> None:
        atomic_write_text(directory / "rows.json", json.dumps(self.rows))
        if self.logliks:
            np.save(directory / "loglik.npy", np.stack(self.logliks))

    @classmethod
    def load(cls, directory: Path) -> Record:
        rows = json.loads((directory / "rows.json").read_text(encoding="utf-8"))
        logliks = directory / "loglik.npy"
        return cls(rows, list(np.load(logliks)) if logliks.exists() else [])


def resume(load: Callable[[Path], None], work_dir: Path, every: int) -> tuple[Record, int] | None:
    """Resume from the newest checkpoint in ``work_dir`` that is whole and loads (``load``: the
    learner's, from a checkpoint directory), returning its record and the next evaluation step
    (``every`` steps on); damaged or unloadable ones are discarded (saying so). None: start
    afresh."""
    checkpoints = Checkpoints(work_dir / CHECKPOINTS)

    def say(line: str) -> None:
        print(f"forgetting-bench: {work_dir.name}: {line}", file=sys.stderr)

    for line in checkpoints.discard_damaged():
        say(line)
    while (latest := checkpoints.latest()) is not None:
        done, directory = latest
        try:
            load(directory)
            record = Record.load(directory)
        except (CheckpointError, OSError, ValueError, KeyError) as error:
            say(f"checkpoint {done} does not load ({error}); discarded")
            checkpoints.discard(done)
            continue
        truncate_log(work_dir / SB3_LOG / "progress.csv", done)
        return record, done + every
    return None


def start_or_resume(
    start: Callable[[], None], load: Callable[[Path], None], work_dir: Path | None, every: int
) -> tuple[Record, int]:
    """:func:`resume` a run in ``work_dir`` or, with no checkpoint that loads (or no
    ``work_dir``), ``start()`` it afresh, clearing the SB3 log a run killed before its first
    checkpoint left; returns the record and the first evaluation step to run."""
    resumed = resume(load, work_dir, every) if work_dir is not None else None
    if resumed is not None:
        return resumed
    start()
    if work_dir is not None:
        shutil.rmtree(work_dir / SB3_LOG, ignore_errors=True)
    return Record(), 0

"""The run directory contract: what one cell leaves on disk, written atomically.

``RESULTS/cells/<run_id>/`` holds

==================  =======================================================================
``config.json``     the cell: ``testbed``, ``method``, ``seed``, resolved ``params``, ``run_id``
``run.json``        ``command`` (argv), ``started_at``, ``system`` (python, platform, package
                    versions, git commit of the source tree when there is one)
``metrics.csv``     tidy metrics: one row per evaluation point, first column ``step``
``summary.json``    headline numbers of the run
``arrays.npz``      per-state data of the probes, for testbeds that record it (robotic)
``COMPLETE``        completion marker (``finished_at``, ``wall_seconds``, ``files``: the size and
                    SHA-256 of each file above), written last
``error.txt``       the traceback, only when the run failed
``sb3/``            SB3's logger output (``progress.csv``, TensorBoard files), robotic runs
``progress.json``   while running: the latest ``step``, ``steps`` and success (resumable runs)
``checkpoints/``    while running: the newest training checkpoint (resumable runs)
==================  =======================================================================

Every file is written to a temporary name and renamed into place, so a file is either absent or
whole; a cell counts as complete only when ``COMPLETE`` exists and every file it lists has its
recorded size and checksum (a cell marked complete whose files do not match is *damaged*, and is
cleared and redone). An incomplete cell is cleared and redone, unless it holds ``checkpoints/``
and the same cell's ``config.json``: then the method resumes from its checkpoint (``run.json``
lists each ``resumed`` attempt). ``RESULTS/matrix.json`` lists every cell ever asked of the
results directory, so a report can say which are missing, and every ``NAME:PRESET`` run into it
(``matrices``), so that a run of another matrix is not mixed in unasked.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import shutil
import sys
from collections.abc import Collection, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from forgetting_bench.errors import ForgettingBenchError, RunDirectoryError
from forgetting_bench.provenance import now, system_info
from forgetting_bench.runs.result import RunResult
from forgetting_bench.storage import (
    atomic_write_arrays,
    atomic_write_json,
    atomic_write_text,
    damage,
    seal,
    to_json,
)

CELLS = "cells"
MATRIX = "matrix.json"
CONFIG, RUN, METRICS, SUMMARY, ARRAYS, COMPLETE, ERROR = (
    "config.json",
    "run.json",
    "metrics.csv",
    "summary.json",
    "arrays.npz",
    "COMPLETE",
    "error.txt",
)
CHECKPOINTS, SB3_LOG, PROGRESS = "checkpoints", "sb3", "progress.json"


class CellLockedError(ForgettingBenchError):
    """The cell is being run by another process."""


def write_progress(run_dir: Path, **progress: Any) -> None:
    """Report a running cell's progress (``step``, ``steps``, latest numbers) to the driver."""
    atomic_write_json(Path(run_dir) / PROGRESS, {**progress, "at": now()})


class RunDirectory:
    """The directory of one cell inside a results directory."""

    def __init__(self, results: Path, run_id: str) -> None:
        self.path = Path(results) / CELLS / run_id
        self.run_id = run_id

    @property
    def marked_complete(self) -> bool:
        """Whether the completion marker exists (whether or not the files it vouches for are
        whole: see :meth:`damage`)."""
        return (self.path / COMPLETE).is_file()

    @property
    def complete(self) -> bool:
        """The cell finished and every file its ``COMPLETE`` vouches for is whole."""
        return self.marked_complete and not self.damage()

    def damage(self) -> list[str]:
        """What is wrong with a cell marked complete: one line per missing, resized or altered
        file of the manifest in ``COMPLETE``, or why the marker itself cannot be read; empty for
        a whole cell (and for one not marked complete, which :attr:`marked_complete` tells)."""
        return damage(self.path) if self.marked_complete else []

    @property
    def failed(self) -> bool:
        return not self.complete and (self.path / ERROR).is_file()

    def start(self, cell: Mapping[str, Any], command: list[str]) -> None:
        """Record the cell and the command. What an earlier, incomplete attempt left is cleared,
        unless it left a checkpoint of the same cell to resume from; so is a damaged cell (marked
        complete, files not matching)."""
        record = json.loads(to_json({**cell, "run_id": self.run_id}))
        resumable = (self.path / CHECKPOINTS).is_dir() and not self.marked_complete
        if resumable and self._same_cell(record):
            (self.path / ERROR).unlink(missing_ok=True)
            run = self._json(RUN)
            run.setdefault("resumed", []).append({"command": command, "at": now()})
            atomic_write_json(self.path / RUN, run)
            return
        if self.path.exists():
            shutil.rmtree(self.path)
        self.path.mkdir(parents=True)
        atomic_write_json(self.path / CONFIG, record)
        atomic_write_json(
            self.path / RUN, {"command": command, "started_at": now(), "system": system_info()}
        )

    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Hold the cell's lock file (``cells/.<run_id>.lock``, an ``flock``) while open;
        :class:`CellLockedError` if another process holds it."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path.parent / f".{self.run_id}.lock", "a") as handle:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise CellLockedError(
                    f"cell {self.run_id} is being run by another process; not run twice"
                ) from None
            try:
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    def _same_cell(self, record: dict[str, Any]) -> bool:
        try:
            return self.config() == record and isinstance(self._json(RUN), dict)
        except RunDirectoryError:
            return False

    def finish(self, result: RunResult, wall_seconds: float) -> None:
        """Write metrics, summary and arrays, then the completion marker; drop the checkpoints."""
        atomic_write_text(self.path / METRICS, result.metrics.to_csv(index=False))
        atomic_write_json(self.path / SUMMARY, result.summary)
        if result.arrays:
            atomic_write_arrays(self.path / ARRAYS, result.arrays)
        vouched = [n for n in (CONFIG, RUN, METRICS, SUMMARY, ARRAYS) if (self.path / n).is_file()]
        seal(self.path, vouched, finished_at=now(), wall_seconds=round(wall_seconds, 3))
        shutil.rmtree(self.path / CHECKPOINTS, ignore_errors=True)
        (self.path / PROGRESS).unlink(missing_ok=True)

    def progress(self) -> dict[str, Any] | None:
        """The running cell's last ``progress.json``, if it wrote one."""
        try:
            return self._json(PROGRESS)
        except RunDirectoryError:
            return None

    def fail(self, traceback_text: str) -> None:
        atomic_write_text(self.path / ERROR, traceback_text)

    # Reading ------------------------------------------------------------------------------

    def config(self) -> dict[str, Any]:
        return self._json(CONFIG)

    def summary(self) -> dict[str, Any]:
        return self._json(SUMMARY)

    def arrays(self) -> dict[str, np.ndarray]:
        try:
            with np.load(self.path / ARRAYS) as data:
                return dict(data)
        except (OSError, ValueError) as error:
            raise RunDirectoryError(f"cannot read {self.path / ARRAYS}: {error}") from None

    def metrics(self) -> pd.DataFrame:
        try:
            return pd.read_csv(self.path / METRICS)
        except (OSError, ValueError) as error:
            raise RunDirectoryError(f"cannot read {self.path / METRICS}: {error}") from None

    def _json(self, name: str) -> dict[str, Any]:
        try:
            return json.loads((self.path / name).read_text(encoding="utf-8"))
        except (OSError, ValueError) as error:
            raise RunDirectoryError(f"cannot read {self.path / name}: {error}") from None


def _read_matrix_record(results: Path) -> dict[str, Any] | None:
    path = Path(results) / MATRIX
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(record, dict) or not all("run_id" in c for c in record["cells"]):
            raise ValueError("not a matrix record")
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise RunDirectoryError(f"corrupt {path}: {error}; move it away to start afresh") from None
    return record


def matrix_label(source: str, preset: str) -> str:
    """``NAME:PRESET`` of the matrix given as ``source`` (a shipped name or a path, optionally
    with ``:PRESET``) and run with ``preset``."""
    target = source.rpartition(":")[0] if ":" in source else source
    return f"{Path(target).stem}:{preset}"


def recorded_matrices(results: Path, run_ids: Collection[str]) -> list[str]:
    """What ``results`` already holds: the ``NAME:PRESET`` of every matrix run into it, as
    ``matrix.json`` records them. A directory whose ``matrix.json`` predates that record, or that
    has none, is described by its cells instead: ``"N cells"`` for those of them not among
    ``run_ids`` (the cells of the matrix about to run), if any."""
    record = _read_matrix_record(results)
    if record is not None and isinstance(record.get("matrices"), list):
        return [str(label) for label in record["matrices"]]
    known = {c["run_id"] for c in record["cells"]} if record is not None else set()
    cells = Path(results) / CELLS
    if cells.is_dir():
        known |= {p.name for p in cells.iterdir() if p.is_dir()}
    others = known - set(run_ids)
    if not others:
        return []
    return [f"{len(others)} cell{'s' if len(others) > 1 else ''} of another matrix"]


def record_matrix(
    results: Path,
    source: str,
    preset: str,
    cells: list[Mapping[str, Any]],
    name: str | None = None,
) -> None:
    """Merge ``cells`` (dicts with ``run_id``) into ``RESULTS/matrix.json``, and ``NAME:PRESET``
    into its ``matrices`` (``name`` is the matrix's; default: taken from ``source``)."""
    record = _read_matrix_record(results) or {}
    known = {c["run_id"]: c for c in record.get("cells", [])}
    known.update({c["run_id"]: dict(c) for c in cells})
    label = f"{name}:{preset}" if name is not None else matrix_label(source, preset)
    earlier = record.get("matrices")
    if earlier is None and "last_source" in record:  # written before ``matrices`` was kept
        earlier = [matrix_label(record["last_source"], record["last_preset"])]
    matrices = [m for m in earlier or [] if m != label] + [label]
    atomic_write_json(
        Path(results) / MATRIX,
        {
            "updated_at": now(),
            "matrices": matrices,
            "last_source": source,
            "last_preset": preset,
            "cells": list(known.values()),
        },
    )


def command_line() -> list[str]:
    return [Path(sys.argv[0]).name, *sys.argv[1:]]

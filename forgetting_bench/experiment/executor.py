"""Run matrix cells in parallel, resumably and failure-isolated, on a :class:`Backend`: local
worker processes here, Ray or Slurm in :mod:`forgetting_bench.experiment.scale`.

A job is one cell or, with ``seed_batch`` > 1, a :class:`SeedBatch`: cells that differ only by
seed, of a testbed that can train seeds as one batched computation (:attr:`Testbed.run_seeds`:
RoboticSequence with SAC), each still writing its own run directory.

A cell whose run directory is complete (marked so, and every file it vouches for whole) is
skipped; an incomplete one (killed, crashed) is redone, from its checkpoint if it left one, and a
damaged one (marked complete, a file torn or altered since) is cleared and redone. An exception
in one cell is written to its ``error.txt`` and reported; the other cells go on. Every backend
runs :func:`execute_cell` in its workers, which write the run directories themselves: on a
cluster, the results directory must be on a file system the workers and the driver share.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import multiprocessing
import os
import signal
import sys
import time
import traceback
from collections import deque
from collections.abc import Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from tqdm import tqdm

from forgetting_bench import registry
from forgetting_bench.errors import ConfigError
from forgetting_bench.experiment.matrix import Cell
from forgetting_bench.runs.rundir import CellLockedError, RunDirectory


@dataclass
class MatrixOutcome:
    """What a matrix run did, by run id."""

    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    """run id -> one-line reason."""


POLL_SECONDS = 2.0
"""How often the driver reads the running cells' ``progress.json``."""


class _CellBars:
    """One progress bar per running cell that reports its steps (``progress.json``)."""

    def __init__(self, enabled: bool, mininterval: float) -> None:
        self.enabled, self.mininterval = enabled, mininterval
        self.bars: dict[str, tqdm] = {}

    def update(self, results: Path, cells: Iterable[Cell]) -> None:
        if not self.enabled:
            return
        for cell in cells:
            progress = RunDirectory(results, cell.run_id).progress()
            if progress is None:
                continue
            bar = self.bars.get(cell.run_id)
            if bar is None:
                bar = self.bars[cell.run_id] = tqdm(
                    total=progress["steps"], desc=cell.run_id, unit="step", leave=False,
                    dynamic_ncols=True, mininterval=self.mininterval,
                )  # fmt: skip
            bar.update(progress["step"] - bar.n)
            latest = {k: f"{v:.2f}" for k, v in progress.items() if isinstance(v, float)}
            bar.set_postfix(latest, refresh=False)

    def close(self, run_id: str) -> None:
        if run_id in self.bars:
            self.bars.pop(run_id).close()

    def close_all(self) -> None:
        for run_id in list(self.bars):
            self.close(run_id)


def execute_cell(cell: Cell, results: Path, command: list[str]) -> str | None:
    """Run one cell into its run directory; return None on success, else a one-line reason.

    The cell's lock (``cells/.<run_id>.lock``) is held throughout: a second process asked for
    the same cell at the same time (two drivers on one results directory) is refused instead of
    writing into the same directory.
    """
    try:  # in a fresh worker, what the cell names (its run id too) needs its plugins
        registry.load_plugins(cell.plugins)
    except ConfigError as error:
        return str(error)
    run_dir = RunDirectory(results, cell.run_id)
    start = time.perf_counter()
    try:
        with run_dir.lock():
            if run_dir.complete:  # finished by another process since the driver looked
                return None
            bed = registry.testbeds[cell.testbed]
            run_dir.start(cell.to_dict(), command)
            resume = {"work_dir": run_dir.path} if bed.resumable else {}
            result = bed.run(cell.config, cell.seed, cell.method_config, **resume)
            run_dir.finish(result, time.perf_counter() - start)
    except CellLockedError as error:
        return str(error)
    except Exception as error:
        # If the directory itself is what failed, the reason still reaches the driver.
        with contextlib.suppress(OSError):
            run_dir.fail(traceback.format_exc())
        return f"{type(error).__name__}: {error}"
    return None


@dataclass(frozen=True)
class SeedBatch:
    """Cells that differ only by seed, trained as one seed-batched computation."""

    cells: tuple[Cell, ...]


Job = Cell | SeedBatch
"""What a backend runs: one cell, or a batch of seeds."""


def seed_batches(cells: Sequence[Cell], size: int) -> list[Job]:
    """``cells`` as jobs: those of a testbed that batches seeds (and can batch this cell's
    method) grouped into :class:`SeedBatch` es of at most ``size`` seeds of one configuration,
    in the order their first cell comes; the others (and groups of one) alone."""
    groups: dict[str, list[Cell]] = {}
    for cell in cells:
        bed = registry.testbeds[cell.testbed]
        batchable = size > 1 and bed.batchable(cell.config, cell.method_config)
        # Everything but the seed (a cell's method parameters are a dict: not hashable).
        key = repr(dataclasses.replace(cell, seed=0)) if batchable else cell.run_id
        groups.setdefault(key, []).append(cell)
    jobs: list[Job] = []
    for group in groups.values():
        for start in range(0, len(group), max(size, 1)):
            part = tuple(group[start : start + size])
            jobs.append(part[0] if len(part) == 1 else SeedBatch(part))
    return jobs


def cells_of(job: Job) -> tuple[Cell, ...]:
    return job.cells if isinstance(job, SeedBatch) else (job,)


def execute_seed_batch(
    batch: SeedBatch, results: Path, command: list[str]
) -> dict[str, str | None]:
    """Run a batch of seeds into their run directories (each locked throughout, as
    :func:`execute_cell` locks one); by run id, None on success, else a one-line reason (one
    for every cell of the batch when it fails: they trained as one)."""
    cells = batch.cells
    reasons: dict[str, str | None] = {cell.run_id: None for cell in cells}
    try:
        registry.load_plugins(cells[0].plugins)
    except ConfigError as error:
        return dict.fromkeys(reasons, str(error))
    run_dirs = [RunDirectory(results, cell.run_id) for cell in cells]
    start = time.perf_counter()
    try:
        with contextlib.ExitStack() as locks:
            for run_dir in run_dirs:
                locks.enter_context(run_dir.lock())
            todo = [(c, d) for c, d in zip(cells, run_dirs, strict=True) if not d.complete]
            if not todo:
                return reasons
            bed, first = registry.testbeds[cells[0].testbed], todo[0][0]
            for cell, run_dir in todo:
                run_dir.start(cell.to_dict(), command)
            assert bed.run_seeds is not None
            outcomes = bed.run_seeds(
                first.config, [c.seed for c, _ in todo], first.method_config,
                work_dirs=[d.path for _, d in todo],
            )  # fmt: skip
            elapsed = time.perf_counter() - start
            for (_, run_dir), result in zip(todo, outcomes, strict=True):
                run_dir.finish(result, elapsed)
    except CellLockedError as error:
        return dict.fromkeys(reasons, str(error))
    except Exception as error:
        trace = traceback.format_exc()
        for run_dir in run_dirs:
            if not run_dir.complete:
                with contextlib.suppress(OSError):
                    run_dir.fail(trace)
        return dict.fromkeys(reasons, f"{type(error).__name__}: {error}")
    return reasons


def execute_cell_job(
    job: Job, results: Path, command: list[str], threads: int
) -> str | dict[str, str | None] | None:
    """:func:`execute_cell` (or, for a :class:`SeedBatch`, :func:`execute_seed_batch`) in a
    worker of any backend, with ``threads`` torch threads."""
    import torch

    torch.set_num_threads(threads)
    with contextlib.suppress(RuntimeError):  # settable only before the worker's first parallel op
        torch.set_num_interop_threads(1)
    if isinstance(job, SeedBatch):
        return execute_seed_batch(job, Path(results), command)
    return execute_cell(job, Path(results), command)


def reasons_of(job: Job, outcome: str | dict[str, str | None] | None) -> dict[str, str | None]:
    """A job's outcome by run id (a batch whose worker died fails every cell of it)."""
    if isinstance(outcome, dict):
        return outcome
    return {cell.run_id: outcome for cell in cells_of(job)}


def default_threads(workers: int) -> int:
    """Torch threads per worker: the cores shared evenly, at least one."""
    return max(1, (os.cpu_count() or 1) // workers)


class Backend(Protocol):
    """Where jobs run: submit one, wait for some, read how each ended."""

    def submit(self, job: Job, results: Path, command: list[str]) -> Any:
        """Start the job (:func:`execute_cell_job`); return a handle."""

    def wait(self, handles: list[Any], timeout: float) -> list[Any]:
        """The handles that have finished, waiting at most ``timeout`` seconds for one."""

    def outcome(self, handle: Any) -> str | dict[str, str | None] | None:
        """What :func:`execute_cell_job` returned: None if the finished cell succeeded, else a
        one-line reason (also for a job that died without reporting); a batch's by run id."""

    def close(self, cancel: bool) -> None:
        """Release the workers; with ``cancel``, stop running cells (Ctrl-C)."""


def _init_worker() -> None:
    # The driver handles Ctrl-C and terminates the workers; a worker must not die half-way
    # through writing on its own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # If the driver itself is killed (kill -9), its workers must not go on with the cells they
    # hold: on Linux the kernel kills them with it.
    if sys.platform == "linux":
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        if os.getppid() == 1:  # the driver died before the request was made
            os._exit(1)


PR_SET_PDEATHSIG = 1


class LocalBackend:
    """Spawned worker processes on this machine. They inherit this process's environment, in
    which importing the package pinned the numeric code paths (:mod:`forgetting_bench.numerics`)
    before their numpy and torch load."""

    def __init__(self, workers: int, threads: int) -> None:
        self.threads = threads
        self.pool = ProcessPoolExecutor(
            workers, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker
        )

    def submit(self, job: Job, results: Path, command: list[str]) -> Future:
        return self.pool.submit(execute_cell_job, job, results, command, self.threads)

    def wait(self, handles: list[Future], timeout: float) -> list[Future]:
        return list(wait(handles, timeout=timeout, return_when=FIRST_COMPLETED)[0])

    def outcome(self, handle: Future) -> str | dict[str, str | None] | None:
        try:
            return handle.result()
        except BrokenProcessPool:
            return "the worker process died (killed or crashed)"

    def close(self, cancel: bool) -> None:
        if cancel:
            for child in multiprocessing.active_children():
                child.terminate()
        self.pool.shutdown(wait=not cancel, cancel_futures=cancel)


def run_cells(
    cells: Sequence[Cell],
    results: Path,
    command: list[str],
    workers: int = 1,
    threads_per_worker: int | None = None,
    progress: bool = True,
    backend: Backend | None = None,
    seed_batch: int = 1,
) -> MatrixOutcome:
    """Run every incomplete cell of ``cells``, at most ``workers`` jobs at a time, on
    ``backend`` (default: :class:`LocalBackend` with ``workers`` processes); ``seed_batch``:
    the most seeds of one configuration trained as one job (:func:`seed_batches`).

    An exception in the driver (KeyboardInterrupt, the CLI's SIGTERM) stops the workers and
    is raised again; what was complete stays complete and a rerun resumes.
    """
    todo = [cell for cell in cells if not RunDirectory(results, cell.run_id).complete]
    outcome = MatrixOutcome(skipped=[c.run_id for c in cells if c not in todo])
    if not todo:
        return outcome
    # In a log file (not a terminal) every refresh is a new line: refresh rarely there.
    refresh = 0.1 if sys.stderr.isatty() else 15.0
    bar = tqdm(
        total=len(cells), initial=len(outcome.skipped), unit="cell", desc="matrix",
        disable=not progress, dynamic_ncols=True, mininterval=refresh,
    )  # fmt: skip
    cell_bars = _CellBars(progress, refresh)
    if backend is None:
        backend = LocalBackend(workers, threads_per_worker or default_threads(workers))
    queue, running = deque(seed_batches(todo, seed_batch)), {}
    try:
        while queue or running:
            while queue and len(running) < workers:
                job = queue.popleft()
                running[backend.submit(job, results, command)] = job
            done = backend.wait(list(running), POLL_SECONDS)
            cell_bars.update(results, [c for job in running.values() for c in cells_of(job)])
            for handle in done:
                job = running.pop(handle)
                for run_id, reason in reasons_of(job, backend.outcome(handle)).items():
                    cell_bars.close(run_id)
                    if reason is None:
                        outcome.ran.append(run_id)
                    else:
                        outcome.failed[run_id] = reason
                    bar.update()
                bar.set_postfix(failed=len(outcome.failed), refresh=False)
    except BaseException:
        backend.close(cancel=True)
        raise
    finally:
        cell_bars.close_all()
        bar.close()
    backend.close(cancel=False)
    return outcome

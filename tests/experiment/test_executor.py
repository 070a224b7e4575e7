"""The local executor on real tiny matrices: resume, failure isolation, kills."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from forgetting_bench.experiment.executor import execute_cell, run_cells
from forgetting_bench.experiment.matrix import load_matrix
from forgetting_bench.runs.rundir import CELLS, COMPLETE, METRICS, SUMMARY, RunDirectory


def _cells(path: Path):
    matrix, preset = load_matrix(str(path))
    return matrix.cells(preset)


def _completed(out: Path) -> dict[str, float]:
    return {p.parent.name: p.stat().st_mtime_ns for p in (out / CELLS).glob(f"*/{COMPLETE}")}


def _copy(results: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(results, tmp_path / "out"))


def test_run_writes_the_contract_and_a_rerun_recomputes_nothing(
    tiny_matrix: Path, tiny_results: Path, tmp_path: Path
) -> None:
    """On the session's run of the tiny matrix (``run_cells``, 2 workers, command "test")."""
    cells, out = _cells(tiny_matrix), _copy(tiny_results, tmp_path)
    for cell in cells:
        run_dir = RunDirectory(out, cell.run_id)
        assert run_dir.complete
        assert run_dir.config()["params"] == cell.to_dict()["params"]
        run = json.loads((run_dir.path / "run.json").read_text())
        assert run["command"] == ["test"] and "numpy" in run["system"]["packages"]
        assert list(run_dir.metrics().columns[:1]) == ["step"]
    before = _completed(out)
    again = run_cells(cells, out, ["test"], workers=2, progress=False)
    assert again.ran == [] and sorted(again.skipped) == sorted(before)
    assert _completed(out) == before


def test_an_incomplete_cell_is_redone_with_the_same_numbers(
    tiny_matrix: Path, tiny_results: Path, tmp_path: Path
) -> None:
    cells, out = _cells(tiny_matrix), _copy(tiny_results, tmp_path)
    victim = RunDirectory(out, cells[-1].run_id)
    expected = victim.metrics()
    (victim.path / COMPLETE).unlink()
    (victim.path / METRICS).write_text("step,half-written")
    outcome = run_cells(cells, out, ["test"], progress=False)
    assert outcome.ran == [victim.run_id]
    pd.testing.assert_frame_equal(victim.metrics(), expected)


@pytest.mark.slow
def test_one_failing_cell_does_not_stop_the_others(tiny_matrix: Path, tmp_path: Path) -> None:
    cells, out = _cells(tiny_matrix), tmp_path / "out"
    # A real failure: the cell's directory cannot be created because a file is in the way.
    (out / CELLS).mkdir(parents=True)
    blocked = cells[1].run_id
    (out / CELLS / blocked).write_text("not a directory")
    outcome = run_cells(cells, out, ["test"], workers=2, progress=False)
    assert list(outcome.failed) == [blocked]
    assert (
        "FileExistsError" in outcome.failed[blocked]
        or "NotADirectoryError" in outcome.failed[blocked]
    )
    assert sorted(outcome.ran) == sorted(c.run_id for c in cells if c.run_id != blocked)


# Cells of about a second each: 16 of them leave the interrupt time to land mid-matrix even on a
# loaded machine (with 8, one run under load had finished them all before its Ctrl-C).


def _start(matrix: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "forgetting_bench.cli",
            "run",
            str(matrix),
            "--out",
            str(out),
            "--workers",
            "1",
            "--no-progress",
        ],
        start_new_session=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for_some(out: Path, proc: subprocess.Popen, count: int = 1) -> None:
    deadline = time.monotonic() + 120
    while len(_completed(out)) < count:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.02)


@pytest.mark.slow
def test_a_killed_matrix_resumes_and_matches_an_uninterrupted_run(
    interruptible_matrix: Path, interrupted_reference: Path, tmp_path: Path
) -> None:
    """SIGKILL to the driver and its workers, with no chance to clean up (Ctrl-C and SIGTERM,
    which do clean up, are test_faults' interrupted-run test)."""
    matrix, reference = interruptible_matrix, interrupted_reference
    cells = _cells(matrix)
    out = tmp_path / "out"
    proc = _start(matrix, out)
    _wait_for_some(out, proc)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = _completed(out)
    assert 0 < len(done) < len(cells)
    for run_id in done:  # complete means whole
        assert (out / CELLS / run_id / METRICS).is_file() and (
            out / CELLS / run_id / SUMMARY
        ).is_file()

    proc = _start(matrix, out)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr
    assert f"{len(cells) - len(done)} ran, {len(done)} already complete, 0 failed" in stdout
    for cell in cells:
        pd.testing.assert_frame_equal(
            RunDirectory(out, cell.run_id).metrics(), RunDirectory(reference, cell.run_id).metrics()
        )


def test_a_cell_held_by_another_process_is_not_run_twice(tiny_matrix: Path, tmp_path: Path) -> None:
    cell, out = _cells(tiny_matrix)[0], tmp_path / "out"
    # flock locks belong to an open file: a second open file in this process stands for the
    # other process.
    with RunDirectory(out, cell.run_id).lock():
        reason = execute_cell(cell, out, ["test"])
        assert reason is not None and "being run by another process" in reason
        assert not (out / CELLS / cell.run_id).exists()
    assert execute_cell(cell, out, ["test"]) is None
    assert RunDirectory(out, cell.run_id).complete


@pytest.mark.slow
@pytest.mark.skipif(sys.platform != "linux", reason="parent-death signal is Linux's")
def test_workers_die_with_a_killed_driver(interruptible_matrix: Path, tmp_path: Path) -> None:
    matrix = interruptible_matrix
    out = tmp_path / "out"
    proc = _start(matrix, out)
    _wait_for_some(out, proc)
    children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
    assert children  # the worker (and the resource tracker)
    proc.kill()  # the driver alone, not its process group
    proc.wait()
    deadline = time.monotonic() + 10
    while any(Path(f"/proc/{pid}").exists() for pid in children) and time.monotonic() < deadline:
        time.sleep(0.1)
    alive = [pid for pid in children if Path(f"/proc/{pid}").exists()
             and "spawn_main" in Path(f"/proc/{pid}/cmdline").read_text()]  # fmt: skip
    assert not alive

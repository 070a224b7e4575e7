"""Faults a long benchmark meets on disk and from the system: damaged checkpoints and cells,
results of another matrix in the same directory, SIGTERM."""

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

from forgetting_bench.cli import main
from forgetting_bench.runs.checkpoints import COMPLETE, Checkpoints
from forgetting_bench.runs.rundir import (
    CELLS,
    CHECKPOINTS,
    MATRIX,
    METRICS,
    SUMMARY,
    RunDirectory,
)


def _write(checkpoints: Checkpoints, step: int) -> None:
    with checkpoints.write(step) as directory:
        (directory / "model.zip").write_bytes(bytes(range(256)) * (step + 1))
        (directory / "replay_buffer.pkl").write_bytes(b"buffer %d" % step)


def test_the_two_newest_whole_checkpoints_are_kept(tmp_path: Path) -> None:
    checkpoints = Checkpoints(tmp_path / "checkpoints")
    (tmp_path / "checkpoints" / "7").mkdir(parents=True)  # half-written when a run was killed
    for step in (1, 2, 3):
        _write(checkpoints, step)
    assert sorted(p.name for p in checkpoints.root.iterdir()) == ["2", "3"]
    assert checkpoints.latest() == (3, checkpoints.root / "3")


@pytest.mark.parametrize("damage", ["truncate", "delete", "alter"])
def test_a_damaged_newest_checkpoint_falls_back_to_the_one_before(
    tmp_path: Path, damage: str
) -> None:
    checkpoints = Checkpoints(tmp_path / "checkpoints")
    for step in (100, 200):
        _write(checkpoints, step)
    model = checkpoints.root / "200" / "model.zip"
    if damage == "truncate":
        model.write_bytes(model.read_bytes()[:100])
    elif damage == "delete":
        model.unlink()
    else:
        model.write_bytes(model.read_bytes()[::-1])
    assert checkpoints.latest() == (100, checkpoints.root / "100")
    assert (checkpoints.root / "200").is_dir()  # skipped, not removed, until asked

    (line,) = checkpoints.discard_damaged()
    assert str(checkpoints.root / "200") in line and "model.zip" in line and "removed" in line
    assert {"truncate": "bytes", "delete": "missing", "alter": "checksum"}[damage] in line
    assert sorted(p.name for p in checkpoints.root.iterdir()) == ["100"]
    assert checkpoints.discard_damaged() == []

    _write(checkpoints, 200)  # the run goes on from 100 and checkpoints again
    assert sorted(p.name for p in checkpoints.root.iterdir()) == ["100", "200"]


def test_a_checkpoint_that_fails_to_load_is_discarded(tmp_path: Path) -> None:
    checkpoints = Checkpoints(tmp_path / "checkpoints")
    for step in (100, 200):
        _write(checkpoints, step)
    checkpoints.discard(200)
    assert checkpoints.latest() == (100, checkpoints.root / "100")
    checkpoints.discard(100)
    assert checkpoints.latest() is None


def test_a_checkpoint_without_a_manifest_does_not_count(tmp_path: Path) -> None:
    checkpoints = Checkpoints(tmp_path / "checkpoints")
    _write(checkpoints, 100)
    (checkpoints.root / "100" / COMPLETE).write_text('{"written_at": "then"}')  # older version
    assert checkpoints.latest() is None
    (line,) = checkpoints.discard_damaged()
    assert "lists no files" in line and not checkpoints.root.joinpath("100").exists()


# Cells, directories and signals, through the command ----------------------------------------


SMALL = """
[[experiment]]
testbed = "mdp"
grid.scenario = ["state-coverage", "imperfect-cloning"]

[[experiment]]
testbed = "apple"
seeds = 2
params = { pretrain_episodes = 20, finetune_episodes = 40, eval_every = 20, M = 5 }
"""
"""Four cells of seconds: two of the MDP, two of AppleRetrieval."""


def _cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _tree(root: Path) -> dict[str, int]:
    """Every path under ``root`` with its modification time: what a refused command must leave."""
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in sorted(root.rglob("*"))}


@pytest.fixture(scope="module")
def _small_results(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("small")
    matrix, out = root / "small.toml", root / "results"
    matrix.write_text(SMALL)
    assert main(["run", str(matrix), "--out", str(out), "--no-progress"]) == 0
    return matrix, out


@pytest.fixture
def small(_small_results: tuple[Path, Path], tmp_path: Path) -> tuple[Path, Path]:
    """The matrix :data:`SMALL` and a complete results directory of it, a copy of its own."""
    matrix, results = tmp_path / "small.toml", tmp_path / "results"
    shutil.copy(_small_results[0], matrix)
    shutil.copytree(_small_results[1], results)
    return matrix, results


def test_a_damaged_cell_is_listed_redone_and_whole_again(
    small: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    matrix, results = small
    victim = RunDirectory(results, next(p.name for p in (results / CELLS).iterdir() if p.is_dir()))
    expected = victim.metrics()
    metrics = victim.path / METRICS
    metrics.write_bytes(metrics.read_bytes()[:-20])  # torn by a disk error after completion
    assert victim.marked_complete and not victim.complete

    code, listed, _ = _cli(capsys, "run", str(matrix), "--out", str(results), "--dry-run")
    states = dict(line.split()[::-1] for line in listed.splitlines())
    assert code == 0 and states.pop(victim.run_id) == "damaged"
    assert set(states.values()) == {"complete"}

    code, out, err = _cli(capsys, "run", str(matrix), "--out", str(results), "--no-progress")
    assert code == 0 and "1 ran, 3 already complete, 0 failed" in out, err
    (line,) = err.splitlines()
    assert victim.run_id in line and METRICS in line and "redoing it" in line
    assert victim.complete
    pd.testing.assert_frame_equal(victim.metrics(), expected)


def test_a_damaged_cell_with_checkpoints_is_redone_not_resumed(small: tuple[Path, Path]) -> None:
    _, results = small
    victim = RunDirectory(results, next(p.name for p in (results / CELLS).iterdir() if p.is_dir()))
    (victim.path / CHECKPOINTS / "1").mkdir(parents=True)  # left by a kill just before cleanup
    (victim.path / SUMMARY).write_text("{}")
    victim.start(victim.config(), ["test"])
    assert sorted(p.name for p in victim.path.iterdir()) == ["config.json", "run.json"]


def test_a_results_directory_of_another_matrix_is_refused_unless_added(
    small: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    matrix, results = small
    other = tmp_path / "other.toml"
    other.write_text(SMALL.replace("M = 5", "M = 6"))
    before = _tree(tmp_path)
    for extra in ("--no-progress", "--dry-run"):
        code, _, err = _cli(capsys, "run", str(other), "--out", str(results), extra)
        assert code == 2 and err.count("\n") == 1, err
        assert "holds small:default, not other:default" in err and "--add" in err
    assert _tree(tmp_path) == before

    code, out, err = _cli(
        capsys, "run", str(other), "--out", str(results), "--no-progress", "--add"
    )
    assert code == 0 and "2 ran, 2 already complete" in out, err
    record = json.loads((results / MATRIX).read_text())
    assert record["matrices"] == ["small:default", "other:default"]
    assert len(record["cells"]) == 6
    for each in (matrix, other):  # both are at home there now
        code, out, err = _cli(capsys, "run", str(each), "--out", str(results), "--no-progress")
        assert code == 0 and "0 ran" in out, err


@pytest.mark.slow
def test_a_subset_of_the_same_matrix_is_not_foreign(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    matrix, out = tmp_path / "small.toml", str(tmp_path / "out")
    matrix.write_text(SMALL)
    code, _, err = _cli(capsys, "run", str(matrix), "--out", out, "--seeds", "0", "--no-progress")
    assert code == 0, err
    code, stdout, err = _cli(capsys, "run", str(matrix), "--out", out, "--no-progress")
    assert code == 0 and "1 ran, 3 already complete" in stdout, err


def test_a_directory_from_before_matrices_were_recorded_is_judged_by_its_cells(
    small: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    matrix, results = small
    record = json.loads((results / MATRIX).read_text())
    del record["matrices"]
    (results / MATRIX).write_text(json.dumps(record))
    code, out, err = _cli(capsys, "run", str(matrix), "--out", str(results), "--no-progress")
    assert code == 0 and "0 ran" in out, err
    (results / MATRIX).write_text(json.dumps(record))
    other = tmp_path / "other.toml"
    other.write_text(SMALL.replace("M = 5", "M = 6"))
    code, _, err = _cli(capsys, "run", str(other), "--out", str(results), "--no-progress")
    assert code == 2 and "holds 2 cells of another matrix, not other:default" in err


@pytest.mark.parametrize("out", ["{file}", "{file}/sub", "/sys/forgetting-bench", "/sys/kernel"])
@pytest.mark.parametrize("command", ["run", "report"])
def test_an_output_path_that_cannot_be_written_is_one_line_and_exit_2(
    small: tuple[Path, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    command: str,
    out: str,
) -> None:
    if out.startswith("/sys") and not Path("/sys/kernel").is_dir():
        pytest.skip("needs Linux's /sys, where no one may write (root neither)")
    matrix, results = small
    file = tmp_path / "a-file"
    file.write_text("x")
    out = out.format(file=file)
    before = _tree(tmp_path)
    argv = ["run", str(matrix), "--no-progress"] if command == "run" else ["report", str(results)]
    code, _, err = _cli(capsys, *argv, "--out", out)
    assert code == 2 and err.count("\n") == 1, err
    assert err.startswith("forgetting-bench: error:") and out in err
    assert _tree(tmp_path) == before


def _ctrl_c_as_in_a_terminal() -> None:
    """SIGINT's default disposition for the driver: a shell that starts a job in the background
    (``.ci/run &``) makes it ignore SIGINT, and Python keeps an inherited SIG_IGN."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.slow
@pytest.mark.skipif(sys.platform != "linux", reason="reads the driver's children from /proc")
@pytest.mark.parametrize(
    ("how", "to", "code"),
    [("SIGINT", "driver", 130), ("SIGTERM", "driver", 143), ("SIGTERM", "process group", 143)],
)
def test_ctrl_c_and_sigterm_stop_the_run_keeping_its_complete_cells(
    interruptible_matrix: Path, tmp_path: Path, how: str, to: str, code: int
) -> None:
    """Ctrl-C (SIGINT to the driver), ``kill PID`` and a batch system's SIGTERM to the process
    group: one line, the workers gone, the complete cells whole (resuming them is
    test_executor's killed-matrix test)."""
    matrix, out = interruptible_matrix, tmp_path / "out"
    argv = [sys.executable, "-m", "forgetting_bench.cli", "run", str(matrix), "--out", str(out),
            "--workers", "2", "--no-progress"]  # fmt: skip
    proc = subprocess.Popen(
        argv, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=_ctrl_c_as_in_a_terminal,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not list(out.glob(f"{CELLS}/*/COMPLETE")):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.02)
    workers = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
    signum = getattr(signal, how)
    if to == "driver":
        proc.send_signal(signum)  # Ctrl-C, or `kill PID`
    else:
        os.killpg(proc.pid, signum)  # a batch system or `timeout` ending the job
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == code
    # One line: no traceback, no "leaked semaphore" warning of multiprocessing.
    assert stderr.splitlines() == [
        "forgetting-bench: interrupted; complete cells are kept, rerun the command to resume"
    ]
    deadline = time.monotonic() + 10
    while any(Path(f"/proc/{pid}").exists() for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(Path(f"/proc/{pid}").exists() for pid in workers)
    done = [p.parent.name for p in out.glob(f"{CELLS}/*/COMPLETE")]
    assert 0 < len(done) < 16 and all(RunDirectory(out, run_id).complete for run_id in done)

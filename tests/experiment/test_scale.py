"""The Ray and Slurm executors, for real: a local Ray cluster and submitit's local executor run
a matrix of two cells, one of them failing, and a rerun completes it; Ray runs a batch of two
robotic seeds."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from forgetting_bench.config import to_dict
from forgetting_bench.experiment.matrix import load_matrix
from forgetting_bench.runs.rundir import CELLS, RunDirectory

SMOKE = [c for c in load_matrix("main")[0].cells("smoke") if c.method == "finetune"]

# Two AppleRetrieval cells of well under a second: the executors' behaviour does not depend on
# the testbed (a robotic cell on Ray is the seed-batch test's).
TWO_CELLS = """
[[experiment]]
testbed = "apple"
methods = ["finetune"]
seeds = 2
params = { pretrain_episodes = 20, finetune_episodes = 40, eval_every = 20, M = 5 }
"""


def _run(matrix: Path, out: Path, *options: str, env: dict) -> subprocess.CompletedProcess:
    argv = [sys.executable, "-m", "forgetting_bench.cli", "run", str(matrix), "--out", str(out),
            "--workers", "2", "--no-progress", *options]  # fmt: skip
    return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=900)


@pytest.mark.slow
@pytest.mark.parametrize(
    "options", [("--executor", "ray"), ("--executor", "slurm", "--slurm-cluster", "local")]
)
def test_a_matrix_completes_failure_isolated_and_resumes(
    tmp_path: Path, options: tuple[str, ...]
) -> None:
    env = dict(os.environ)  # the session's pre-training cache
    matrix, out = tmp_path / "two.toml", tmp_path / "out"
    matrix.write_text(TWO_CELLS)
    loaded, preset = load_matrix(str(matrix))
    cells = loaded.cells(preset)
    # A real failure: the cell's directory cannot be created because a file is in the way.
    (out / CELLS).mkdir(parents=True)
    blocked = cells[1].run_id
    (out / CELLS / blocked).write_text("not a directory")

    first = _run(matrix, out, *options, env=env)
    assert first.returncode == 1, first.stderr
    assert "1 ran, 0 already complete, 1 failed" in first.stdout
    assert f"FAILED {blocked}" in first.stderr
    assert RunDirectory(out, cells[0].run_id).complete

    (out / CELLS / blocked).unlink()
    second = _run(matrix, out, *options, env=env)
    assert second.returncode == 0, second.stderr
    assert "1 ran, 1 already complete, 0 failed" in second.stdout
    run, other = RunDirectory(out, blocked), RunDirectory(out, cells[0].run_id)
    assert run.complete and run.metrics()["step"].tolist() == other.metrics()["step"].tolist()


def test_slurm_without_sbatch_is_one_line_and_writes_nothing(tmp_path: Path) -> None:
    env = {**os.environ, "PATH": str(Path(sys.executable).parent)}  # no sbatch on it
    matrix = tmp_path / "two.toml"
    matrix.write_text(TWO_CELLS)
    done = _run(matrix, tmp_path / "out", "--executor", "slurm", env=env)
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "sbatch not found" in done.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_ray_runs_a_batch_of_seeds_into_their_own_run_directories(tmp_path: Path) -> None:
    """``--seed-batch 2`` on a local Ray cluster: the two seeds of a setting are one task, and
    each writes its own complete run directory."""
    params = {**to_dict(SMOKE[0].config), "steps": 200, "eval_every": 100}  # seed 0's π_pre
    inline = ", ".join(f"{k} = {json.dumps(v)}" for k, v in params.items())
    matrix = tmp_path / "two-seeds.toml"
    matrix.write_text(
        f'[[experiment]]\ntestbed = "robotic"\nmethods = ["finetune"]\nseeds = 2\n'
        f"params = {{ {inline} }}\n"
    )
    env = dict(os.environ)  # the session's pre-training cache
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "forgetting_bench.cli", "run", str(matrix), "--out", str(out),
            "--executor", "ray", "--seed-batch", "2", "--no-progress"]  # fmt: skip
    done = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr
    assert "2 ran, 0 already complete, 0 failed" in done.stdout
    loaded, preset = load_matrix(str(matrix))
    cells = loaded.cells(preset)
    runs = [RunDirectory(out, cell.run_id) for cell in cells]
    assert all(run.complete for run in runs)
    assert [run.metrics()["step"].tolist() for run in runs] == [[0, 100, 200]] * 2
    assert not runs[0].metrics()["kl_prior"].equals(runs[1].metrics()["kl_prior"])

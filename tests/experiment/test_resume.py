"""A RoboticSequence run killed mid-way resumes from its checkpoint and ends as if never stopped."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from forgetting_bench.experiment.matrix import load_matrix
from forgetting_bench.runs.rundir import CELLS, RunDirectory

# main:smoke's cell for BC (regulariser state, RNG), with more evaluation points to stop between.
SMOKE = {c.method: c for c in load_matrix("main")[0].cells("smoke")}
PARAMS = {
    **json.loads(json.dumps(SMOKE["bc"].to_dict()["params"])),
    "steps": 300,
    "eval_every": 100,
}  # killed once the checkpoint at 200 is written, before the run ends at 300


def _matrix(path: Path, params: dict, method: str) -> Path:
    inline = ", ".join(f"{k} = {json.dumps(v)}" for k, v in params.items())
    path.write_text(
        f'[[experiment]]\ntestbed = "robotic"\nmethods = ["{method}"]\nseeds = 1\n'
        f"params = {{ {inline}, {method} = {{ memory_size = 100 }} }}\n"
    )
    return path


def _run(matrix: Path, out: Path, env: dict) -> subprocess.Popen:
    argv = [sys.executable, "-m", "forgetting_bench.cli", "run", str(matrix), "--out", str(out),
            "--workers", "1", "--threads-per-worker", "1", "--no-progress"]  # fmt: skip
    return subprocess.Popen(
        argv, env=env, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip


def _checkpoint_steps(out: Path) -> list[int]:
    return [int(p.parent.name) for p in out.glob(f"{CELLS}/*/checkpoints/*/COMPLETE")]


@pytest.mark.slow
def test_a_killed_run_resumes_from_its_checkpoint_and_equals_an_uninterrupted_one(
    tmp_path: Path, documented_log_keys: Callable[[str], bool]
) -> None:
    """SAC with episodic memory (its buffer, the regulariser's state, the generators), killed
    with SIGKILL past its checkpoint at 200. Each agent's and method's state resumed in process:
    test_robotic_run's resume tests (PPO's every regulariser among them)."""
    env = dict(os.environ)  # the session's pre-training cache
    params, method = PARAMS, "em"
    matrix = _matrix(tmp_path / "m.toml", params, method)
    reference = tmp_path / "reference"
    proc = _run(matrix, reference, env)
    assert proc.wait(timeout=600) == 0, proc.communicate()

    out = tmp_path / "out"
    proc = _run(matrix, out, env)
    deadline = time.monotonic() + 300
    while not any(step >= 200 for step in _checkpoint_steps(out)):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the driver and its worker, mid-run
    proc.wait()
    (run_dir,) = [p for p in (out / CELLS).iterdir() if p.is_dir()]  # and the cell lock file
    run = RunDirectory(out, run_dir.name)
    assert not run.complete
    killed_at = max(_checkpoint_steps(out))
    assert 200 <= killed_at < params["steps"]
    assert run.progress()["step"] >= killed_at

    proc = _run(matrix, out, env)
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr
    assert "1 ran" in stdout
    assert run.complete and not (run.path / "checkpoints").exists()
    assert len(json.loads((run.path / "run.json").read_text())["resumed"]) == 1

    expected = RunDirectory(reference, run_dir.name)
    pd.testing.assert_frame_equal(run.metrics(), expected.metrics())
    for name, values in expected.arrays().items():
        np.testing.assert_array_equal(run.arrays()[name], values)
    # The SB3 log goes on from the checkpoint: every evaluation logged once, in order.
    log = pd.read_csv(run.path / "sb3" / "progress.csv")
    success = log[log["key"] == "eval/success"]
    assert success["step"].tolist() == list(range(0, params["steps"] + 1, params["eval_every"]))
    assert not log.duplicated(["step", "key"]).any()
    # Every logged key is defined in the docs' table (PPO's: test_cli's VPT smoke cells); eval/
    # keys are the metrics' columns.
    assert all(map(documented_log_keys, log["key"].unique())), set(log["key"])
    evaluated = {k.removeprefix("eval/") for k in log["key"] if k.startswith("eval/")}
    assert evaluated == set(expected.metrics().columns) - {"step"}

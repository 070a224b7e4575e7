"""Shared fixtures: tiny real matrices that run in seconds, and what the discrete testbeds'
tests share."""

from __future__ import annotations

# First, before numpy and torch load: the tests run on the numeric code paths that the workers
# run on (forgetting_bench.numerics).
import forgetting_bench  # noqa: F401

# isort: split
import collections
import os
import re
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from forgetting_bench import registry
from forgetting_bench.experiment.executor import run_cells
from forgetting_bench.experiment.matrix import load_matrix
from forgetting_bench.methods import MethodConfig
from forgetting_bench.runs.rundir import record_matrix
from forgetting_bench.storage import file_lock
from forgetting_bench.testbeds.stitched import StitchedEnv

# The test networks are tiny: one thread is as fast, and does not fight a second worker or the
# other core's tests for both cores.
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _one_torch_thread() -> Iterator[None]:
    """Every test starts on one thread, whatever the one before it set. A test that left two
    made the next ones in its worker wait on a thread the other worker's test held: measured,
    a 2-second SAC test took 84 s in the suite after one that ended on two threads."""
    yield
    torch.set_num_threads(1)


TINY_MATRIX = """
description = "tiny: two MDP scenarios and a 2x2 AppleRetrieval grid"

[[experiment]]
name = "mdp"
testbed = "mdp"
grid.scenario = ["state-coverage", "imperfect-cloning"]

[[experiment]]
name = "apple"
testbed = "apple"
methods = ["finetune"]
seeds = 2
params = { pretrain_episodes = 20, finetune_episodes = 40, eval_every = 20, M = 5 }
grid.c = [0.3, 3.0]
"""


# 16 short cells: a signal sent when the first completes lands mid-matrix.
INTERRUPTIBLE_MATRIX = """
[[experiment]]
testbed = "apple"
seeds = 16
params = { pretrain_episodes = 200, finetune_episodes = 400, eval_every = 100, M = 10 }
"""


@pytest.fixture
def interruptible_matrix(tmp_path: Path) -> Path:
    """A matrix of 16 short cells, to interrupt mid-way."""
    path = tmp_path / "interruptible.toml"
    path.write_text(INTERRUPTIBLE_MATRIX)
    return path


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The files with the most slow tests run first (the order is otherwise kept): with
    pytest-xdist's ``--dist loadfile`` each worker's last file is then a quick one, and the
    workers finish together."""
    slow = collections.Counter(item.path for item in items if item.get_closest_marker("slow"))
    items.sort(key=lambda item: -slow[item.path])


@pytest.fixture(scope="session")
def interrupted_reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The interruptible matrix's results, uninterrupted (one worker), run once for the
    session: what an interrupted and resumed run must end equal to."""
    out = tmp_path_factory.mktemp("interruptible") / "results"
    path = out.parent / "interruptible.toml"
    path.write_text(INTERRUPTIBLE_MATRIX)
    matrix, preset = load_matrix(str(path))
    assert not run_cells(matrix.cells(preset), out, ["test"], progress=False).failed
    return out


@pytest.fixture
def tiny_matrix(tmp_path: Path) -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text(TINY_MATRIX)
    return path


@pytest.fixture(scope="session")
def tiny_results(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny matrix's results directory, run once for the session, by whichever
    pytest-xdist worker asks first (copy it to change it)."""
    root = _run_wide(tmp_path_factory) / "tiny"
    root.mkdir(exist_ok=True)
    out = root / "results"
    with file_lock(root / ".lock"):
        if not (root / "done").exists():
            path = root / "tiny.toml"
            path.write_text(TINY_MATRIX)
            matrix, preset = load_matrix(str(path))
            cells = matrix.cells(preset)
            shutil.rmtree(out, ignore_errors=True)  # a worker's that died building it
            out.mkdir()
            record_matrix(out, str(path), preset,
                          [{**c.to_dict(), "run_id": c.run_id} for c in cells])  # fmt: skip
            assert not run_cells(cells, out, ["test"], workers=2, progress=False).failed
            (root / "done").touch()
    return out


def _run_wide(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The session's temporary directory; under pytest-xdist, the one above every worker's."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if "PYTEST_XDIST_WORKER" in os.environ else base


class Counter(gym.Env):
    """A toy stage: a 3-number observation, success after ``length`` steps."""

    observation_space = gym.spaces.Box(-10, 10, (3,), np.float64)
    action_space = gym.spaces.Box(-1, 1, (2,), np.float32)

    def __init__(self, length: int) -> None:
        self.length = length

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.uniform(-1, 1, 3), {}

    def step(self, action):
        self.t += 1
        obs = np.clip(np.array([self.t, *action]) / 10, -10, 10)
        return obs, float(-np.abs(action).sum()), False, False, {"success": self.t >= self.length}


@pytest.fixture
def toy_stitched() -> StitchedEnv:
    """Three toy stages of 3, 4 and 2 steps, stitched (observation: 3 + t/T + one-hot of 3)."""
    return StitchedEnv([Counter(3), Counter(4), Counter(2)])


@pytest.fixture(scope="session", autouse=True)
def session_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """One artefact cache for the whole session, in its temporary directory (never the user's
    ``~/.cache``): what one test pre-trains, every later test and the subprocesses they start
    (which inherit ``$FORGETTING_BENCH_CACHE``) reuse, since keys are per configuration. A test
    about the cache itself sets its own. Under pytest-xdist the workers share one (each has
    its own temporary directory, below the run's); its entries are built under a lock, once."""
    path = _run_wide(tmp_path_factory) / "cache"
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("FORGETTING_BENCH_CACHE", str(path))
        yield path


@pytest.fixture(scope="session")
def documented_log_keys() -> Callable[[str], bool]:
    """``documented(key)``: whether an SB3 log key is in the table of docs/run-directory.md
    (``reg/<name>`` there matches ``reg/`` and anything after it)."""
    text = (Path(__file__).parents[1] / "docs" / "run-directory.md").read_text()
    table = text.split('<a id="sb3-log"></a>')[1].split("\n\n`progress.json`")[0]
    keys = [
        k for row in re.findall(r"^\| (.+?) \|", table, re.M) for k in re.findall("`([^`]+)`", row)
    ]
    patterns = [re.compile(".+".join(map(re.escape, re.split(r"<[^>]+>", k)))) for k in keys]
    return lambda key: any(pattern.fullmatch(key) for pattern in patterns)


@pytest.fixture
def make_method() -> Callable[..., MethodConfig]:
    """``make_method(name, **params)``: a configured method of the registry; BC on 50
    retained states."""

    def configure(name: str, **params: object) -> MethodConfig:
        if name == "bc":
            params.setdefault("memory_size", 50)
        return registry.methods[name].configure(name, params)

    return configure

"""The numeric code paths are pinned in every process of a run (:mod:`forgetting_bench.numerics`):
two paths that give other bits on this CPU give the same ones once pinned, through the package's
own start-up and through a worker's environment; a user's own setting is kept; every run
directory and the pre-training's cache key record what was in force."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from forgetting_bench import numerics
from forgetting_bench.experiment.executor import run_cells
from forgetting_bench.experiment.matrix import load_matrix
from forgetting_bench.runs.rundir import RunDirectory

# What the vectorised kernels decide: torch's randn fill, exp and log_softmax (AVX-512 and AVX2
# differ in the last), a float32 matrix product (oneMKL's branch); numpy's float64 exp (AVX-512's
# SVML against AVX2's) and an OpenBLAS product (its kernels and its split over threads).
PROBE = """
import hashlib, json
import numpy as np, torch
torch.set_num_threads(1)
def digest(*arrays):
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]
x = torch.randn(256, 256, generator=torch.Generator().manual_seed(0))
rng = np.random.default_rng(0)
a, b = (rng.standard_normal(s).astype(np.float32) for s in ((128, 256), (256, 256)))
from numpy._core import _multiarray_umath as umath
print(json.dumps({
    "torch": digest(x, torch.exp(x), torch.log_softmax(x, -1), x @ x),
    "numpy": digest(np.exp(rng.standard_normal(1 << 12)), a @ b),
    "capability": torch.backends.cpu.get_cpu_capability(),
    "numpy_targets": [t for t in umath.__cpu_dispatch__ if umath.__cpu_features__.get(t)],
}))
"""
CLI_START = "import forgetting_bench.cli\n"  # what the forgetting-bench command imports first


def _clean_environment() -> dict[str, str]:
    """This process's environment without any of the pinned variables: each library's own
    choice for this CPU."""
    return {k: v for k, v in os.environ.items() if k not in numerics.PINNED}


def _probes(runs: dict[str, tuple[dict[str, str], str]]) -> dict[str, dict]:
    """Run :data:`PROBE` once per entry (its environment, what it imports first), all at once."""
    pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}
    procs = {
        name: subprocess.Popen([sys.executable, "-c", start + PROBE], env=env, **pipes)
        for name, (env, start) in runs.items()
    }
    results = {}
    for name, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=120)
        assert proc.returncode == 0, stderr
        results[name] = json.loads(stdout.strip().splitlines()[-1])
    return results


@pytest.mark.skipif(not numerics.cpu_runs_pinned_paths(), reason="no AVX2 and FMA: nothing pinned")
def test_paths_that_differ_on_this_cpu_give_the_same_bits_pinned() -> None:
    clean = _clean_environment()
    got = _probes({
        "own": (clean, ""),  # this CPU's own choice, unpinned
        "cli": (clean, CLI_START),  # the same environment, through the command's start-up
        "worker": (numerics.environment(clean), ""),  # what a Ray or Slurm worker is given
        "user": ({**clean, "ATEN_CPU_CAPABILITY": "default"}, CLI_START),  # a user's own setting
    })  # fmt: skip
    own, cli, worker, user = (got[name] for name in ("own", "cli", "worker", "user"))
    assert worker["capability"] == "AVX2" and "X86_V4" not in worker["numpy_targets"]
    # Two of this CPU's paths give other bits: ATen's default kernels and its AVX2 ones...
    assert user["capability"] == "DEFAULT" and user["torch"] != worker["torch"]
    # ... and, where it has AVX-512, its own choice and the AVX2 one that a CPU without takes.
    if own["capability"] == "AVX512":
        assert own["torch"] != worker["torch"]
    if "X86_V4" in own["numpy_targets"]:
        assert own["numpy"] != worker["numpy"]
    # Pinned by the package's start-up, the same bits as a worker given the pinned environment,
    # whatever this CPU would have taken.
    assert cli == worker


@pytest.mark.skipif(not numerics.cpu_runs_pinned_paths(), reason="no AVX2 and FMA: nothing pinned")
def test_a_setting_of_the_users_is_kept_and_the_rest_pinned() -> None:
    environ = {"ATEN_CPU_CAPABILITY": "default", "PATH": "/bin"}
    expected = {**numerics.PINNED, "ATEN_CPU_CAPABILITY": "default"}
    assert numerics.pin(environ) == expected and environ == {**expected, "PATH": "/bin"}
    assert numerics.environment({}) == numerics.PINNED


def test_a_cpu_without_the_pinned_paths_is_left_alone(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    sandy_bridge, haswell = tmp_path / "sandy-bridge", tmp_path / "haswell"
    sandy_bridge.write_text("processor\t: 0\nflags\t\t: fpu sse sse2 avx\n")
    haswell.write_text("processor\t: 0\nflags\t\t: fpu sse sse2 avx avx2 fma\n")
    assert not numerics.cpu_runs_pinned_paths(sandy_bridge)
    assert numerics.cpu_runs_pinned_paths(haswell) == (platform.machine() == "x86_64")
    monkeypatch.setattr(numerics, "cpu_runs_pinned_paths", lambda: False)
    environ = {"MKL_CBWR": "AUTO"}
    assert numerics.pin(environ) == {"MKL_CBWR": "AUTO"} and environ == {"MKL_CBWR": "AUTO"}


def _numerics_of_a_cell(tiny_matrix: Path, out: Path, **run: object) -> dict:
    """Run the tiny matrix's first cell into ``out``; its ``run.json``'s ``system.numerics``."""
    matrix, preset = load_matrix(str(tiny_matrix))
    cell = matrix.cells(preset)[0]
    assert run_cells([cell], out, ["test"], progress=False, **run).failed == {}  # type: ignore[arg-type]
    return json.loads((RunDirectory(out, cell.run_id).path / "run.json").read_text())["system"][
        "numerics"
    ]


def _assert_pinned(took: dict, environment: dict[str, str]) -> None:
    """``took`` (:func:`numerics.in_force` of a worker) is of the pinned ``environment``."""
    assert took["environment"] == {name: environment.get(name) for name in numerics.PINNED}
    capability = {"avx2": "AVX2", "default": "DEFAULT", "avx512": "AVX512"}
    if environment.get("ATEN_CPU_CAPABILITY") in capability:
        assert took["torch_cpu_capability"] == capability[environment["ATEN_CPU_CAPABILITY"]]
    if torch.backends.mkl.is_available() and environment.get("MKL_CBWR") == "COMPATIBLE":
        assert took["mkl_cbwr"] == "COMPATIBLE"
    if "X86_V4" in environment.get("NPY_DISABLE_CPU_FEATURES", ""):
        assert "X86_V4" not in took["numpy_targets"]


def test_every_run_json_records_the_numerics_its_worker_had(
    tiny_matrix: Path, tmp_path: Path
) -> None:
    _assert_pinned(_numerics_of_a_cell(tiny_matrix, tmp_path / "out"), numerics.environment())


def test_the_pretraining_key_holds_the_numerics(monkeypatch: pytest.MonkeyPatch) -> None:
    from forgetting_bench.testbeds.robotic.pretrained import PretrainConfig

    config = PretrainConfig(sequence="drawer-pick", width=16, depth=1)
    assert config.key_inputs()["numerics"] == numerics.in_force()
    key = config.key
    elsewhere = {**numerics.in_force(), "torch_cpu_capability": "AVX512"}
    monkeypatch.setattr(numerics, "in_force", lambda: elsewhere)
    assert config.key != key


@pytest.mark.slow
@pytest.mark.parametrize("executor", ["ray", "slurm-local"])
def test_ray_and_slurm_workers_get_the_drivers_numerics_whatever_their_nodes_environment(
    executor: str, tiny_matrix: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The driver's values (a user's ``default`` among them) reach the workers, though the
    environment they start in (the Ray cluster's, the job's) has none of them."""
    import ray

    from forgetting_bench.experiment import scale

    for name in numerics.PINNED:
        monkeypatch.delenv(name, raising=False)
    if executor == "ray":  # a running cluster, started from an environment without them
        ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "default")
    driver = numerics.environment()
    out = tmp_path / "out"
    try:
        if executor == "ray":
            backend = scale.RayBackend(1, 1)
        else:
            backend = scale.SlurmBackend(1, out, cluster="local", time_min=5)
            monkeypatch.delenv("ATEN_CPU_CAPABILITY")  # what the job inherits lacks it
        took = _numerics_of_a_cell(tiny_matrix, out, backend=backend)
    finally:
        if ray.is_initialized():
            ray.shutdown()
    assert driver["ATEN_CPU_CAPABILITY"] == "default"
    _assert_pinned(took, driver)

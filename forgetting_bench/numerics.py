"""The numeric code paths of every process of a run, pinned so that a cell's bits do not depend
on which x86 CPU ran it.

PyTorch, the oneMKL and oneDNN inside it, NumPy and NumPy's OpenBLAS each choose, as they load,
the fastest kernels the CPU offers: AVX-512 on one machine, AVX2 on another. Such kernels add in
other orders and approximate ``exp`` or ``log`` otherwise, so one seed gives other bits on
another CPU (and a run diverges from there), and an artefact built on one machine (a cached
pre-training) cannot be rebuilt on the next. PyTorch promises no reproducibility across platforms
(https://pytorch.org/docs/stable/notes/randomness.html); what it and the others offer is an
environment variable each, read when the library loads or at its first call, which fixes or caps
the choice. So the variables must be in a process's environment before it imports torch or numpy:
importing :mod:`forgetting_bench` sets them (:func:`pin`, its first statement), before it imports
numpy; the processes it starts (local workers) inherit them, and Ray's workers and Slurm's jobs,
whose nodes may have environments of their own, are given the driver's (:func:`environment`: in
the task's ``runtime_env``, exported by the job's batch script).

``ATEN_CPU_CAPABILITY=avx2``
    ATen's kernel family (``default``, ``avx2``, ``avx512``; read at torch's first operator,
    ``torch.backends.cpu.get_cpu_capability()`` tells what it took). Without it ATen takes
    AVX-512 where the CPU has it (``log_softmax``, among others, then gives other bits), and
    its ``default`` kernels differ from ``avx2`` in nearly everything, ``randn`` included.
    Recent torch takes the value without checking the CPU: hence :func:`pin` leaves it unset
    on a CPU without AVX2 and FMA.
``MKL_CBWR=COMPATIBLE``
    oneMKL's conditional numerical reproducibility (CNR) branch, which fixes its code path, cache
    blocking and reductions: it computes torch's matrix products (``Linear``). Only ``AUTO`` and
    ``COMPATIBLE`` hold on non-Intel CPUs; any other branch falls back to ``AUTO`` without a word
    (oneMKL's developer guide, "Specifying Code Branches" and "Reproducibility Conditions",
    https://www.intel.com/content/www/us/en/docs/onemkl/developer-guide-linux/2024-2/specifying-code-branches.html;
    on this project's AMD EPYC ``AVX2`` gives branch ``AUTO``, measured). ``COMPATIBLE``
    (SSE2 without the approximate ``rcpps``/``rsqrtps``) is the branch that gives the same bits
    on Intel and AMD. CNR also needs a fixed thread count: a cell fixes its ``threads``.
``ONEDNN_MAX_CPU_ISA=AVX2``
    the most oneDNN's JIT may use (its "CPU Dispatcher Control",
    https://oneapi-src.github.io/oneDNN/dev_guide_cpu_dispatcher_control.html). torch calls
    oneDNN for convolutions (the pixel testbeds), not for ``Linear``.
``OPENBLAS_CORETYPE=Haswell``, ``OPENBLAS_L2_SIZE=256``, ``OPENBLAS_NUM_THREADS=1``
    NumPy's (and SciPy's) OpenBLAS, a ``DYNAMIC_ARCH`` build: its kernels (``SkylakeX``'s,
    AVX-512, where the CPU has it; ``Haswell``'s are its AVX2 ones), the L2 size it blocks for
    (from 0.3.34 it re-blocks even a forced core's products for a 1 MB L2 on AMD Zen 4 and 5,
    so their sums run in another order: OpenMathLib/OpenBLAS#6021; 256 KB is Haswell's own) and
    its threads (by default one per core, and a product split over 2 threads gives other bits
    than over 1, measured here).
``NPY_DISABLE_CPU_FEATURES=X86_V4 AVX512_ICL AVX512_SPR``
    NumPy's own dispatch (https://numpy.org/doc/stable/reference/simd/build-options.html):
    its AVX-512 float64 ``exp``, ``log``, ``power``, ``expm1``, ``log1p``, ``arcsin`` give other
    bits than its AVX2 ones (measured here), and the environments' rewards use them. numpy < 2.4
    names its AVX-512 targets otherwise (``AVX512F``, ``AVX512_SKX``, ...; those, untested here).

A variable the user has set keeps the user's value; :func:`in_force` records what each process
had and what the libraries took, in every cell's ``run.json`` and in the pre-training's cache
key. Not pinned: glibc's ``libm`` (every CPU with AVX2 also has FMA, so its ``ifunc`` choice is
the same on all of them), MuJoCo (its own compiled code, which none of these reach; not
checked across CPUs here). The cost: ``python benchmarks/pinned_numerics.py``.
"""

from __future__ import annotations

import functools
import os
import platform
from collections.abc import Mapping, MutableMapping
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from types import MappingProxyType
from typing import Any


def _numpy_avx512_targets() -> str:
    """NumPy's AVX-512 dispatch targets, by the names of the installed numpy (read from its
    metadata: numpy itself must not be imported yet)."""
    try:
        major, minor = (int(part) for part in version("numpy").split(".")[:2])
    except (PackageNotFoundError, ValueError):
        major, minor = 2, 4
    if (major, minor) >= (2, 4):
        return "X86_V4 AVX512_ICL AVX512_SPR"
    return " ".join(["AVX512F", "AVX512CD", "AVX512_KNL", "AVX512_KNM", "AVX512_SKX",
                     "AVX512_CLX", "AVX512_CNL", "AVX512_ICL", "AVX512_SPR"])  # fmt: skip


PINNED: Mapping[str, str] = MappingProxyType(
    {
        "ATEN_CPU_CAPABILITY": "avx2",
        "MKL_CBWR": "COMPATIBLE",
        "ONEDNN_MAX_CPU_ISA": "AVX2",
        "OPENBLAS_CORETYPE": "Haswell",
        "OPENBLAS_L2_SIZE": "256",
        "OPENBLAS_NUM_THREADS": "1",
        "NPY_DISABLE_CPU_FEATURES": _numpy_avx512_targets(),
    }
)
"""Each variable's value where the environment does not set it (the module docstring says why)."""


@functools.cache
def cpu_runs_pinned_paths(cpuinfo: Path = Path("/proc/cpuinfo")) -> bool:
    """Whether this CPU has what the pinned paths need: x86-64 with AVX2 and FMA (every Intel
    CPU since Haswell, 2013, and AMD since Excavator, 2015). Where ``/proc/cpuinfo`` cannot
    tell (not Linux), an x86-64 machine is taken to have them."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return False
    try:
        text = cpuinfo.read_text()
    except OSError:
        return True
    flags = next((line.split(":", 1)[1].split() for line in text.splitlines()
                  if line.startswith("flags")), [])  # fmt: skip
    return {"avx2", "fma"} <= set(flags)


def environment(base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The pinned variables as a process started from ``base`` (default: ``os.environ``) takes
    them: ``base``'s own value where it sets one, else :data:`PINNED`'s (none, on a CPU
    without the pinned paths: :func:`cpu_runs_pinned_paths`)."""
    base = os.environ if base is None else base
    defaults = PINNED if cpu_runs_pinned_paths() else {}
    return {**defaults, **{name: base[name] for name in PINNED if name in base}}


def pin(environ: MutableMapping[str, str] | None = None) -> dict[str, str]:
    """Set in ``environ`` (default: ``os.environ``) each pinned variable it lacks; return them all
    (:func:`environment`). It acts on this process's torch and numpy only if it comes before
    they load (and torch's first operator); on the processes started from it, always."""
    environ = os.environ if environ is None else environ
    pinned = environment(environ)
    for name, value in pinned.items():
        environ.setdefault(name, value)
    return pinned


MKL_BRANCHES = {0: "OFF", 1: "BRANCH_OFF", 2: "AUTO", 3: "COMPATIBLE", 4: "SSE2", 6: "SSSE3",
                7: "SSE4_1", 8: "SSE4_2", 9: "AVX", 10: "AVX2", 11: "AVX512_MIC", 12: "AVX512",
                13: "AVX512_MIC_E1", 14: "AVX512_E1"}  # fmt: skip
"""oneMKL's CNR branch constants (``MKL_CBWR_*`` in its developer reference)."""
MKL_CBWR_STRICT = 0x10000


def mkl_branch() -> str | None:
    """The CNR branch oneMKL took in this process (``AUTO`` for an ``AVX2`` it could not take;
    ``BRANCH_OFF``: CNR off), with ``,STRICT`` if strict; None where torch has no oneMKL.

    Asked of the oneMKL linked into torch, through its exported service function."""
    import ctypes

    import torch

    if not torch.backends.mkl.is_available():
        return None
    try:
        lib = ctypes.CDLL(str(Path(torch.__file__).parent / "lib" / "libtorch_cpu.so"))
        get = lib.mkl_serv_cbwr_get
    except (OSError, AttributeError):
        return None
    get.restype, get.argtypes = ctypes.c_int, [ctypes.c_int]
    value = get(-1)  # MKL_CBWR_ALL: the branch and the flags
    branch = MKL_BRANCHES.get(value & 0xFFFF, str(value & 0xFFFF))
    return branch + (",STRICT" if value & MKL_CBWR_STRICT else "")


def numpy_targets() -> list[str] | None:
    """NumPy's dispatch targets enabled in this process (``["X86_V3"]`` when pinned on an
    AVX-512 CPU); None if this numpy does not say."""
    import numpy as np

    try:
        from numpy._core import _multiarray_umath as umath
    except ImportError:  # numpy < 2
        umath = getattr(np.core, "_multiarray_umath", None)
    features = getattr(umath, "__cpu_features__", None)
    dispatch = getattr(umath, "__cpu_dispatch__", None)
    if features is None or dispatch is None:
        return None
    return [target for target in dispatch if features.get(target)]


def in_force() -> dict[str, Any]:
    """What a cell's ``run.json`` (``system.numerics``) and the pre-training's cache key record:
    ``environment`` (each pinned variable as this process has it, null where unset), and what the
    libraries took: ``torch_cpu_capability``, ``mkl_cbwr`` (:func:`mkl_branch`) and
    ``numpy_targets`` (:func:`numpy_targets`)."""
    import torch

    return {
        "environment": {name: os.environ.get(name) for name in PINNED},
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "mkl_cbwr": mkl_branch(),
        "numpy_targets": numpy_targets(),
    }

"""What produced a result, and when: the code's fingerprint, the git commit, the system and the
package versions, recorded beside what it made.

A git commit names the code only in a git checkout; an installed wheel has none. The fingerprint
is a hash of the package's own source files, so a cached artefact or a results cell can tell
whether the code that made it is the code that reads it, whatever way the package was installed.
"""

from __future__ import annotations

import functools
import hashlib
import os
import platform
import subprocess
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from forgetting_bench import numerics

PACKAGE = Path(__file__).resolve().parent
try:
    VERSION = version("forgetting-bench")
except PackageNotFoundError:  # running from a source tree that was never installed
    VERSION = "0.0.0+unknown"
"""The installed package's version (``forgetting_bench.__version__``)."""
PACKAGES = ("forgetting-bench", "numpy", "scipy", "pandas", "torch", "gymnasium", "matplotlib")
"""The distributions whose versions a cell's ``run.json`` records."""


@functools.cache
def code_fingerprint(*subpackages: str) -> str:
    """16 hex digits of the SHA-256 of the package's ``.py`` files (paths and contents): of
    the whole package, or only of the named subpackages and modules (``"agents"``,
    ``"seeding.py"``), which is what an artefact built by those depends on.

    Taken once per process (a process keeps the code it imported, whatever later edits do).
    """
    roots = [PACKAGE / name for name in subpackages] or [PACKAGE]
    files = sorted(
        {f for root in roots for f in ([root] if root.is_file() else root.rglob("*.py"))}
    )
    if not files:
        raise ValueError(f"no source files for {subpackages!r} under {PACKAGE}")
    digest = hashlib.sha256()
    for path in files:
        digest.update(path.relative_to(PACKAGE).as_posix().encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


@functools.cache
def package_versions(*names: str) -> dict[str, str]:
    """The installed version of each distribution in ``names`` (what a cached artefact's key
    records of the packages that shape it)."""
    return {name: version(name) for name in names}


def now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def git_commit(path: Path) -> str | None:
    """The commit of the git work tree holding ``path`` (``+dirty`` if modified), else None."""
    try:
        commit = subprocess.run(
            ["git", "-C", str(path), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(path), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("+dirty" if dirty else "")


def cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The CPU's model name (Linux's ``/proc/cpuinfo``), else what :mod:`platform` knows."""
    try:
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


@functools.cache
def system_info() -> dict[str, Any]:
    """Python, platform, the CPU (model and cores: timings are comparable only on the same),
    versions of the packages that shape the numbers, the numeric code paths in force
    (:func:`~forgetting_bench.numerics.in_force`: the pinned variables and what torch, oneMKL
    and numpy took), the git commit and the fingerprint of the package's code
    (:func:`~forgetting_bench.provenance.code_fingerprint`).

    Taken once per process, at its first cell: a worker keeps the code it imported, so later
    edits of the source tree must not be credited to its later cells. (Do not mutate.)"""
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = version(name)
        except PackageNotFoundError:
            versions[name] = None
    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "cpus": os.cpu_count(),
        "packages": versions,
        "numerics": numerics.in_force(),
        "git_commit": git_commit(PACKAGE),
        "code": code_fingerprint(),
    }

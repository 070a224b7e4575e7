"""What produced a result: a fingerprint of the code, recorded beside what it made.

A git commit names the code only in a git checkout; an installed wheel has none. The fingerprint
is a hash of the package's own source files, so a cached artefact or a results cell can tell
whether the code that made it is the code that reads it, whatever way the package was installed.
"""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent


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

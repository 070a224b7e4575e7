"""Files that are whole or absent: atomic writes, checksummed directories and file locks.

The lowest layer of what the project writes to disk; run directories, training checkpoints and
the pre-trained artefact cache are built on it.

- :func:`atomic_write_text` (``_json``, ``_arrays``, and :func:`atomic_copy`): write to a
  temporary name beside the target, fsync, rename into place: a reader sees the old file or the
  whole new one.
- :func:`manifest` and :func:`verify`: the size and SHA-256 of every file of a directory, so a
  completion marker can vouch for exactly those bytes and a torn or altered file is detected;
  :func:`seal` writes such a marker (``COMPLETE``), :func:`damage` checks a directory against it.
- :func:`file_lock`: an ``flock`` held while a ``with`` block runs (one process at a time).
- :func:`cached_build`: a cache entry built once from a content key: one builder per key under a
  lock, in a staging directory, sealed, renamed into place whole; a damaged entry is rebuilt.
- :func:`content_key`: the key, 16 hex digits of the SHA-256 of what shapes the entry.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import math
import os
import shutil
import sys
import tempfile
from collections.abc import Callable, Collection, Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np


def _umask() -> int:
    """The process's umask: read from ``/proc`` where Linux has it (reading it with
    ``os.umask`` means setting it, for a moment, under every thread)."""
    with contextlib.suppress(OSError, StopIteration, ValueError), open("/proc/self/status") as f:
        return int(next(line for line in f if line.startswith("Umask:")).split()[1], 8)
    mask = os.umask(0o077)
    os.umask(mask)
    return mask


def temporary_beside(path: Path, suffix: str = ".tmp") -> tuple[int, str]:
    """A new temporary file beside ``path`` (``mkstemp``'s descriptor and name), with the mode
    that opening ``path`` would give (0666 less the umask), not ``mkstemp``'s 0600: a file
    renamed into place keeps its mode, and results shared with a group must stay readable."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.fchmod(fd, 0o666 & ~_umask())
    return fd, tmp


def _atomic_write(path: Path, mode: str, write: Callable[[IO], object]) -> None:
    """Write with ``write(handle)`` to a temporary file beside ``path``, then rename it into
    place: readers see either the old file or the whole new one."""
    fd, tmp = temporary_beside(path)
    try:
        with os.fdopen(fd, mode, encoding=None if "b" in mode else "utf-8") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    _atomic_write(Path(path), "w", lambda handle: handle.write(text))


def to_json(data: Any, indent: int | None = None) -> str:
    """Strict JSON: numpy scalars become numbers, and NaN or ±inf become ``null`` (standard JSON
    has no spelling for them; each summary key documents what its null means)."""
    return json.dumps(_json_ready(data), indent=indent, sort_keys=True, allow_nan=False)


def _json_ready(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, str):  # numpy scalars
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def atomic_write_json(path: Path, data: Any) -> None:
    """``data`` as indented strict JSON (:func:`to_json`) to ``path``, atomically."""
    atomic_write_text(path, to_json(data, indent=2) + "\n")


def atomic_write_arrays(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """``np.savez_compressed`` to ``path``, atomically."""
    _atomic_write(Path(path), "wb", lambda handle: np.savez_compressed(handle, **arrays))


def atomic_copy(source: Path, target: Path) -> None:
    """Copy the file ``source`` to ``target``, atomically."""
    with open(source, "rb") as original:
        _atomic_write(Path(target), "wb", lambda handle: shutil.copyfileobj(original, handle))


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """The hex SHA-256 of the file at ``path``."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()


Manifest = dict[str, dict[str, Any]]
"""``{relative path: {"bytes": int, "sha256": str}}`` of the files of a directory."""


def manifest(
    directory: Path, exclude: Collection[str] = (), names: Collection[str] | None = None
) -> Manifest:
    """The size and SHA-256 of every file under ``directory`` (recursively, by POSIX path
    relative to it), except the relative paths in ``exclude`` (e.g. the marker that will hold
    the manifest); with ``names``, of those files only."""
    directory = Path(directory)
    if names is None:
        files = sorted(p for p in directory.rglob("*") if p.is_file())
    else:
        files = sorted(directory / name for name in names)
    entries: Manifest = {}
    for path in files:
        name = path.relative_to(directory).as_posix()
        if name not in exclude:
            entries[name] = {"bytes": path.stat().st_size, "sha256": sha256_file(path)}
    return entries


def verify(directory: Path, expected: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """What is wrong with ``directory`` against the manifest ``expected``: one line per missing
    file, wrong size or wrong checksum (empty if every listed file is whole). Files that the
    manifest does not list are not checked."""
    directory = Path(directory)
    problems = []
    for name, entry in expected.items():
        path = directory / name
        try:
            size = path.stat().st_size
        except OSError:
            problems.append(f"{name}: missing")
            continue
        if size != entry.get("bytes"):
            problems.append(f"{name}: {size} bytes, {entry.get('bytes')} expected")
        elif sha256_file(path) != entry.get("sha256"):
            problems.append(f"{name}: checksum differs")
    return problems


MARKER = "COMPLETE"
"""The completion marker :func:`seal` writes: ``{"files": manifest, ...}``, written last."""


def seal(directory: Path, names: Collection[str] | None = None, **fields: Any) -> None:
    """Mark ``directory`` complete: write its ``COMPLETE`` (atomically, last) holding the
    :func:`manifest` of its files (or of ``names``) under ``files``, beside ``fields``."""
    files = manifest(directory, exclude={MARKER}, names=names)
    atomic_write_json(Path(directory) / MARKER, {**fields, "files": files})


def damage(directory: Path, required: Collection[str] = ()) -> list[str]:
    """What is wrong with ``directory`` against the manifest in its ``COMPLETE``: why the marker
    is missing or unreadable, a ``required`` file it does not list, or (:func:`verify`) each
    listed file that is missing, resized or altered. Empty for a whole directory."""
    path = Path(directory) / MARKER
    try:
        marker = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return [f"{MARKER}: missing"]
    except (OSError, ValueError) as error:
        return [f"{MARKER}: unreadable ({error})"]
    files = marker.get("files") if isinstance(marker, dict) else None
    if not isinstance(files, dict) or not files:
        return [f"{MARKER} lists no files (written by an older version, or not sealed)"]
    unlisted = sorted(set(required) - set(files))
    if unlisted:
        return [f"{MARKER} does not list {', '.join(unlisted)}"]
    return verify(directory, files)


@contextlib.contextmanager
def file_lock(path: Path, blocking: bool = True) -> Iterator[bool]:
    """Hold an exclusive ``flock`` on ``path`` (created if missing) while the ``with`` block
    runs. Yields True once held; with ``blocking=False`` yields False at once if another process
    holds it (the block then runs without the lock and must not write)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def content_key(inputs: Mapping[str, Any]) -> str:
    """16 hex digits of the SHA-256 of ``inputs`` as JSON with sorted keys: the cache key of an
    entry built from what ``inputs`` lists (its config, the code and package versions)."""
    return hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:16]


def cached_build(
    cache: Path, key: str, files: Collection[str], build: Callable[[Path], None], what: str
) -> Path:
    """The cache entry ``cache/key``: as it is if whole, else built now.

    ``build(staging)`` writes ``files`` into the empty directory ``staging``; this then seals it
    (``COMPLETE`` listing ``files``) and renames it to ``cache/key``, so the entry appears whole
    or not at all. One process builds a key at a time (``cache/.<key>.lock``); another asking
    for it meanwhile waits, then uses the finished entry. A damaged entry (files that do not
    match its ``COMPLETE``) is rebuilt, with one line on stderr naming it (``what`` says what
    it is: "pre-trained model"). Under the lock, another staging directory of the key
    (``.<key>.<pid>.partial``) is a killed builder's and is removed.
    """
    cache = Path(cache)
    final = cache / key
    if not damage(final, files):
        return final
    with file_lock(cache / f".{key}.lock"):
        problems = damage(final, files)
        if not problems:  # another process built it while this one waited
            return final
        if final.exists():
            print(
                f"forgetting-bench: rebuilding damaged {what} {final} ({'; '.join(problems)})",
                file=sys.stderr,
            )
            shutil.rmtree(final)
        for stale in cache.glob(f".{key}.*.partial"):
            shutil.rmtree(stale, ignore_errors=True)
        staging = cache / f".{key}.{os.getpid()}.partial"
        staging.mkdir()
        try:
            build(staging)
            seal(staging, files)
            staging.rename(final)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    return final


def cache_dir() -> Path:
    """Where pre-trained models (and PTGM's play data, under ``play-data/``) are cached:
    ``$FORGETTING_BENCH_CACHE`` or ``~/.cache/forgetting-bench/pretrained``."""
    default = Path.home() / ".cache" / "forgetting-bench" / "pretrained"
    return Path(os.environ.get("FORGETTING_BENCH_CACHE", default))

"""What lets a long run survive a kill: numbered checkpoint directories, each written whole.

:class:`Checkpoints` keeps ``<root>/<step>/`` directories; one counts only once its ``COMPLETE``
marker is written (last), holding the size and SHA-256 of each of its files. The two newest whole
checkpoints are kept and older ones removed after a newer one is complete, so a kill at any
moment leaves a whole checkpoint (or none yet), and one damaged later (a truncated
``model.zip``, a disk error) has an older one to fall back to: :meth:`Checkpoints.latest` skips
a checkpoint whose files do not match its manifest, :meth:`Checkpoints.discard_damaged` removes
those and says what was wrong, :meth:`Checkpoints.discard` removes one that fails to load.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from forgetting_bench.provenance import now
from forgetting_bench.storage import MARKER as COMPLETE
from forgetting_bench.storage import damage, seal


class Checkpoints:
    """Checkpoint directories ``root/<step>``, written whole or not at all."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def _marked(self) -> list[Path]:
        """The checkpoints marked complete, oldest first (whole or damaged)."""
        return [p for p in self._steps() if (p / COMPLETE).is_file()]

    def latest(self) -> tuple[int, Path] | None:
        """The step and directory of the newest whole checkpoint (marked complete, and every
        file as its manifest records it), if any; damaged newer ones are skipped, not removed
        (:meth:`discard_damaged` does that)."""
        for directory in reversed(self._marked()):
            if not damage(directory):
                return int(directory.name), directory
        return None

    def discard(self, step: int) -> None:
        """Remove the checkpoint at ``step`` (e.g. one whose files verify but fail to load), so
        that :meth:`latest` falls back to the one before."""
        shutil.rmtree(self.root / str(step), ignore_errors=True)

    def discard_damaged(self) -> list[str]:
        """Remove every checkpoint marked complete whose files do not match its manifest;
        return one line for each, naming it and what is wrong."""
        lines = []
        for directory in self._marked():
            problems = damage(directory)
            if problems:
                shutil.rmtree(directory, ignore_errors=True)
                lines.append(f"checkpoint {directory} is damaged ({'; '.join(problems)}); removed")
        return lines

    @contextmanager
    def write(self, step: int) -> Iterator[Path]:
        """A fresh directory for the checkpoint at ``step``: fill it inside the ``with``; on a
        clean exit its manifest is written into its ``COMPLETE``, and of the others only the
        newest whole one is kept (damaged, older and partly written ones are removed)."""
        directory = self.root / str(step)
        if directory.exists():
            shutil.rmtree(directory)
        directory.mkdir(parents=True)
        yield directory
        seal(directory, written_at=now())
        fallback = None
        for other in reversed(self._steps()):
            if other == directory:
                continue
            if fallback is None and int(other.name) < step and self._whole(other):
                fallback = other
            else:  # older than the fallback, damaged, newer (stale), or partly written
                shutil.rmtree(other)

    def _steps(self) -> list[Path]:
        """Every checkpoint directory, whole or not, oldest first."""
        if not self.root.is_dir():
            return []
        return sorted(
            (p for p in self.root.iterdir() if p.name.isdigit()), key=lambda p: int(p.name)
        )

    @staticmethod
    def _whole(directory: Path) -> bool:
        return not damage(directory)

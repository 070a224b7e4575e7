"""What lets a long run survive a kill: numbered checkpoints and an append-only training log.

:class:`Checkpoints` keeps ``<root>/<step>/`` directories; one counts only once its ``COMPLETE``
marker is written (last), and older ones are removed after a newer one is complete, so a kill at
any moment leaves at least one whole checkpoint (or none yet).

:class:`TidyCSV` is an output format for SB3's logger that appends ``step,key,value`` rows: new
keys may appear at any time without rewriting the file, and a resumed run first cuts the rows
past its checkpoint (:func:`truncate_log`) so the log continues without duplicates.
"""

from __future__ import annotations

import csv
import importlib.util
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from numbers import Number
from pathlib import Path
from typing import Any

import pandas as pd
from stable_baselines3.common.logger import KVWriter, Logger, TensorBoardOutputFormat

from forgetting_bench.experiment.rundir import now
from forgetting_bench.storage import atomic_write_json, atomic_write_text

COMPLETE = "COMPLETE"


class Checkpoints:
    """Checkpoint directories ``root/<step>``, written whole or not at all."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def _complete(self) -> list[Path]:
        if not self.root.is_dir():
            return []
        done = [p for p in self.root.iterdir() if p.name.isdigit() and (p / COMPLETE).is_file()]
        return sorted(done, key=lambda p: int(p.name))

    def latest(self) -> tuple[int, Path] | None:
        """The step and directory of the newest complete checkpoint, if any."""
        done = self._complete()
        return (int(done[-1].name), done[-1]) if done else None

    @contextmanager
    def write(self, step: int) -> Iterator[Path]:
        """A fresh directory for the checkpoint at ``step``: fill it inside the ``with``; on a
        clean exit it is marked complete and the older checkpoints are removed."""
        directory = self.root / str(step)
        if directory.exists():
            shutil.rmtree(directory)
        directory.mkdir(parents=True)
        yield directory
        atomic_write_json(directory / COMPLETE, {"written_at": now()})
        for old in self._complete():
            if int(old.name) != step:
                shutil.rmtree(old)
        for partial in self.root.iterdir():  # left by a kill half-way through writing
            if partial.name.isdigit() and not (partial / COMPLETE).is_file():
                shutil.rmtree(partial)

    def remove(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)


LOG_COLUMNS = ["step", "key", "value"]


class TidyCSV(KVWriter):
    """SB3 logger output: one ``step,key,value`` row per numeric value, appended and flushed."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        new = not self.path.is_file()
        self.file = self.path.open("a", newline="", encoding="utf-8")
        self.writer = csv.writer(self.file)
        if new:
            self.writer.writerow(LOG_COLUMNS)

    def write(
        self, key_values: dict[str, Any], key_excluded: dict[str, tuple[str, ...]], step: int = 0
    ) -> None:
        for key, value in sorted(key_values.items()):
            if "csv" in (key_excluded.get(key) or ()) or not isinstance(value, Number):
                continue
            self.writer.writerow([step, key, value])
        self.file.flush()

    def close(self) -> None:
        self.file.close()


def truncate_log(path: Path, last_step: int) -> None:
    """Drop the rows of the log at ``path`` written after ``last_step`` (the checkpoint's)."""
    if not Path(path).is_file():
        return
    log = pd.read_csv(path)
    atomic_write_text(Path(path), log[log["step"] <= last_step].to_csv(index=False))


def make_logger(folder: Path) -> Logger:
    """SB3's logger writing ``folder/progress.csv`` (tidy) and, when ``tensorboard`` is
    installed, TensorBoard event files in ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    formats: list[KVWriter] = [TidyCSV(folder / "progress.csv")]
    if importlib.util.find_spec("tensorboard") is not None:
        formats.append(TensorBoardOutputFormat(str(folder)))
    return Logger(str(folder), formats)

"""Reading a results directory: which cells are complete, broken, failed, incomplete or missing.

A cell enters the numbers only when it is marked complete, the files its ``COMPLETE`` vouches for
are whole (:meth:`~forgetting_bench.runs.rundir.RunDirectory.damage`) and every file parses
as the run-directory contract says (``docs/run-directory.md``); any other marked-complete cell is
*broken*, and the report lists it with the reason instead of using or dropping it silently.

What is read here is what every testbed's cells share; what a cell's ``config.json`` says that
only its testbed understands (a robotic cell's ``resolved`` sequence) is read by that testbed's
report section, from :attr:`Results.configs`.
"""

from __future__ import annotations

import csv
import io
import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from forgetting_bench.errors import RunDirectoryError
from forgetting_bench.runs.rundir import (
    CELLS,
    CONFIG,
    ERROR,
    MATRIX,
    METRICS,
    RUN,
    SUMMARY,
    RunDirectory,
)


@dataclass
class Results:
    """The cells of one results directory.

    ``runs`` has one row per usable cell: ``run_id, testbed, method, seed``, one column per
    parameter of the testbed (``param.<name>``), one per parameter of the method
    (``method_param.<name>``, from ``config.json``'s ``method_params``; none for cells written
    before methods had parameters of their own) and one per summary value (``summary.<name>``).
    """

    root: Path
    runs: pd.DataFrame
    failed: dict[str, str] = field(default_factory=dict)
    """run id -> last line of its error."""
    broken: dict[str, str] = field(default_factory=dict)
    """run id -> why a cell marked complete cannot be used (damaged or unreadable files)."""
    incomplete: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    """Cells that matrix.json lists but that have no run directory."""
    configs: dict[str, dict[str, Any]] = field(default_factory=dict)
    """run id -> the cell's ``config.json``, of every usable cell."""
    notes: list[str] = field(default_factory=list)
    """Warnings about how the cells were read, for the report's status list."""
    tables: dict[str, pd.DataFrame] = field(default_factory=dict, repr=False)
    """run id -> its parsed ``metrics.csv`` (checked once, when loaded)."""

    def metrics(self, run_id: str) -> pd.DataFrame:
        return self.tables[run_id]

    def of(self, testbed: str) -> pd.DataFrame:
        return self.runs[self.runs["testbed"] == testbed] if len(self.runs) else self.runs


class BrokenCellError(RunDirectoryError):
    """A cell marked complete whose files are damaged or do not follow the contract."""


@dataclass(frozen=True)
class _Cell:
    config: dict[str, Any]
    summary: dict[str, Any]
    system: dict[str, Any]
    metrics: pd.DataFrame


def load_results(root: Path) -> Results:
    """Scan ``root/cells``; cells without a completion marker are listed, not read."""
    root = Path(root)
    if not (root / CELLS).is_dir():
        raise RunDirectoryError(
            f"{str(root)!r} is not a results directory (no {CELLS}/ inside); "
            "give the --out directory of `forgetting-bench run`"
        )
    results = Results(root, pd.DataFrame())
    rows, systems = [], {}
    for path in sorted((root / CELLS).iterdir()):
        if not path.is_dir():
            continue
        run_dir = RunDirectory(root, path.name)
        if not run_dir.marked_complete:
            if (path / ERROR).is_file():
                results.failed[path.name] = _last_line(path / ERROR)
            else:
                results.incomplete.append(path.name)
            continue
        try:
            cell = _read_cell(run_dir)
        except BrokenCellError as error:
            results.broken[path.name] = str(error)
            continue
        results.configs[path.name] = cell.config
        results.tables[path.name] = cell.metrics
        systems[path.name] = cell.system
        rows.append({
            "run_id": path.name,
            "testbed": cell.config["testbed"],
            "method": cell.config["method"],
            "seed": cell.config["seed"],
            **{f"param.{k}": v for k, v in cell.config["params"].items()},
            **{f"method_param.{k}": v for k, v in cell.config.get("method_params", {}).items()},
            **{f"summary.{k}": v for k, v in cell.summary.items()
               if not isinstance(v, dict | list)},
        })  # fmt: skip
    results.runs = pd.DataFrame(rows)
    results.notes += provenance_notes(systems)
    results.missing = _missing(root, set(results.tables) | set(results.failed)
                               | set(results.broken) | set(results.incomplete))  # fmt: skip
    return results


def _last_line(path: Path) -> str:
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").strip().splitlines()
    except OSError as error:
        return f"(unreadable {path.name}: {error.strerror})"
    return lines[-1] if lines else f"(empty {path.name})"


def _missing(root: Path, present: set[str]) -> list[str]:
    if not (root / MATRIX).is_file():
        return []
    try:
        listed = [c["run_id"] for c in json.loads((root / MATRIX).read_text())["cells"]]
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise RunDirectoryError(f"corrupt {root / MATRIX}: {error}") from None
    return [r for r in listed if r not in present]


def _read_cell(run_dir: RunDirectory) -> _Cell:
    """The files of a cell marked complete, checked; :class:`BrokenCellError` with the first
    reason it cannot be used."""
    damage = run_dir.damage()
    if damage:
        raise BrokenCellError("; ".join(damage))
    config, summary, run = (_json(run_dir.path / name) for name in (CONFIG, SUMMARY, RUN))
    if not (
        isinstance(config, dict)
        and all(isinstance(config.get(k), str) for k in ("testbed", "method"))
        and isinstance(config.get("seed"), int)
        and isinstance(config.get("params"), dict)
        and isinstance(config.get("method_params", {}), dict)
    ):
        raise BrokenCellError(
            f"{CONFIG} is not a cell record (an object with testbed, method, seed and params, "
            "and method_params an object if present)"
        )
    if not isinstance(summary, dict):
        raise BrokenCellError(f"{SUMMARY} is not an object")
    system = run.get("system") if isinstance(run, dict) else None
    return _Cell(config, summary, system if isinstance(system, dict) else {}, _metrics(run_dir))


def _json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as error:
        raise BrokenCellError(f"cannot read {path.name}: {error}") from None


def _metrics(run_dir: RunDirectory) -> pd.DataFrame:
    """``metrics.csv`` parsed strictly: a header starting with ``step``, every row whole (as many
    fields as the header, the file ending in a newline), numbers only, steps increasing."""
    try:
        text = (run_dir.path / METRICS).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise BrokenCellError(f"cannot read {METRICS}: {error}") from None
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or not rows[0] or rows[0][0] != "step":
        raise BrokenCellError(f"{METRICS} does not start with a header whose first column is step")
    if len(rows) < 2:
        raise BrokenCellError(f"{METRICS} has a header and no rows")
    short = [i for i, row in enumerate(rows[1:], start=2) if len(row) != len(rows[0])]
    if short or not text.endswith("\n"):
        where = f"line {short[0]}" if short else "its last line"
        raise BrokenCellError(f"{METRICS} is truncated or malformed ({where} is not a whole row)")
    table = pd.read_csv(io.StringIO(text))
    for column in table.columns:
        if not pd.api.types.is_numeric_dtype(table[column]):
            raise BrokenCellError(f"{METRICS} column {column!r} holds text, not numbers")
    if (table["step"].diff().dropna() <= 0).any():
        raise BrokenCellError(f"{METRICS}: steps are not increasing")
    return table


def provenance_notes(systems: dict[str, dict[str, Any]]) -> list[str]:
    """Warnings when the cells (run id -> ``run.json``'s ``system``) come from different git
    commits or different code (the package's source fingerprint)."""
    notes = []
    for key, what in (("git_commit", "git commits"), ("code", "code fingerprints")):
        counts = Counter(str(s.get(key)) if s.get(key) is not None else None
                         for s in systems.values())  # fmt: skip
        if len(counts) > 1:
            listed = ", ".join(
                f"`{value}` ({count} cells)" if value is not None else f"none recorded ({count})"
                for value, count in sorted(counts.items(), key=lambda kv: (-kv[1], str(kv[0])))
            )
            notes.append(f"the cells come from {len(counts)} different {what}: {listed}")
    return notes


def param_columns(runs: pd.DataFrame) -> list[str]:
    return [c for c in runs.columns if c.startswith("param.")]

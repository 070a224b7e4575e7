"""Tables to disk (Markdown, LaTeX and CSV), with FPC-style "value [low, high]" cells."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from forgetting_bench.metrics.bootstrap import Interval
from forgetting_bench.storage import atomic_write_text


def nan_row() -> dict[str, float]:
    """The ``mean, low, high`` of a missing value."""
    return dict.fromkeys(("mean", "low", "high"), np.nan)


def interval_row(function: Callable[..., Interval], *samples, **kwargs) -> dict[str, float]:
    """``mean, low, high`` (a tidy table's columns) of the scalar interval ``function(*samples,
    **kwargs)``; NaN, without calling it, unless every value of the samples is finite (a missing
    value leaves a gap, not a number of the rest).

    >>> from forgetting_bench.metrics.bootstrap import bootstrap_ci
    >>> interval_row(bootstrap_ci, [0.5, 0.5])
    {'mean': 0.5, 'low': 0.5, 'high': 0.5}
    >>> interval_row(bootstrap_ci, [0.5, float("nan")])
    {'mean': nan, 'low': nan, 'high': nan}
    """
    if not all(np.isfinite(np.asarray(s, dtype=float)).all() for s in samples):
        return nan_row()
    iv = function(*samples, **kwargs)
    return {"mean": float(iv.estimate), "low": float(iv.low), "high": float(iv.high)}


def format_interval(mean: float, low: float, high: float, digits: int = 2) -> str:
    """``"0.52 [0.41, 0.63]"``; without an interval (one seed) just the value; "—" without a
    value (nothing to compare against, e.g. no forward-transfer reference).

    >>> format_interval(0.5249, 0.4102, 0.6317)
    '0.52 [0.41, 0.63]'
    >>> format_interval(0.5, float("nan"), float("nan"))
    '0.50'
    >>> format_interval(float("nan"), float("nan"), float("nan"))
    '—'
    """
    if math.isnan(mean):
        return "—"
    if math.isnan(low) or math.isnan(high):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def interval_table(
    tidy: pd.DataFrame, rows: str, columns: str, labels: dict[str, str] | None = None
) -> pd.DataFrame:
    """Pivot tidy ``mean, low, high`` rows into a table of formatted interval cells (empty where
    a row has no value for a column, e.g. a method that did not run in a setting)."""
    cells = tidy.assign(
        cell=[
            format_interval(m, lo, hi)
            for m, lo, hi in zip(tidy["mean"], tidy["low"], tidy["high"], strict=True)
        ]
    )
    table = cells.pivot(index=rows, columns=columns, values="cell")
    table = table.reindex(index=list(dict.fromkeys(tidy[rows])))  # rows in order of appearance
    order = list(dict.fromkeys(tidy[columns]))
    table = table[order].fillna("").rename(columns=labels or {})
    table.columns.name = None
    return table.reset_index()


def write_table(table: pd.DataFrame, directory: Path, name: str) -> dict[str, str]:
    """Write ``name.md``, ``name.tex`` and ``name.csv``.

    Returns the Markdown text (key ``markdown``) and the file name per extension.
    """
    directory.mkdir(parents=True, exist_ok=True)
    # Text cells are already formatted; tabulate would re-parse "0.50" as a number, print 0.5.
    text = [i for i, dtype in enumerate(table.dtypes) if not pd.api.types.is_numeric_dtype(dtype)]
    markdown = table.to_markdown(index=False, floatfmt=".4g", disable_numparse=text)
    atomic_write_text(directory / f"{name}.md", markdown + "\n")
    atomic_write_text(directory / f"{name}.csv", table.to_csv(index=False))
    atomic_write_text(
        directory / f"{name}.tex", table.to_latex(index=False, float_format="%.4g", escape=True)
    )
    return {"markdown": markdown, **{ext: f"{name}.{ext}" for ext in ("md", "csv", "tex")}}

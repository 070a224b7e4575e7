"""The pieces a report section is made of: a table and a figure, each written under the report
directory and linked from the page relatively (so the directory can be moved as a whole).

A testbed's section (:attr:`forgetting_bench.testbeds.Testbed.report`) is a list of Markdown
lines; these helpers write the files and return the lines that show them.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
from matplotlib.figure import Figure

from forgetting_bench.report.figures import save_figure
from forgetting_bench.report.tables import write_table

FIGURES, TABLES = "figures", "tables"
"""The report directory's subdirectories for figures and tables."""


def table_block(table: pd.DataFrame, out: Path, name: str) -> list[str]:
    """Write ``table`` in every format under ``out/tables``; the Markdown and a line of links,
    for the page."""
    written = write_table(table, out / TABLES, name)
    links = ", ".join(f"[{written[ext]}]({TABLES}/{written[ext]})" for ext in ("md", "csv", "tex"))
    return [written["markdown"], "", f"Tables: {links}", ""]


def figure_block(figure: Figure, out: Path, name: str, alt: str) -> list[str]:
    """Save ``figure`` as ``out/figures/<name>`` (and close it); the image line, for the page."""
    save_figure(figure, out / FIGURES / name)
    return [f"![{alt}]({FIGURES}/{name})", ""]

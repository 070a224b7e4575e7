"""FPC Tables 4 and 5's shapes: forward transfer against training from scratch, rows settings
and columns methods, cells "mean [90% CI]" over seeds — Table 4 on the whole sequence's success
(two rows per setting: FPC's fraction of stages solved, and all stages solved), Table 5 on each
stage's own success — written as Markdown, LaTeX and CSV, after the scratch reference each
setting is measured against.

    python analysis/fpc_tables.py RESULTS_DIR [OUT_DIR]
"""

from __future__ import annotations

import sys

from _results import results_and_out

from forgetting_bench.report.tables import interval_table, write_table
from forgetting_bench.testbeds.robotic import report as robotic

if __name__ == "__main__":
    results, out, _ = results_and_out(__doc__)
    settings = robotic.find_settings(results)
    if not any(s.reference is not None for s in settings):
        sys.exit("no setting has a `scratch` reference to measure forward transfer against")
    print(write_table(robotic.reference_table(settings), out, "fpc_references")["markdown"])
    for name, tidy in (
        ("fpc_table4", robotic.sequence_transfer_table(results, settings)),
        ("fpc_table5", robotic.stage_transfer_table(results, settings)),
    ):
        written = write_table(interval_table(tidy, "setting", "method"), out, name)
        print(written["markdown"], end="\n\n")

"""What every analysis script starts with: ``RESULTS_DIR [OUT_DIR]`` (OUT_DIR defaults to
``RESULTS_DIR/analysis``), parsed, and the results directory loaded; what the report would say
in its status and its RoboticSequence section's warnings (cells left out of the numbers, mixed
provenance, sequences not recorded) goes to stderr."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from forgetting_bench.errors import ForgettingBenchError
from forgetting_bench.report.results import Results, load_results
from forgetting_bench.testbeds.robotic.report import read_sequences


def results_and_out(
    doc: str, options: Callable[[argparse.ArgumentParser], None] | None = None
) -> tuple[Results, Path, argparse.Namespace]:
    """The loaded results, the output directory and the parsed arguments of a script whose
    docstring is ``doc``; ``options`` adds the script's own arguments."""
    parser = argparse.ArgumentParser(
        description=doc, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("results", type=Path, help="a results directory written by `run`")
    parser.add_argument("out", type=Path, nargs="?", help="default: RESULTS/analysis")
    if options is not None:
        options(parser)
    args = parser.parse_args()
    try:
        results = load_results(args.results)
    except ForgettingBenchError as error:
        sys.exit(f"error: {error}")
    for run_id, reason in results.broken.items():
        print(f"warning: broken cell {run_id} left out: {reason}", file=sys.stderr)
    for note in results.notes + read_sequences(results).notes:
        print(f"warning: {note}", file=sys.stderr)
    return results, args.out or args.results / "analysis", args

"""Seed-batched against unbatched RoboticSequence cells: the same settings, run both ways.

Reads results directories — BATCHED (``run --seed-batch S``) and SEPARATE (one or more: the
same matrix without it) — and, for every robotic method in both, per seed and as the mean over
seeds with a 90% bootstrap CI: the whole sequence's success (fraction of stages solved, FPC) and
the fraction of episodes solving every stage, averaged over the evaluation points, and each
stage's success on its own; and the difference of the two means, with a 90% two-sample
bootstrap CI and Welch's t-test (the seeds of the two ways are independent draws). Writes
``OUT/seed_batch_agreement.md`` (``--out``, default BATCHED/analysis) and prints it; says which
batched means fall outside the unbatched CI and the reverse, and which differences' CIs exclude
0.

    python analysis/seed_batch_agreement.py BATCHED SEPARATE [SEPARATE ...] [--out OUT]
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from forgetting_bench.errors import ForgettingBenchError
from forgetting_bench.metrics.bootstrap import bootstrap_ci, bootstrap_difference
from forgetting_bench.report.results import Results, load_results

MEASURES = ("success", "all_solved", "stage0", "stage1")
"""Metrics columns averaged over a run's evaluation points."""
TOLERANCE = 1e-9
"""A mean equal to a bound (a CI of width 0 included) is inside it, whatever the rounding."""


def per_seed(results: Results) -> pd.DataFrame:
    """One row per robotic cell: method, seed and the mean of each measure over its curve."""
    rows = []
    for run in results.of("robotic").itertuples():
        metrics = results.metrics(run.run_id)
        means = {m: float(metrics[m].mean()) for m in MEASURES if m in metrics}
        rows.append({"method": run.method, "seed": run.seed, **means})
    return pd.DataFrame(rows)


def interval(values: np.ndarray) -> tuple[float, float, float]:
    ci = bootstrap_ci(values)
    return float(ci.estimate), float(ci.low), float(ci.high)


def difference(b: np.ndarray, s: np.ndarray) -> tuple[float, float, float, float]:
    """``mean(b) − mean(s)``, its 90% two-sample percentile bootstrap CI, and Welch's p."""
    ci = bootstrap_difference(b, s)
    with warnings.catch_warnings():  # NaN, with a warning, when both samples are constant
        warnings.simplefilter("ignore", RuntimeWarning)
        p = stats.ttest_ind(b, s, equal_var=False).pvalue
    return float(ci.estimate), float(ci.low), float(ci.high), float(p)


def compare(batched: pd.DataFrame, separate: pd.DataFrame) -> list[str]:
    header = (
        "| method | measure | batched (seeds) | separate (seeds) | batched − separate [CI], "
        "Welch p | per seed, batched − separate |"
    )
    lines = [header, "|---|---|---|---|---|---|"]
    outside = []
    for method in sorted(set(batched["method"]) & set(separate["method"])):
        mine = batched[batched["method"] == method].set_index("seed").sort_index()
        theirs = separate[separate["method"] == method].set_index("seed").sort_index()
        shared = mine.index.intersection(theirs.index)
        for measure in MEASURES:
            if measure not in mine or measure not in theirs:
                continue
            b, s = interval(mine[measure].to_numpy()), interval(theirs[measure].to_numpy())
            d = difference(mine[measure].to_numpy(), theirs[measure].to_numpy())
            diffs = ", ".join(f"s{k}: {mine.at[k, measure] - theirs.at[k, measure]:+.2f}"
                              for k in shared)  # fmt: skip
            lines.append(f"| {method} | {measure} | {b[0]:.2f} [{b[1]:.2f}, {b[2]:.2f}] "
                         f"({len(mine)}) | {s[0]:.2f} [{s[1]:.2f}, {s[2]:.2f}] ({len(theirs)}) "
                         f"| {d[0]:+.2f} [{d[1]:+.2f}, {d[2]:+.2f}], p = {d[3]:.2g} "
                         f"| {diffs} |")  # fmt: skip
            if not s[1] - TOLERANCE <= b[0] <= s[2] + TOLERANCE:
                outside.append(f"{method} {measure}: batched mean {b[0]:.2f} outside the "
                               f"unbatched CI [{s[1]:.2f}, {s[2]:.2f}]")  # fmt: skip
            if not b[1] - TOLERANCE <= s[0] <= b[2] + TOLERANCE:
                outside.append(f"{method} {measure}: unbatched mean {s[0]:.2f} outside the "
                               f"batched CI [{b[1]:.2f}, {b[2]:.2f}]")  # fmt: skip
            if not d[1] - TOLERANCE <= 0 <= d[2] + TOLERANCE:
                outside.append(f"{method} {measure}: difference {d[0]:+.2f}, CI [{d[1]:+.2f}, "
                               f"{d[2]:+.2f}] excludes 0 (Welch p = {d[3]:.2g})")  # fmt: skip
    return [*lines, "", *(f"- {line}" for line in outside or ["every mean lies in the other's CI"])]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("batched", type=Path)
    parser.add_argument("separate", type=Path, nargs="+")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    try:
        batched = per_seed(load_results(args.batched))
        separate = pd.concat([per_seed(load_results(path)) for path in args.separate])
    except ForgettingBenchError as error:
        sys.exit(f"error: {error}")
    lines = [
        "# Seed-batched against unbatched cells",
        "",
        "Means over each run's evaluation points; mean over seeds [90% bootstrap CI].",
        "",
        *compare(batched, separate),
    ]
    out = args.out or args.batched / "analysis"
    out.mkdir(parents=True, exist_ok=True)
    (out / "seed_batch_agreement.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

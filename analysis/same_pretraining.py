"""Do the cells of one results directory start from the π_pre of another's? (issue 37)

Before SAC's first update (``learning_starts``) a cell's policy is π_pre unchanged, for every
method that does not alter it when fine-tuning begins (not PackNet, which prunes it; not
scratch). Its evaluations at those steps are then the reference cell's of the same seed, value
for value, where both are pre-trained alike: the evaluation episodes are seeded by the seed
alone. For each method of ``--methods`` in RESULTS, prints how many seeds match REFERENCE's
``--reference`` cells (fine-tuning's, by default) at every evaluation step up to
``--before``, and which do not.

    python analysis/same_pretraining.py RESULTS REFERENCE [--methods mas,agem]
        [--reference finetune] [--before 1000]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from forgetting_bench.report.results import Results, load_results

SUCCESS = ["success", "all_solved", "stage0", "stage1"]
"""The evaluation columns compared (and their deterministic ``_det`` twins): not the probes'
log-likelihoods, KL and CKA, whose states changed with ``3ba07fd``."""


def _by_seed(results: Results, method: str) -> dict[int, str]:
    runs = results.of("robotic")
    if not len(runs):
        return {}
    runs = runs[runs["method"] == method]
    return dict(zip(runs["seed"], runs["run_id"], strict=True))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", type=Path)
    parser.add_argument("reference", type=Path)
    parser.add_argument("--methods", default="mas,agem")
    parser.add_argument("--reference", dest="reference_method", default="finetune")
    parser.add_argument("--before", type=int, default=1_000)
    args = parser.parse_args()
    results, reference = load_results(args.results), load_results(args.reference)
    theirs = _by_seed(reference, args.reference_method)
    for method in args.methods.split(","):
        same, differ = [], []
        for seed, run_id in sorted(_by_seed(results, method).items()):
            if seed not in theirs:
                continue
            a, b = results.metrics(run_id), reference.metrics(theirs[seed])
            columns = [c for c in SUCCESS + [f"{c}_det" for c in SUCCESS] if c in a and c in b]
            a = a[a["step"] <= args.before].set_index("step")[columns]
            b = b[b["step"] <= args.before].set_index("step")[columns]
            (same if a.equals(b) else differ).append(seed)
        total, of = len(same) + len(differ), args.reference_method
        print(f"{method}: {len(same)} of {total} seeds equal {of}'s at steps <= {args.before}; "
              f"differing: {differ or 'none'}")  # fmt: skip


if __name__ == "__main__":
    main()

"""Does pre-training train the critic? Q of π_pre's critic against Monte-Carlo returns (issue 12).

For every seed of a matrix preset's RoboticSequence cells, builds (or takes from the artefact
cache, ``$FORGETTING_BENCH_CACHE``) the pre-training those cells use and the same pre-training
with BC alone, and reports for each: the per-stage success of π_pre, the time of each phase,
and how well the critic predicts π_pre's soft Monte-Carlo returns on the retained episodes,
which neither fit saw (:func:`forgetting_bench.testbeds.robotic.pretraining.critic_check`:
Pearson correlation and mean |Q − G| / mean |G|). BC alone leaves the critic as initialised.
One pre-training at a time, one torch thread (as a cell builds it). Writes ``OUT/critic.csv``
and ``OUT/critic.md``.

    python analysis/critic_pretraining.py main:laptop --out docs/results/main-laptop
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import pandas as pd
import torch

from forgetting_bench.experiment.matrix import load_matrix
from forgetting_bench.testbeds.robotic.pretrained import pretrain
from forgetting_bench.testbeds.robotic.run import cache_dir


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("matrix", help="NAME[:PRESET] with robotic cells")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    torch.set_num_threads(1)
    matrix, preset = load_matrix(args.matrix)
    cells = [c for c in matrix.cells(preset) if c.testbed == "robotic" and c.method != "scratch"]
    configs = {c.config.pretrain_config(c.seed) for c in cells}
    rows = []
    for config in sorted(configs, key=lambda c: (c.sequence, c.seed)):
        for variant in dict.fromkeys((config, dataclasses.replace(config, method="bc"))):
            summary = pretrain(variant, cache_dir()).summary
            rows.append({
                "sequence": variant.sequence, "seed": variant.seed, "method": variant.method,
                **{f"success {k}": v for k, v in summary["stage_success"].items()},
                **{f"{phase} s": s for phase, s in summary["seconds"].items()},
                "wall s": summary["wall_seconds"],
                **{f"critic {k}": v for k, v in summary["critic"].items() if k != "n"},
                "retained transitions": summary["critic"]["n"],
            })  # fmt: skip
    table = pd.DataFrame(rows)
    args.out.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out / "critic.csv", index=False)
    means = table.drop(columns="seed").groupby(["sequence", "method"], sort=False).mean()
    text = (
        "Per seed:\n\n" + table.to_markdown(index=False, floatfmt=".3g")
        + "\n\nMean over seeds:\n\n" + means.to_markdown(floatfmt=".3g") + "\n"
    )  # fmt: skip
    (args.out / "critic.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()

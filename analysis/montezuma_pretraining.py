"""How fast RND-PPO learns Room 7 from Room 7 starts (issue 15, part 3): the pre-training of
``MontezumaConfig``'s defaults (but ``pretrain_steps``; its episodes confined to the FAR rooms,
as the testbed's ``pretraining_env``), with both rooms' probes every
``--every`` steps, for each seed of ``--seeds``. Writes ``OUT/pretraining.csv`` (seed, step,
Room 1's and Room 7's success) as it goes.

    python analysis/montezuma_pretraining.py [--seeds 0] [--steps 204800] [--every 20480]
        [--out montezuma-pretraining]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd
import torch

from forgetting_bench.agents.families import RND_FAMILY
from forgetting_bench.seeding import derive_seed
from forgetting_bench.storage import atomic_write_text
from forgetting_bench.testbeds import discrete
from forgetting_bench.testbeds.montezuma.run import MontezumaConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--steps", type=int, default=204_800)
    parser.add_argument("--every", type=int, default=20_480)
    parser.add_argument("--out", type=Path, default=Path("montezuma-pretraining"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = MontezumaConfig(pretrain_steps=args.steps)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in map(int, args.seeds.split(",")):
        torch.manual_seed(seed)
        env = config.pretraining_env()
        model = discrete.fresh_agent(config, seed, "CnnPolicy", env, "pretrain")
        for step in range(0, args.steps + 1, args.every):
            if step:
                episodes = derive_seed(seed, "analysis/montezuma-pretraining", step)
                RND_FAMILY.learn(model, args.every, episodes, first=step == args.every)
            room1, room7 = config.part_success(model, derive_seed(seed, "analysis/montezuma-probe"))
            rows.append({"seed": seed, "step": step, "room1": room1, "room7": room7})
            print(rows[-1], flush=True)
            atomic_write_text(args.out / "pretraining.csv", pd.DataFrame(rows).to_csv(index=False))


if __name__ == "__main__":
    main()

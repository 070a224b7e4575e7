"""What the cloning budget does to the BabyAI bot's clone (issue 15, part 2): for every seed of
``--seeds`` and every budget of ``--episodes`` it builds (or takes from the cache) the clone of
``BabyAIConfig``'s defaults but ``clone_episodes`` (so a matrix of the same settings reuses the
artefacts) and reads its success from each stage's saved states (``eval_episodes`` held-out bot
episodes) and the log-likelihood it gives the bot's actions on them. Writes ``OUT/budget.csv``
and ``OUT/budget.md``.

    python analysis/babyai_budget.py [--seeds 0,1,2,3,4] [--episodes 2,5,10,20]
        [--out babyai-budget]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pandas as pd
import torch

from forgetting_bench.agents.families import PPO_FAMILY
from forgetting_bench.seeding import derive_seed
from forgetting_bench.storage import atomic_write_text
from forgetting_bench.testbeds.babyai.bot import bot_data
from forgetting_bench.testbeds.babyai.env import STAGES
from forgetting_bench.testbeds.babyai.run import BabyAIConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0,1,2,3,4")
    parser.add_argument("--episodes", default="2,5,10,20")
    parser.add_argument("--out", type=Path, default=Path("babyai-budget"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    held_out = [derive_seed(0, "analysis/babyai-held-out", i) for i in range(20)]
    observations, actions = map(torch.as_tensor, bot_data(BabyAIConfig().make_env(), held_out))
    rows = []
    for seed in map(int, args.seeds.split(",")):
        for episodes in map(int, args.episodes.split(",")):
            artefact = BabyAIConfig(clone_episodes=episodes).pretrain(seed)
            summary = json.loads((artefact / "summary.json").read_text(encoding="utf-8"))
            model = PPO_FAMILY.load(artefact / "model.zip", None)
            loglik = PPO_FAMILY.log_likelihood(model.policy, observations, actions).mean()
            rows.append({
                "clone_episodes": episodes, "seed": seed, "bot_steps": summary["bot_steps"],
                **{f"stage {k}: {name}": s for k, (name, s) in
                   enumerate(zip(STAGES, summary["parts"], strict=True))},
                "bot-action log-likelihood": float(loglik),
            })  # fmt: skip
    table = pd.DataFrame(rows)
    args.out.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out / "budget.csv", index=False)
    means = table.drop(columns="seed").groupby("clone_episodes").mean().reset_index()
    atomic_write_text(args.out / "budget.md", means.to_markdown(index=False, floatfmt=".2f") + "\n")
    print(means.to_markdown(index=False, floatfmt=".2f"))


if __name__ == "__main__":
    main()

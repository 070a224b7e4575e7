"""The NetHack expert and its clone, level by level (issue 15, part 4): for every seed of
``--seeds`` it builds (or takes from the cache) the clone of ``NetHackConfig``'s defaults (so a
matrix of the same settings reuses it) and reads, on each dungeon level's evaluation episodes
(level 1 from new games; deeper levels from the bot's saves there), the success of the bot and
of the clone at the fine-tuning cells' evaluation points (the same episodes), and how well the
clone predicts the bot's actions on ``--heldout`` bot games it was not cloned from (mean NLL,
and the share of frames where its likeliest action is the bot's: all frames, the frames where
the bot descends, and those where it moves; the number of descents and the clone's mean
probability of descending there). Writes ``OUT/clone.csv`` and ``OUT/clone.md``.

    python analysis/nethack_clone.py [--seeds 0] [--games 20] [--epochs 10] [--episodes 10]
                                     [--heldout 5] [--out nethack-clone]

(``--games``, ``--epochs``: the cloning budget, ``clone_games`` and ``clone_epochs``;
``--episodes``: a level's evaluation episodes, ``eval_episodes``.)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from forgetting_bench.agents.families import PPO_FAMILY
from forgetting_bench.seeding import derive_seed
from forgetting_bench.storage import atomic_write_text
from forgetting_bench.testbeds import discrete
from forgetting_bench.testbeds.nethack.bot import DOWN, MOVES, DescendingBot
from forgetting_bench.testbeds.nethack.env import ACTIONS
from forgetting_bench.testbeds.nethack.run import NetHackConfig, level_games


def bot_success(config: NetHackConfig, seed: int) -> list[float]:
    """The bot's success on each level's evaluation episodes of ``seed`` (its own random
    choices drawn from the episode's index)."""
    env = config.make_env(probe=True)
    first = discrete.seeded_starts(env, seed, "nethack/level1", config.eval_episodes)
    restored = [((env, env.reset(options={"game": g})[0]) for g in games)
                for games in level_games(config, seed)]  # fmt: skip
    rates = []
    for episodes in (first, *restored):
        solved = played = 0
        for i, (episode_env, _) in enumerate(episodes):
            bot, done, info = DescendingBot(i), False, {}
            while not done:
                _, _, terminated, truncated, info = episode_env.step(bot.act(episode_env.raw))
                done = terminated or truncated
            solved, played = solved + bool(info["success"]), played + 1
        rates.append(solved / played)
    return rates


def heldout_fit(config: NetHackConfig, clone, seed: int, games: int) -> dict[str, float]:
    """How the clone predicts the bot on ``games`` new bot games of ``seed`` (module docstring):
    the frames are the observations the bot acted at, as cloning reads them."""
    env, observations, actions = config.make_env(), [], []
    for i in range(games):
        game = derive_seed(seed, "nethack/heldout-game", i)
        obs, _ = env.reset(seed=game)
        bot = DescendingBot(derive_seed(game, "nethack/bot"))
        for _ in range(config.max_steps):
            action = bot.act(env.raw)
            observations.append(obs)
            actions.append(action)
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    env.close()
    target = torch.as_tensor(actions)
    with torch.no_grad():
        distribution = clone.policy.get_distribution(torch.as_tensor(np.stack(observations)))
        nll = -distribution.log_prob(target)
        hit = distribution.distribution.probs.argmax(dim=1) == target
    moves = torch.isin(target, torch.as_tensor([ACTIONS.index(ord(k)) for k in MOVES.values()]))
    descend = target == DOWN
    return {"heldout_frames": len(target), "heldout_nll": float(nll.mean()),
            "accuracy": float(hit.float().mean()),
            "accuracy_descend": float(hit[descend].float().mean()),
            "accuracy_move": float(hit[moves].float().mean()),
            "heldout_descents": int(descend.sum()),
            "p_descend": float(distribution.distribution.probs[descend, DOWN].mean())}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--games", type=int, default=NetHackConfig.clone_games)
    parser.add_argument("--epochs", type=int, default=NetHackConfig.clone_epochs)
    parser.add_argument("--episodes", type=int, default=NetHackConfig.eval_episodes)
    parser.add_argument("--heldout", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path("nethack-clone"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = NetHackConfig(
        clone_games=args.games, clone_epochs=args.epochs, eval_episodes=args.episodes
    )
    rows = []
    for seed in map(int, args.seeds.split(",")):
        evaluation = derive_seed(seed, "nethack/evaluation")  # the cells' evaluation episodes
        artefact = config.pretrain(seed)
        summary = json.loads((artefact / "summary.json").read_text())
        clone = PPO_FAMILY.load(artefact / "model.zip", config.training_env())
        fit = heldout_fit(config, clone, seed, args.heldout)
        for who, rates in (("bot", bot_success(config, evaluation)),
                           ("clone", config.part_success(clone, evaluation))):  # fmt: skip
            rows.append({"seed": seed, "games": args.games, "epochs": args.epochs,
                         "episodes": args.episodes, "player": who,
                         **dict(zip(config.parts, rates, strict=True)),
                         "bc_loss": summary["bc_loss"] if who == "clone" else None,
                         "frames": summary["expert_frames"],
                         **(fit if who == "clone" else {})})  # fmt: skip
    table = pd.DataFrame(rows)
    args.out.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out / "clone.csv", index=False)
    atomic_write_text(args.out / "clone.md", table.to_markdown(index=False, floatfmt=".3g") + "\n")
    print(table.to_markdown(index=False, floatfmt=".3g"))


if __name__ == "__main__":
    main()

"""BC pre-training from the scripted experts: per-stage success on a sequence's pre-trained stages.

Collects ``--episodes`` noisy-expert episodes of the pre-trained stages (clean labels), clones
them into the CW multi-head actor, and evaluates each stage on its own (deterministic policy),
with the seeds ``forgetting_bench.testbeds.robotic.pretrained`` derives for the same config.

    python analysis/bc_pretraining.py [--sequence main] [--episodes 100] [--eval-episodes 20]
"""

from __future__ import annotations

import argparse
import time

import torch
from stable_baselines3 import SAC

from forgetting_bench.agents.networks import CWSACPolicy
from forgetting_bench.testbeds.robotic.env import make_robotic_sequence
from forgetting_bench.testbeds.robotic.pretrained import PretrainConfig
from forgetting_bench.testbeds.robotic.pretraining import (
    behavioural_cloning,
    collect_expert_data,
    stage_success,
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequence", default="main")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--noise", type=float, default=0.1)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = PretrainConfig(
        sequence=args.sequence, expert_episodes=args.episodes, expert_noise=args.noise,
        eval_episodes=args.eval_episodes, seed=args.seed,
    )  # fmt: skip
    env = make_robotic_sequence(args.sequence, stages="pretrained")
    start = time.perf_counter()
    data = collect_expert_data(
        env,
        config.seeds("pretrain/expert-episodes", args.episodes),
        args.noise,
        noise_seed=config.seeds("pretrain/expert-noise", 1)[0],
    )
    collected = time.perf_counter()
    model = SAC(
        CWSACPolicy, env, seed=args.seed, device="cpu",
        policy_kwargs=dict(one_hot_start=env.one_hot_slice.start, n_heads=env.one_hot_size),
    )  # fmt: skip
    losses = behavioural_cloning(
        model.actor,
        data.observations,
        data.expert_actions,
        seed=config.seeds("pretrain/bc-batches", 1)[0],
    )
    cloned = time.perf_counter()
    rates = stage_success(model.actor, env, config.seeds("pretrain/evaluation", args.eval_episodes))
    done = time.perf_counter()
    print(
        f"{args.sequence}: {len(data)} transitions from {args.episodes} episodes "
        f"(noisy expert solved {data.episode_success.mean():.0%}), {collected - start:.0f} s"
    )
    print(f"BC: {len(losses)} epochs, final loss {losses[-1]:.4f}, {cloned - collected:.0f} s")
    for stage, rate in zip(env.stage_names, rates, strict=True):
        print(f"  {stage:24s} {rate:.0%} of {args.eval_episodes} episodes")
    print(f"total {done - start:.0f} s")


if __name__ == "__main__":
    main()

"""Speed-up of the vectorised AppleRetrieval REINFORCE over a plain per-step loop.

Times N seeds of one small config, pre-training plus fine-tuning:

(a) ``train_apple``: all seeds and the episodes of an update simulated together with
    ``apple_step``, one batched loss and optimizer step per update;
(b) a baseline written plainly below: for each seed, for each episode, step
    ``AppleRetrievalEnv`` one action at a time, then the same REINFORCE update on that seed.

The baseline draws its actions from the same per-seed random streams as (a), so both end at the
same (w, b) up to rounding; the script checks that, so the comparison is of equal work.

    python benchmarks/apple_reinforce.py [--seeds 16] [--repeats 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from scipy.special import expit

from forgetting_bench.testbeds.apple.env import AppleRetrievalEnv
from forgetting_bench.testbeds.apple.reinforce import AppleConfig, seed_streams, train_apple

# c = 0.5 is exact in float32, so the env's observations give the baseline the same logits as
# the float64 vectorised code, hence the same actions.
CONFIG = AppleConfig(
    M=10, c=0.5, pretrain_episodes=100, finetune_episodes=300, eval_every=300, update_every=10
)


def baseline_run(config: AppleConfig, seed: int) -> tuple[float, float]:
    """One seed, episode by episode and step by step through the gymnasium env; final (w, b)."""
    streams = seed_streams(seed)
    params = torch.tensor(streams.init.uniform(-1.0, 1.0, size=2), requires_grad=True)
    phases = [(2, streams.pretrain, config.pretrain_episodes)]
    phases.append((1, streams.finetune, config.finetune_episodes))
    for start_phase, rng, episodes in phases:
        env = AppleRetrievalEnv(config.M, config.c, config.max_steps, start_phase)
        optimizer = torch.optim.SGD([params], lr=config.lr)
        for _ in range(episodes // config.update_every):
            uniforms = rng.random((config.update_every, config.max_steps))
            w, b = params.detach().tolist()
            observations, actions, returns = [], [], []
            for e in range(config.update_every):
                obs, _ = env.reset()
                rewards = []
                for t in range(config.max_steps):
                    o = float(obs[0])
                    action = int(uniforms[e, t] < expit(w * o + b))
                    observations.append(o)
                    actions.append(action)
                    obs, reward, terminated, truncated, _ = env.step(action)
                    rewards.append(reward)
                    if terminated or truncated:
                        break
                g, episode_returns = 0.0, []
                for reward in reversed(rewards):
                    g = reward + config.gamma * g
                    episode_returns.append(g)
                returns.extend(reversed(episode_returns))
            o_t = torch.tensor(observations, dtype=torch.float64)
            a_t = torch.tensor(actions, dtype=torch.float64)
            logits = params[0] * o_t + params[1]
            log_prob = a_t * torch.nn.functional.logsigmoid(logits) + (
                1 - a_t
            ) * torch.nn.functional.logsigmoid(-logits)
            loss = -(torch.tensor(returns, dtype=torch.float64) * log_prob).sum()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    w, b = params.detach().tolist()
    return w, b


def best_time(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return min(times), out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=16, help="number of seeds (0..N-1)")
    parser.add_argument(
        "--repeats", type=int, default=3, help="timings of (a), best kept; (b) runs once"
    )
    args = parser.parse_args()
    seeds = list(range(args.seeds))
    torch.set_num_threads(1)  # both variants are latency-bound; threads only add noise

    vectorised_s, frame = best_time(lambda: train_apple(CONFIG, seeds), args.repeats)
    baseline_s, finals = best_time(lambda: [baseline_run(CONFIG, s) for s in seeds], 1)
    last = frame.groupby("seed").last()
    gap = np.abs(last[["w", "b"]].to_numpy() - np.array(finals)).max()

    episodes = CONFIG.pretrain_episodes + CONFIG.finetune_episodes
    print(
        f"config: M={CONFIG.M} c={CONFIG.c} {episodes} episodes per seed "
        f"(update_every={CONFIG.update_every}), {len(seeds)} seeds, torch threads=1"
    )
    print(f"(a) vectorised over seeds x episodes : {vectorised_s:8.3f} s")
    print(f"(b) per-seed, per-step env loop      : {baseline_s:8.3f} s")
    print(f"speed-up (b)/(a)                     : {baseline_s / vectorised_s:8.1f}x")
    print(f"max |final (w, b) difference|        : {gap:.2e}  (same random streams)")


if __name__ == "__main__":
    main()

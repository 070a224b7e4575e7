"""What pinning the numeric code paths costs (:mod:`forgetting_bench.numerics`): SAC gradient
steps per second of the CW network against the unpinned baseline.

The variables act when torch and numpy load, so each configuration trains in a process of its
own, started from an environment without any of them plus the configuration's: ``unpinned``
(each library's own choice for this CPU), ``pinned`` (the project's :data:`PINNED`), ``pinned,
ATen default`` (the same with ATen's scalar ``default`` kernels, the one family every x86 CPU
runs) and each variable that costs alone. A process fixes its libraries' choices before it
imports ``forgetting_bench`` (whose import would pin what is still unset) and reports what they
took. It times blocks of gradient steps of SB3's SAC with the CW policy on a replay buffer of
random transitions of a RoboticSequence-shaped env (no env steps), one torch thread, CPU time;
a round runs every configuration once, in a rotating order, and the figures are medians over
rounds of each process's median block, the ratios taken within a round.

    python benchmarks/pinned_numerics.py [--rounds 5] [--blocks 5] [--steps 100]
        [--width 128] [--depth 4] [--batch 128]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

# No forgetting_bench at the top: its import pins what is unset, and a configuration's process
# must fix its libraries' choices first.
OBS_DIM, N_STAGES = 39 + 1 + 4, 4  # a RoboticSequence observation: stage, t/T, one-hot


def child(args: argparse.Namespace) -> None:
    """Time SAC's gradient steps in this process; print one JSON line."""
    import time

    import numpy as np
    import torch

    torch.set_num_threads(1)
    torch.backends.cpu.get_cpu_capability()  # fix ATen's and oneMKL's choice, from this
    torch.ones(8, 8) @ torch.ones(8, 8)  # environment, before forgetting_bench could pin

    import gymnasium as gym
    from stable_baselines3 import SAC
    from stable_baselines3.common.logger import configure

    from forgetting_bench.agents.networks import CWSACPolicy
    from forgetting_bench.numerics import in_force

    class Shaped(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float64)
        action_space = gym.spaces.Box(-1, 1, (4,), np.float32)

    kwargs = dict(one_hot_start=OBS_DIM - N_STAGES, n_heads=N_STAGES, width=args.width,
                  depth=args.depth)  # fmt: skip
    model = SAC(CWSACPolicy, Shaped(), policy_kwargs=kwargs, batch_size=args.batch, seed=0,
                device="cpu")  # fmt: skip
    model.set_logger(configure(None, []))
    rng, n = np.random.default_rng(0), 20_000
    obs = rng.normal(size=(n, OBS_DIM)).astype(np.float32)
    obs[:, -N_STAGES:] = np.eye(N_STAGES)[rng.integers(0, N_STAGES, n)]
    buffer = model.replay_buffer
    buffer.observations[:n, 0], buffer.next_observations[:n, 0] = obs, np.roll(obs, -1, 0)
    buffer.actions[:n, 0], buffer.rewards[:n, 0] = rng.uniform(-1, 1, (n, 4)), rng.normal(size=n)
    buffer.pos = n
    model.train(10, args.batch)  # warm-up
    rates = []
    for _ in range(args.blocks):
        start = time.process_time()
        model.train(args.steps, args.batch)
        rates.append(args.steps / (time.process_time() - start))
    took = in_force()
    print(json.dumps({"steps_per_s": statistics.median(rates), **{k: took[k] for k in
                      ("torch_cpu_capability", "mkl_cbwr", "numpy_targets")}}))  # fmt: skip


def configs() -> dict[str, dict[str, str]]:
    """Each configuration's variables (added to an environment without any of :data:`PINNED`)."""
    from forgetting_bench.numerics import PINNED

    return {
        "unpinned": {},
        "pinned": dict(PINNED),
        "pinned, ATen default": {**PINNED, "ATEN_CPU_CAPABILITY": "default"},
        "ATEN_CPU_CAPABILITY=avx2 alone": {"ATEN_CPU_CAPABILITY": "avx2"},
        "ATEN_CPU_CAPABILITY=default alone": {"ATEN_CPU_CAPABILITY": "default"},
        "MKL_CBWR=COMPATIBLE alone": {"MKL_CBWR": "COMPATIBLE"},
    }


def run(config: dict[str, str], args: argparse.Namespace) -> dict:
    from forgetting_bench.numerics import PINNED

    env = {k: v for k, v in os.environ.items() if k not in PINNED} | config
    argv = [sys.executable, __file__, "--child", *(f"--{k}={getattr(args, k)}" for k in
            ("blocks", "steps", "width", "depth", "batch"))]  # fmt: skip
    done = subprocess.run(argv, env=env, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--blocks", type=int, default=5, help="timed blocks per process")
    parser.add_argument("--steps", type=int, default=100, help="gradient steps per block")
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--depth", type=int, default=4)
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return
    every = configs()
    names = list(every)
    rates: dict[str, list[float]] = {name: [] for name in names}
    ratios: dict[str, list[float]] = {name: [] for name in names}
    took: dict[str, dict] = {}
    for r in range(args.rounds):
        order = names[r % len(names) :] + names[: r % len(names)]
        this_round = {}
        for name in order:
            this_round[name] = run(every[name], args)
            took[name] = {k: v for k, v in this_round[name].items() if k != "steps_per_s"}
        for name in names:
            rates[name].append(this_round[name]["steps_per_s"])
            ratios[name].append(
                this_round[name]["steps_per_s"] / this_round["unpinned"]["steps_per_s"]
            )
    print(f"SAC gradient steps of the CW network {args.depth} x {args.width}, batch {args.batch}, "
          f"1 torch thread; {args.rounds} rounds of {args.blocks} blocks of {args.steps} "
          "steps")  # fmt: skip
    for name in names:
        t = took[name]
        print(f"{name:34s} {statistics.median(rates[name]):7.1f} steps/s  ratio to unpinned "
              f"{statistics.median(ratios[name]):5.3f} [{min(ratios[name]):.3f}, "
              f"{max(ratios[name]):.3f}]   torch {t['torch_cpu_capability']}, MKL "
              f"{t['mkl_cbwr']}, numpy {' '.join(t['numpy_targets'] or ['?'])}")  # fmt: skip


if __name__ == "__main__":
    main()

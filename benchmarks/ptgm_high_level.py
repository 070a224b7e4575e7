"""PTGM's high-level env: what the frozen low-level policy costs per environment step.

A PTGM cell steps the sequence's stitched env through ``ClusterGoalEnv``: every environment
step is one forward pass of the goal-conditioned low-level policy (PTGM's 2 × 256 MLP, one
observation at a time) and one stitched-env step. Three ways of taking the same environment
steps on the first stage of the sequence, each reset every ``T = 200`` steps:

- ``stitched, random actions``: the stitched env alone, uniformly random actions (the cost an
  SAC cell's environment steps have before its policy and updates);
- ``high level (k low-level steps per action)``: ``ClusterGoalEnv`` with an untrained low-level
  policy of PTGM's size (its cost does not depend on its weights) and 50 random goals, one
  high-level action per ``k`` environment steps;
- ``low-level policy alone``: the policy's forward passes on the same observations.

Short blocks alternate between them and are timed in process CPU time (load from other
processes and drifts of the machine hit all alike); medians are reported, with the ratio of the
high level's environment steps per second to the stitched env's.

    python benchmarks/ptgm_high_level.py [--sequence drawer-close-push-wall] [--blocks 20]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from forgetting_bench.ptgm.high_level import ClusterGoalEnv
from forgetting_bench.ptgm.low_level import GoalConditionedPolicy
from forgetting_bench.testbeds.robotic.env import make_robotic_sequence

T = 200


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequence", default="drawer-close-push-wall")
    parser.add_argument("--blocks", type=int, default=20, help="blocks of T steps per variant")
    parser.add_argument("--k", type=int, default=20, help="low-level steps per high-level action")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)

    stitched = make_robotic_sequence(args.sequence)
    obs_dim, act_dim = stitched.observation_space.shape[0], stitched.action_space.shape[0]
    goal_dim = 3 * 3 + len(stitched.stages)  # hand, two objects, the stage one-hot
    policy = GoalConditionedPolicy(obs_dim, goal_dim, act_dim).eval()
    goals = rng.normal(size=(50, goal_dim)).astype(np.float32)
    high = ClusterGoalEnv(make_robotic_sequence(args.sequence), policy, goals, k=args.k)
    actions = rng.uniform(-1, 1, (T, act_dim)).astype(np.float32)
    observations = np.stack([stitched.reset(seed=0)[0]] * T)

    def random_actions() -> int:
        stitched.reset(seed=0, options={"start_stage": 0, "end_stage": 1})
        for action in actions:
            stitched.step(action)
        return T

    def high_level() -> int:
        high.reset(seed=0, options={"start_stage": 0, "end_stage": 1})
        taken = 0
        while taken < T:
            *_, terminated, truncated, info = high.step(int(rng.integers(len(goals))))
            taken += info["low_level_steps"]
            if terminated or truncated:
                high.reset(seed=0, options={"start_stage": 0, "end_stage": 1})
        return taken

    def policy_alone() -> int:
        for obs in observations:
            policy.act(obs, goals[0])
        return T

    variants = {
        "stitched, random actions": random_actions,
        f"high level (k = {args.k})": high_level,
        "low-level policy alone": policy_alone,
    }
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(args.blocks):
        for name, run in variants.items():
            start = time.process_time()
            steps = run()
            times[name].append((time.process_time() - start) / steps)
    medians = {name: statistics.median(t) for name, t in times.items()}
    for name, seconds in medians.items():
        print(f"{name:28s} {1 / seconds:8.0f} steps/s  ({seconds * 1e6:6.0f} µs/step)")
    base, ours = medians["stitched, random actions"], medians[f"high level (k = {args.k})"]
    print(f"high level / stitched env, environment steps per second: {base / ours:.2f}")


if __name__ == "__main__":
    main()

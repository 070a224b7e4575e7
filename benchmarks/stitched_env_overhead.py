"""Stitching overhead: steps per second of a RoboticSequence against the raw Meta-World env.

Three envs step the first stage of the sequence with the same uniformly random actions (which do
not solve it), each reset every ``T = 200`` steps:

- ``stitched``: the RoboticSequence (``make_robotic_sequence``), FPC's defaults;
- ``raw (inside)``: the very Meta-World env the stitched env steps, called directly — the ratio
  to it is the cost of stitching alone (the target: >= 0.95);
- ``raw (Meta-World)``: Meta-World's own goal-observable env of the task, for reference (fixed
  positions, built as a Meta-World user would).

Short blocks alternate between the envs and are timed in process CPU time, so that load from
other processes and drifts of the machine hit all alike; medians are reported. On this machine
the direct ratio still moves by a few percent from run to run, so the stitching cost is also
measured on its own: the same stitched env around a stage that does no work (``NullStage``),
whose time per step is the wrapper's alone; ``raw / (raw + that cost)`` is the ratio it implies.

    python benchmarks/stitched_env_overhead.py [--sequence main] [--blocks 40]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np

from forgetting_bench.testbeds.robotic.env import make_robotic_sequence
from forgetting_bench.testbeds.robotic.sequences import load_sequence
from forgetting_bench.testbeds.stitched import StitchedEnv

T = 200


class NullStage(gym.Env):
    """A stage that does no work: a fixed Meta-World-sized observation, never solved."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (39,), np.float64)
    action_space = gym.spaces.Box(-1, 1, (4,), np.float32)
    _obs = np.zeros(39)

    def reset(self, *, seed=None, options=None):
        return self._obs, {}

    def step(self, action):
        return self._obs, 0.0, False, False, {"success": False}


def seconds_per_step(step: Callable, reset: Callable, actions: np.ndarray) -> float:
    reset()
    start = time.process_time()
    for action in actions:
        step(action)
    return (time.process_time() - start) / len(actions)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequence", default="main")
    parser.add_argument("--blocks", type=int, default=40, help="blocks of T - 1 steps per env")
    args = parser.parse_args()
    task = load_sequence(args.sequence).stages[0]

    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    stitched = make_robotic_sequence(args.sequence)
    inside = stitched.stages[0].unwrapped_metaworld
    metaworld_env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-goal-observable"](seed=0)
    null = StitchedEnv([NullStage()] * 4, stitched.options)
    null_stage = NullStage()
    envs = {
        "stitched": (stitched.step, lambda: stitched.reset(seed=0)),
        "stitched null stage": (null.step, lambda: null.reset(seed=0)),
        "null stage alone": (null_stage.step, null_stage.reset),
        "raw (inside)": (inside.step, inside.reset),
        "raw (Meta-World)": (metaworld_env.step, metaworld_env.reset),
    }
    rng = np.random.default_rng(0)
    times: dict[str, list[float]] = {name: [] for name in envs}
    for _ in range(args.blocks):
        # T - 1 steps: the stitched env's time limit is never hit inside a block.
        actions = rng.uniform(-1, 1, size=(T - 1, 4)).astype(np.float32)
        for name, (step, reset) in envs.items():
            times[name].append(seconds_per_step(step, reset, actions))
    median = {name: statistics.median(t) for name, t in times.items()}
    print(f"stage {task} of {args.sequence}: {args.blocks} alternating blocks of {T - 1} steps")
    for name, seconds in median.items():
        print(f"{name:20s}: {1 / seconds:8.0f} steps/s  ({seconds * 1e6:6.1f} us/step)")
    raw = median["raw (inside)"]
    cost = median["stitched null stage"] - median["null stage alone"]
    print(f"stitching cost per step    : {cost * 1e6:.1f} us")
    print(f"stitched / raw (inside)    : {raw / median['stitched']:.3f}  (direct)")
    print(f"raw / (raw + stitching cost): {raw / (raw + cost):.3f}  (from the cost alone)")
    print(f"stitched / raw (Meta-World): {median['raw (Meta-World)'] / median['stitched']:.3f}")


if __name__ == "__main__":
    main()

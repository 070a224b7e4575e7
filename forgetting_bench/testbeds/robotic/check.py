"""``forgetting-bench check SEQUENCE``: gymnasium's env checker and scripted-expert episodes."""

from __future__ import annotations

import re
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from gymnasium.utils.env_checker import check_env

from forgetting_bench.testbeds.robotic.env import SequenceExpert, make_robotic_sequence
from forgetting_bench.testbeds.robotic.sequences import load_sequence
from forgetting_bench.testbeds.stitched import StitchedEnv


@dataclass
class SequenceCheck:
    """What :func:`check_sequence` found."""

    sequence: str
    stages: list[str]
    episodes: int
    sequence_success: float
    """Fraction of whole-sequence expert episodes that solved every stage."""
    mean_stages_solved: float
    stage_success: list[float] = field(default_factory=list)
    """Per stage, the expert's success with the env started at that stage (per-stage evaluation)."""
    steps_per_second: float = 0.0
    """Expert-driven env steps per second over all episodes (the expert's time included)."""
    checker_warnings: list[str] = field(default_factory=list)


def run_episode(
    env: StitchedEnv, policy: Callable[[np.ndarray], np.ndarray], seed: int, **reset_options: int
) -> tuple[dict, int]:
    """Play one episode with ``policy(obs) -> action``; return the last info and the steps."""
    obs, info = env.reset(seed=seed, options=reset_options or None)
    steps, done = 0, False
    while not done:
        obs, _, terminated, truncated, info = env.step(policy(obs))
        steps, done = steps + 1, terminated or truncated
    return info, steps


def check_sequence(
    name: str, episodes: int = 5, seed: int = 0, noise_std: float = 0.0
) -> SequenceCheck:
    """Check ``name``'s stitched env and every stage with gymnasium's checker (raises on a
    failure), then play ``episodes`` scripted-expert episodes of the whole sequence and of each
    stage on its own, seeded ``seed, seed + 1, ...``."""
    sequence = load_sequence(name)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        checked = make_robotic_sequence(sequence)
        check_env(checked, skip_render_check=True)
        for stage in checked.stages:
            check_env(stage, skip_render_check=True)
        checked.close()
    env = make_robotic_sequence(sequence)
    expert = SequenceExpert(env, noise_std=noise_std, seed=seed)
    started, steps = time.perf_counter(), 0
    solved_all, solved = [], []
    for episode in range(episodes):
        info, n = run_episode(env, expert, seed + episode)
        steps += n
        solved_all.append(info["success"])
        solved.append(info["stages_solved"])
    per_stage = []
    for k in range(len(env.stages)):
        wins = 0
        for episode in range(episodes):
            info, n = run_episode(env, expert, seed + episode, start_stage=k, end_stage=k + 1)
            steps += n
            wins += info["success"]
        per_stage.append(wins / episodes)
    elapsed = time.perf_counter() - started
    env.close()
    messages = sorted({re.sub(r"\x1b\[[0-9;]*m", "", str(w.message)) for w in caught})
    return SequenceCheck(
        sequence=name,
        stages=list(sequence.stages),
        episodes=episodes,
        sequence_success=float(np.mean(solved_all)),
        mean_stages_solved=float(np.mean(solved)),
        stage_success=per_stage,
        steps_per_second=steps / elapsed,
        checker_warnings=messages,
    )

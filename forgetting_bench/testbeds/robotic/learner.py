"""What a RoboticSequence run trains, and how it is evaluated whatever the agent.

A run (:func:`~forgetting_bench.testbeds.robotic.run.run_robotic`) drives a :class:`Learner`
through its evaluation points and checkpoints: :class:`~.run.FamilyLearner` fine-tunes π_pre
(or a fresh agent) with an agent family, :class:`~.ptgm.PTGMLearner` trains PTGM's high level
over skills learnt from play data. Both are evaluated on the same episodes
(:func:`evaluation_seeds`) with the same success measures (:func:`success_row`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from pathlib import Path

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm

from forgetting_bench.seeding import derive_seed
from forgetting_bench.testbeds.robotic.check import run_episode


class Learner(ABC):
    """One run's agent: made when the run starts (its pre-trained parts loaded from the cache),
    then started afresh (:meth:`start`) or from a checkpoint (:meth:`resume`)."""

    model: BaseAlgorithm
    """The SB3 agent that learns (set by :meth:`start` or :meth:`resume`); the run logs
    through its logger."""
    probe_observations: np.ndarray
    """``(n, obs_dim)`` the fixed states the probes run on (``arrays.npz``)."""

    @abstractmethod
    def start(self) -> None:
        """Make :attr:`model` as training begins."""

    @abstractmethod
    def resume(self, directory: Path) -> None:
        """Make :attr:`model` from the checkpoint :meth:`save` wrote into ``directory``
        (:class:`~forgetting_bench.errors.CheckpointError` if it does not load)."""

    @abstractmethod
    def open_evaluation(self) -> None:
        """Make the evaluation env (its own: training keeps its episode in the training env)."""

    @abstractmethod
    def learn(self, steps: int, episode_seed: int, first: bool) -> None:
        """``steps`` more environment steps from a new episode seeded ``episode_seed``; the
        first chunk starts training's own step count."""

    @abstractmethod
    def evaluate(self, step: int, known: list[int]) -> tuple[dict, np.ndarray | None]:
        """The metrics row at ``step`` (``known``: the pre-trained stages) and, if the learner
        has them, per-probe-state log-likelihoods ``(2, n)`` (the expert's and π_pre's
        actions)."""

    @abstractmethod
    def save(self, directory: Path) -> None:
        """Write what :meth:`resume` needs into the (existing) checkpoint ``directory``."""

    def summary(self) -> dict:
        """What the run's ``summary.json`` adds about the learner (none by default)."""
        return {}


def evaluation_seeds(seed: int, episodes: int) -> list[int]:
    """The run's evaluation episodes: ``episodes`` stochastic ones, then the deterministic one.
    The same at every evaluation point (one fixed set of layouts per run seed)."""
    return [derive_seed(seed, "evaluation", e) for e in range(episodes + 1)]


def success_row(
    env, policy: Callable[[np.ndarray, bool], np.ndarray], seeds: list[int]
) -> dict[str, float]:
    """Success with ``policy(obs, deterministic)`` on the episodes ``seeds`` (all but the last
    stochastic, the last deterministic: columns ``*_det``), of the whole sequence and of each
    stage on its own (FPC §3.1, modes a and b). ``env`` is a stitched env of the sequence or a
    wrapper of one that passes its reset options and info through (PTGM's high-level env).

    ``success`` is FPC's whole-sequence success, the fraction of the sequence's stages solved
    (Algorithm 2 returns the number of solved environments; Fig. 3's left panel is "how many
    tasks it can solve on average"), ``all_solved`` the fraction of episodes solving every
    stage, ``stage<k>`` the success of stage k played alone.
    """
    row = {}
    for suffix, deterministic, episodes in (("", False, seeds[:-1]), ("_det", True, seeds[-1:])):

        def act(obs: np.ndarray, deterministic: bool = deterministic) -> np.ndarray:
            return policy(obs, deterministic)

        ends = [run_episode(env, act, s)[0] for s in episodes]
        row[f"success{suffix}"] = float(np.mean([info["score"] for info in ends]))
        row[f"all_solved{suffix}"] = float(np.mean([info["success"] for info in ends]))
        for k in range(len(env.unwrapped.stages)):
            alone = [run_episode(env, act, s, start_stage=k, end_stage=k + 1)[0] for s in episodes]
            row[f"stage{k}{suffix}"] = float(np.mean([info["success"] for info in alone]))
    return row

"""REINFORCE with a two-parameter sigmoid policy on AppleRetrieval, and the FPC protocol.

The policy is ``π(right | o) = σ(w·o + b)`` (FPC App. A.1). Its parameters for ``S`` independent
seeds are one torch tensor ``params[seed, (w, b)]`` of shape ``(S, 2)``, trained together: the
seeds' losses are summed and the optimizers (SGD, Adam) act elementwise, so a batched run is
exactly a set of separate runs, only faster. Episodes are simulated with
:func:`~forgetting_bench.testbeds.apple.env.apple_step`, vectorised over seeds and the
episodes of one update.

Protocol (:func:`train_apple`): pre-train on phase 2 only, then fine-tune the same ``(w, b)`` on
the full task, evaluating exactly (:func:`outcome_probabilities`) every ``eval_every`` episodes.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import pandas as pd
import torch
from numpy.typing import NDArray
from scipy.special import expit

from forgetting_bench.config import require, require_choices
from forgetting_bench.metrics.bootstrap import bootstrap_ci
from forgetting_bench.metrics.forgetting import forgetting
from forgetting_bench.runs.result import RunResult
from forgetting_bench.testbeds.apple.env import (
    RIGHT,
    apple_observation,
    apple_step,
    outcome_probabilities,
    start_state,
)


@dataclass(frozen=True)
class AppleConfig:
    """AppleRetrieval with REINFORCE: environment, learner and protocol (FPC App. A.1)."""

    M: int = 30
    """Distance from home to the apple (grid cells, ≥ 1)."""
    c: float = 1.0
    """Observation scale: the observation is -c in phase 1 and +c in phase 2 (> 0)."""
    max_steps: int = 100
    """Steps per episode before truncation (≥ 1)."""
    gamma: float = 0.99
    """Discount factor of the REINFORCE returns, in [0, 1]."""
    lr: float = 0.001
    """Learning rate of the optimizer (> 0)."""
    optimizer: Literal["sgd", "adam"] = "sgd"
    """'sgd' (plain SGD, the default: keeps the w/b interference of the paper's analysis) or
    'adam' (its per-parameter normalisation removes that interference)."""
    update_every: int = 10
    """Episodes per REINFORCE update (one optimizer step each, ≥ 1)."""
    pretrain_episodes: int = 500
    """Pre-training episodes on phase 2 only (≥ 0, a multiple of update_every)."""
    finetune_episodes: int = 2000
    """Fine-tuning episodes on the full task (≥ 0, a multiple of eval_every)."""
    eval_every: int = 50
    """Fine-tuning episodes between exact evaluations (≥ 1, a multiple of update_every)."""

    def __post_init__(self) -> None:
        require(self.M >= 1, f"invalid M={self.M!r}; valid: an integer >= 1")
        require(
            self.c > 0 and math.isfinite(self.c),
            f"invalid c={self.c!r}; valid: a finite number > 0",
        )
        require(self.max_steps >= 1, f"invalid max_steps={self.max_steps!r}; valid: >= 1")
        require(0 <= self.gamma <= 1, f"invalid gamma={self.gamma!r}; valid: 0 <= gamma <= 1")
        require(self.lr > 0, f"invalid lr={self.lr!r}; valid: a number > 0")
        require_choices(self)
        require(self.update_every >= 1, f"invalid update_every={self.update_every!r}; valid: >= 1")
        require(
            self.eval_every >= 1 and self.eval_every % self.update_every == 0,
            f"invalid eval_every={self.eval_every!r}; valid: a positive multiple of "
            f"update_every={self.update_every}",
        )
        require(
            self.pretrain_episodes >= 0 and self.pretrain_episodes % self.update_every == 0,
            f"invalid pretrain_episodes={self.pretrain_episodes!r}; valid: a multiple >= 0 of "
            f"update_every={self.update_every}",
        )
        require(
            self.finetune_episodes >= 0 and self.finetune_episodes % self.eval_every == 0,
            f"invalid finetune_episodes={self.finetune_episodes!r}; valid: a multiple >= 0 of "
            f"eval_every={self.eval_every}",
        )


@dataclass(frozen=True)
class SeedStreams:
    """The independent random streams of one run, split from its seed."""

    init: np.random.Generator
    """Draws the initial (w, b)."""
    pretrain: np.random.Generator
    """Draws the actions of the pre-training episodes."""
    finetune: np.random.Generator
    """Draws the actions of the fine-tuning episodes (the same with and without pre-training, so
    fine-tuned and from-scratch runs of one seed share their random numbers)."""


def seed_streams(seed: int) -> SeedStreams:
    """Split ``seed`` into the run's streams with :class:`numpy.random.SeedSequence`."""
    init, pretrain, finetune = np.random.SeedSequence(seed).spawn(3)
    return SeedStreams(*(np.random.default_rng(s) for s in (init, pretrain, finetune)))


def init_params(rngs: Sequence[np.random.Generator]) -> torch.Tensor:
    """Initial parameters ``(S, 2)`` (columns w, b), one row per generator.

    Like ``torch.nn.Linear(1, 1)``: with one input, both weight and bias are ``U(-1, 1)``.
    Float64, so that batched and separate runs agree to the last bit in practice.
    """
    rows = np.stack([rng.uniform(-1.0, 1.0, size=2) for rng in rngs])
    return torch.tensor(rows, dtype=torch.float64, requires_grad=True)


@dataclass(frozen=True)
class EpisodeBatch:
    """Episodes of ``S`` seeds × ``E`` episodes, padded to ``T = max_steps`` steps."""

    observations: NDArray[np.float64]
    """``(S, E, T)``: the observation before each step (±c; 0 after the episode's end)."""
    actions: NDArray[np.int64]
    """``(S, E, T)``: 0 = left, 1 = right (0 after the episode's end)."""
    rewards: NDArray[np.float64]
    """``(S, E, T)``: reward of each step; 0 after the episode's end."""
    alive: NDArray[np.bool_]
    """``(S, E, T)``: whether the step was taken (the episode had not ended)."""
    success: NDArray[np.bool_]
    """``(S, E)``: whether the episode reached home in phase 2."""


def collect_episodes(
    params: NDArray[np.float64],
    rngs: Sequence[np.random.Generator],
    n_episodes: int,
    M: int,
    c: float,
    max_steps: int,
    start_phase: Literal[1, 2],
) -> EpisodeBatch:
    """Simulate ``n_episodes`` per seed with the policies ``params[seed] = (w, b)``.

    Each seed draws its ``(n_episodes, max_steps)`` uniforms from its own generator in one call,
    so its episodes do not depend on which other seeds are simulated with it. Action ``right``
    is taken at step ``t`` when ``u[e, t] < π(right | o_t)``.
    """
    S = len(rngs)
    uniforms = np.stack([rng.random((n_episodes, max_steps)) for rng in rngs])
    w, b = params[:, 0, None], params[:, 1, None]
    x0, phase0 = start_state(start_phase, M)
    x = np.full((S, n_episodes), x0)
    phase = np.full((S, n_episodes), phase0)
    alive = np.ones((S, n_episodes), dtype=bool)
    success = np.zeros((S, n_episodes), dtype=bool)
    shape = (S, n_episodes, max_steps)
    obs, acts = np.zeros(shape), np.zeros(shape, dtype=np.int64)
    rews, alives = np.zeros(shape), np.zeros(shape, dtype=bool)
    steps = 0
    while steps < max_steps and alive.any():  # stop early once every episode has ended
        o = apple_observation(phase, c)
        a = (uniforms[..., steps] < expit(w * o + b)).astype(np.int64)
        nx, nphase, r, done = apple_step(x, phase, a, M)
        # Steps after an episode's end are zeroed, so a seed's batch is the same whichever
        # seeds run with it (which decides how long the loop runs).
        obs[..., steps], acts[..., steps] = np.where(alive, o, 0.0), np.where(alive, a, 0)
        rews[..., steps], alives[..., steps] = np.where(alive, r, 0.0), alive
        success |= alive & done
        x, phase = np.where(alive, nx, x), np.where(alive, nphase, phase)
        alive &= ~done
        steps += 1
    # The arrays keep all max_steps columns even when every episode ended earlier: the loss's
    # reductions then have the same shape whichever seeds run together, so a batched run
    # matches separate runs bit for bit.
    return EpisodeBatch(obs, acts, rews, alives, success)


def discounted_returns(rewards: NDArray[np.float64], gamma: float) -> NDArray[np.float64]:
    """``G_t = Σ_{k ≥ t} γ^(k-t) r_k`` along the last axis (time) of ``rewards``."""
    returns = np.zeros_like(rewards)
    running = np.zeros(rewards.shape[:-1])
    # A backward loop rather than a matmul with a discount matrix: elementwise, so its rounding
    # does not depend on the batch shape.
    for t in range(rewards.shape[-1] - 1, -1, -1):
        running = rewards[..., t] + gamma * running
        returns[..., t] = running
    return returns


def reinforce_loss(params: torch.Tensor, batch: EpisodeBatch, gamma: float) -> torch.Tensor:
    """REINFORCE loss ``-Σ_seeds Σ_episodes Σ_t G_t · log π(a_t | o_t)`` (a sum, not a mean).

    ``params`` is ``(S, 2)``; the gradient of row ``s`` depends on seed ``s``'s episodes only.
    """
    returns = torch.from_numpy(discounted_returns(batch.rewards, gamma) * batch.alive)
    obs = torch.from_numpy(batch.observations)
    logits = params[:, 0, None, None] * obs + params[:, 1, None, None]
    right = torch.from_numpy(batch.actions == RIGHT)
    log_prob = torch.where(
        right, torch.nn.functional.logsigmoid(logits), torch.nn.functional.logsigmoid(-logits)
    )
    return -(returns * log_prob).sum()


def _optimizer(params: torch.Tensor, config: AppleConfig) -> torch.optim.Optimizer:
    if config.optimizer == "adam":
        return torch.optim.Adam([params], lr=config.lr)
    return torch.optim.SGD([params], lr=config.lr)


def _update(
    params: torch.Tensor,
    optimizer: torch.optim.Optimizer,
    rngs: Sequence[np.random.Generator],
    config: AppleConfig,
    start_phase: Literal[1, 2],
) -> None:
    """Collect ``update_every`` episodes per seed and take one optimizer step."""
    batch = collect_episodes(
        params.detach().numpy(),
        rngs,
        config.update_every,
        config.M,
        config.c,
        config.max_steps,
        start_phase,
    )
    optimizer.zero_grad()
    reinforce_loss(params, batch, config.gamma).backward()
    optimizer.step()


def _evaluate(params: torch.Tensor, config: AppleConfig) -> dict[str, NDArray[np.float64]]:
    w, b = params.detach().numpy().T.copy()
    row = outcome_probabilities(w, b, config.M, config.c, config.max_steps)
    with np.errstate(divide="ignore", invalid="ignore"):
        bias_ratio = np.abs(b) / np.abs(w)
    return {**row, "w": w, "b": b, "bias_ratio": bias_ratio}


METRIC_COLUMNS = ("phase2_success", "full_success", "reach_phase2", "w", "b", "bias_ratio")
"""The metric columns of :func:`train_apple`, after ``seed`` and ``step``."""


def train_apple(config: AppleConfig, seeds: Sequence[int], pretrain: bool = True) -> pd.DataFrame:
    """Pre-train on phase 2 only, then fine-tune on the full task; all seeds in one batch.

    Args:
        config: the setting.
        seeds: one run per seed; each run's numbers do not depend on the other seeds.
        pretrain: False skips pre-training (the from-scratch baseline); the initial parameters
            and the fine-tuning random numbers are the same as with pre-training.

    Returns:
        A tidy frame, one row per (seed, evaluation point) of fine-tuning: ``seed``, ``step``
        (fine-tuning episodes so far; 0 = right after pre-training), the exact probabilities
        ``phase2_success`` (the forgetting probe), ``full_success``, ``reach_phase2``, the
        parameters ``w``, ``b`` and ``bias_ratio = |b| / |w|`` (inf when w = 0).
    """
    require(len(seeds) > 0, "no seeds given; valid: one or more integers")
    streams = [seed_streams(s) for s in seeds]
    params = init_params([s.init for s in streams])
    if pretrain:
        # A fresh optimizer per phase: Adam's moments from phase 2 would otherwise carry over.
        optimizer = _optimizer(params, config)
        for _ in range(config.pretrain_episodes // config.update_every):
            _update(params, optimizer, [s.pretrain for s in streams], config, start_phase=2)

    frames = []
    optimizer = _optimizer(params, config)
    updates_per_eval = config.eval_every // config.update_every
    for k in range(config.finetune_episodes // config.eval_every + 1):
        if k > 0:
            for _ in range(updates_per_eval):
                _update(params, optimizer, [s.finetune for s in streams], config, start_phase=1)
        frame = pd.DataFrame(_evaluate(params, config), columns=list(METRIC_COLUMNS))
        frame.insert(0, "step", k * config.eval_every)
        frame.insert(0, "seed", list(seeds))
        frames.append(frame)
    return pd.concat(frames).sort_values(["seed", "step"], kind="stable").reset_index(drop=True)


def run_summary(metrics: pd.DataFrame) -> dict[str, float]:
    """Headline numbers of one run's fine-tuning curve (``metrics``: one seed of
    :func:`train_apple`, ``step`` first).

    Keys: ``phase2_pretrained`` (phase-2 success at step 0, right after pre-training);
    ``phase2_final``, ``full_final``, ``reach_phase2_final`` (at the last step); ``full_mean``
    (full-task success averaged over the evaluation points); the :func:`forgetting` summary of
    the phase-2 curve, ``phase2_reference``, ``phase2_max_drop``, ``phase2_drop_area`` and
    ``phase2_steps_until_recovery`` (fine-tuning episodes; inf if it never recovers); and
    ``w_final``, ``b_final``, ``bias_ratio_final``.
    """
    first, final = metrics.iloc[0], metrics.iloc[-1]
    drop = forgetting(metrics["step"], metrics["phase2_success"]).as_dict()
    return {
        "phase2_pretrained": float(first["phase2_success"]),
        "phase2_final": float(final["phase2_success"]),
        "full_final": float(final["full_success"]),
        "reach_phase2_final": float(final["reach_phase2"]),
        "full_mean": float(metrics["full_success"].mean()),
        **{f"phase2_{k}": float(v) for k, v in drop.items()},
        "w_final": float(final["w"]),
        "b_final": float(final["b"]),
        "bias_ratio_final": float(final["bias_ratio"]),
    }


def run_apple(config: AppleConfig, seed: int, pretrain: bool = True) -> RunResult:
    """One run of :func:`train_apple`: its curve (``step`` first) and :func:`run_summary`."""
    metrics = train_apple(config, [seed], pretrain).drop(columns="seed")
    return RunResult(metrics=metrics, summary=run_summary(metrics))


def summarise_seeds(
    config: AppleConfig, seeds: Iterable[int], pretrain: bool = True
) -> dict[str, Any]:
    """Run all ``seeds`` in one batch and summarise them (what ``forgetting-bench apple`` prints).

    Returns a JSON-ready dict: ``seeds``; ``per_seed``, the :func:`run_summary` of each seed
    (with its ``seed``); ``mean`` and ``ci90``, per summary key the mean over seeds and its 90%
    percentile-bootstrap interval ``[low, high]`` (NaN with one seed, and possibly where a
    value is inf).
    """
    seeds = list(seeds)
    curves = train_apple(config, seeds, pretrain)
    per_seed = [
        {"seed": seed, **run_summary(curve.drop(columns="seed"))}
        for seed, curve in curves.groupby("seed", sort=False)
    ]
    keys = [k for k in per_seed[0] if k != "seed"] if per_seed else []
    mean, ci90 = {}, {}
    for key in keys:
        # steps_until_recovery is inf for a seed that never recovers: the mean is then inf and
        # the interval may be NaN, which is the honest answer, so numpy's warning is silenced.
        with np.errstate(invalid="ignore"):
            interval = bootstrap_ci([row[key] for row in per_seed], confidence=0.9)
        mean[key] = float(interval.estimate)
        ci90[key] = [float(interval.low), float(interval.high)]
    return {"seeds": seeds, "per_seed": per_seed, "mean": mean, "ci90": ci90}

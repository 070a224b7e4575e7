"""One RoboticSequence fine-tuning run (FPC §3): a matrix cell of testbed ``robotic``.

The pre-trained agent comes from the artefact cache (:mod:`forgetting_bench.agents.pretrained`,
under ``$FORGETTING_BENCH_CACHE`` or ``~/.cache/forgetting-bench``), so every cell of a matrix
that needs the same pre-training shares one. The method decides what fine-tuning adds:

==========  ========================================================================
finetune    the pre-trained agent, no regulariser (FT)
scratch     a fresh agent (the forward-transfer baseline)
l2 / ewc    L2 / EWC on the actor's shared trunk (λ: ``coef`` or FPC's 2 / 100)
bc          behavioural cloning of π_pre on stored pre-training states (λ 1)
em          episodic memory: pre-training transitions in a protected part of the buffer
kl          kickstarting: KL(π_pre ‖ π_θ) on the online batch (λ 0.5)
==========  ========================================================================

Every ``eval_every`` steps the run records, per evaluation point (``metrics.csv``): the whole
sequence's success (``success``, all stages solved; ``score``, fraction of stages solved), each
stage's success evaluated on its own (``stage<k>``), and the probes on the pre-training states:
``expert_loglik`` (mean log π_θ of the scripted expert's actions), ``prior_loglik`` (of π_pre's
own actions: the scripted experts' actions often sit at ±1, where a tanh-Gaussian has almost no
density, so ``expert_loglik`` is dominated by a few saturated actions), ``kl_prior``
(KL(π_pre ‖ π_θ)) and ``cka/actor.<layer>``, ``cka/critic.<layer>`` (linear CKA of every linear
layer of actor and critics against the pre-trained networks'). ``arrays.npz`` keeps the probe
states and each one's log-likelihoods at every evaluation point (for FPC Fig. 4's PCA).
"""

from __future__ import annotations

import copy
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd
import torch

from forgetting_bench.agents.buffers import EpisodicMemoryBuffer
from forgetting_bench.agents.checkpoint import load_training_state, save_training_state
from forgetting_bench.agents.finetuning import reset_last_layer
from forgetting_bench.agents.pretrained import PretrainConfig, pretrain
from forgetting_bench.agents.pretraining import Transitions, stage_success
from forgetting_bench.agents.sac import RegularisedSAC
from forgetting_bench.config import require
from forgetting_bench.experiment.checkpoints import Checkpoints, make_logger, truncate_log
from forgetting_bench.experiment.result import RunResult
from forgetting_bench.experiment.rundir import CHECKPOINTS, SB3_LOG, write_progress
from forgetting_bench.metrics.forgetting import forgetting
from forgetting_bench.metrics.probes import cka_per_layer, expert_log_likelihood, kl_from_prior
from forgetting_bench.regularisers import EWC, L2, BehaviouralCloning, KLToPrior
from forgetting_bench.storage import atomic_write_text
from forgetting_bench.testbeds.check import run_episode
from forgetting_bench.testbeds.robotic_sequence import make_robotic_sequence
from forgetting_bench.testbeds.sequences import load_sequence

METHODS = {
    "finetune": "fine-tune the pre-trained agent, no regulariser (FT)",
    "scratch": "a fresh agent (the forward-transfer baseline)",
    "l2": "L2 towards the pre-trained actor's trunk",
    "ewc": "EWC on the actor's trunk (diagonal Fisher of pi_pre)",
    "bc": "behavioural cloning of pi_pre on stored pre-training states",
    "em": "episodic memory: protected pre-training transitions in the replay buffer",
    "kl": "kickstarting: KL(pi_pre || pi) on the online batch",
}


SCRATCH_IGNORES = frozenset({
    "coef", "memory", "reset_last_layer",  # fine-tuning options of the retention methods
    "pretrain", "pretrain_episodes", "pretrain_epochs", "pretrain_sac_steps",  # probes only
    "probe_states",
})  # fmt: skip
"""The parameters that a ``scratch`` run's success does not depend on: a setting that differs
from a scratch run only in these has that run as its forward-transfer reference (pre-training
still chooses the probe states of a scratch run, not what it learns)."""


@dataclass(frozen=True)
class RoboticConfig:
    """A fine-tuning run on a RoboticSequence (SPEC §3.1's SAC; FPC's defaults)."""

    sequence: str = "main"
    """The sequence (``forgetting-bench list sequences``)."""
    steps: int = 100_000
    """Fine-tuning environment steps (FPC: about 2M)."""
    eval_every: int = 10_000
    """Steps between evaluation points."""
    eval_episodes: int = 5
    """Episodes of the whole sequence and of each stage on its own, per evaluation."""
    width: int = 256
    """Width of the CW trunk (pre-training uses the same network)."""
    depth: int = 4
    """Layers of the CW trunk."""
    pretrain: Literal["bc", "sac", "bc+sac"] = "bc"
    """How the pre-trained stages are learnt (see ``agents.pretrained``)."""
    pretrain_episodes: int = 100
    """Noisy-expert episodes for BC pre-training."""
    pretrain_epochs: int = 100
    """BC epochs."""
    pretrain_sac_steps: int = 200_000
    """The most SAC pre-training steps (``sac``, ``bc+sac``)."""
    coef: float = -1.0
    """The regulariser's coefficient; -1 uses FPC's default for the method."""
    memory: int = 10_000
    """BC's stored states, or EM's protected transitions."""
    reset_last_layer: bool = False
    """Re-initialise the actor's output heads before fine-tuning (FPC Fig. 13)."""
    learning_starts: int = 1_000
    """SAC steps of random actions before learning (also after loading the pre-trained agent)."""
    buffer_size: int = 100_000
    """Replay buffer size (transitions)."""
    probe_states: int = 512
    """Pre-training states the probes (log-likelihood, KL, CKA) are computed on."""

    def __post_init__(self) -> None:
        load_sequence(self.sequence)
        for name in ("steps", "eval_every", "eval_episodes", "width", "depth", "pretrain_episodes",
                     "pretrain_epochs", "memory", "buffer_size", "probe_states"):  # fmt: skip
            require(
                getattr(self, name) >= 1, f"invalid {name}={getattr(self, name)!r}; valid: >= 1"
            )
        require(
            self.steps % self.eval_every == 0,
            f"invalid steps={self.steps}; valid: a multiple of eval_every={self.eval_every}",
        )
        require(
            self.coef == -1.0 or self.coef >= 0,
            f"invalid coef={self.coef}; valid: >= 0, or -1 for the default",
        )
        require(
            self.learning_starts >= 0 and self.pretrain_sac_steps >= 0, "step counts must be >= 0"
        )

    def pretrain_config(self, seed: int) -> PretrainConfig:
        return PretrainConfig(
            sequence=self.sequence, method=self.pretrain, width=self.width, depth=self.depth,
            expert_episodes=self.pretrain_episodes, bc_epochs=self.pretrain_epochs,
            sac_steps=self.pretrain_sac_steps, seed=seed,
        )  # fmt: skip


def cache_dir() -> Path:
    """Where pre-trained models are cached: ``$FORGETTING_BENCH_CACHE`` or ``~/.cache/...``."""
    default = Path.home() / ".cache" / "forgetting-bench" / "pretrained"
    return Path(os.environ.get("FORGETTING_BENCH_CACHE", default))


def _regularisers(method: str, config: RoboticConfig) -> list:
    coef = {} if config.coef == -1.0 else {"coef": config.coef}
    return {
        "l2": lambda: [L2(**coef)],
        "ewc": lambda: [EWC(**coef)],
        "bc": lambda: [BehaviouralCloning(**coef, memory_size=config.memory)],
        "kl": lambda: [KLToPrior(**coef)],
    }.get(method, list)()


def run_robotic(
    config: RoboticConfig, seed: int, method: str, work_dir: Path | None = None
) -> RunResult:
    """Fine-tune with ``method`` (one of :data:`METHODS`) and evaluate along the way.

    With ``work_dir`` (the cell's run directory) the run also logs through SB3's logger into
    ``work_dir/sb3/``, reports ``work_dir/progress.json`` and checkpoints into
    ``work_dir/checkpoints/`` at every evaluation point; called again after a kill, it resumes
    from the newest checkpoint. Every training chunk between two evaluation points starts a new
    episode seeded from ``(seed, step)``, so a resumed run equals an uninterrupted one.
    """
    require(
        method in METHODS, f"unknown method {method!r}; known: {', '.join(METHODS)}"
    )  # direct calls
    torch.manual_seed(seed)
    env = make_robotic_sequence(config.sequence)
    artefact = pretrain(config.pretrain_config(seed), cache_dir())
    retained = artefact.transitions()
    # SB3 builds the (EM) replay buffer with these settings while loading.
    pretrained = artefact.load(env, **_sac_settings(config, seed, method))
    prior = copy.deepcopy(pretrained.policy)
    probes = Probes.sample(retained, config.probe_states, seed)
    checkpoints = Checkpoints(work_dir / CHECKPOINTS) if work_dir is not None else None
    latest = checkpoints.latest() if checkpoints is not None else None
    if latest is None:
        model, record, first = _start_finetuning(pretrained, method, config, retained), Record(), 0
        if work_dir is not None:
            shutil.rmtree(work_dir / SB3_LOG, ignore_errors=True)
    else:
        done, directory = latest
        model = load_training_state(
            RegularisedSAC, directory, env, _regularisers(method, config), device="cpu"
        )
        record, first = Record.load(directory), done + config.eval_every
        truncate_log(work_dir / SB3_LOG / "progress.csv", done)
    if work_dir is not None:
        model.set_logger(make_logger(work_dir / SB3_LOG))

    eval_env = make_robotic_sequence(config.sequence)  # training keeps its episode in `env`
    pretrained_stages = load_sequence(config.sequence).pretrained
    known = [k for k, stage in enumerate(env.stage_names) if stage in pretrained_stages]
    for step in range(first, config.steps + 1, config.eval_every):
        if step > 0:
            model.env.seed(_chunk_seed(seed, step))
            model._last_obs = None  # SB3 resets (with that seed) when learn() begins
            # The first call starts fine-tuning's own step count (and learning_starts).
            model.learn(config.eval_every, reset_num_timesteps=step == config.eval_every)
        row, loglik = _evaluate(model, eval_env, prior, probes, config, seed, step)
        record.add(row, loglik)
        if work_dir is None:
            continue
        for key, value in row.items():
            if key != "step":
                model.logger.record(f"eval/{key}", value)
        model.logger.dump(step)
        pretrained_success = float(np.mean([row[f"stage{k}"] for k in known]))
        write_progress(work_dir, step=step, steps=config.steps, success=row["success"],
                       pretrained=pretrained_success)  # fmt: skip
        if step < config.steps:
            with checkpoints.write(step) as directory:
                save_training_state(model, directory)
                record.save(directory)
    metrics = pd.DataFrame(record.rows)
    return RunResult(
        metrics=metrics,
        summary=_summary(metrics, env.stage_names, pretrained_stages),
        arrays={"probe_observations": probes.observations.numpy(), **record.arrays()},
    )


@dataclass
class Record:
    """What a run has measured so far: a metrics row and the per-state log-likelihoods
    ``(2, n)`` (the expert's and π_pre's actions) per evaluation point; kept in checkpoints."""

    rows: list[dict] = field(default_factory=list)
    logliks: list[np.ndarray] = field(default_factory=list)

    def add(self, row: dict, loglik: np.ndarray) -> None:
        self.rows.append(row)
        self.logliks.append(loglik)

    def arrays(self) -> dict[str, np.ndarray]:
        stacked = np.stack(self.logliks)
        return {"expert_loglik": stacked[:, 0], "prior_loglik": stacked[:, 1]}

    def save(self, directory: Path) -> None:
        atomic_write_text(directory / "rows.json", json.dumps(self.rows))
        np.save(directory / "loglik.npy", np.stack(self.logliks))

    @classmethod
    def load(cls, directory: Path) -> Record:
        rows = json.loads((directory / "rows.json").read_text(encoding="utf-8"))
        return cls(rows, list(np.load(directory / "loglik.npy")))


@dataclass(frozen=True)
class Probes:
    """The fixed states of the pre-trained stages the probes run on (visited by π_pre), with the
    scripted expert's action and π_pre's own (sampled) action at each."""

    observations: torch.Tensor
    expert_actions: torch.Tensor
    prior_actions: torch.Tensor

    @classmethod
    def sample(cls, retained: Transitions, n: int, seed: int) -> Probes:
        """``n`` of the retained pre-training transitions, drawn without replacement."""
        keep = np.random.default_rng(seed).choice(len(retained), min(n, len(retained)), False)
        arrays = (retained.observations, retained.expert_actions, retained.actions)
        return cls(*(torch.as_tensor(a[keep]) for a in arrays))


def _sac_settings(config: RoboticConfig, seed: int, method: str) -> dict:
    sac: dict = dict(
        buffer_size=config.buffer_size, learning_starts=config.learning_starts, seed=seed
    )
    if method == "em":
        sac |= dict(
            replay_buffer_class=EpisodicMemoryBuffer,
            replay_buffer_kwargs=dict(protected_size=min(config.memory, config.buffer_size - 1)),
        )
    return sac


def _start_finetuning(
    model: RegularisedSAC, method: str, config: RoboticConfig, retained: Transitions
) -> RegularisedSAC:
    """The agent fine-tuning starts from: the pre-trained one (or a fresh one for ``scratch``)
    with the method's regularisers started, memory filled and (optionally) heads re-initialised."""
    if method == "scratch":
        model = RegularisedSAC(
            type(model.policy), model.env, learning_rate=1e-3, batch_size=128, device="cpu",
            policy_kwargs=model.policy_kwargs, **_sac_settings(config, model.seed, method),
        )  # fmt: skip
    model.regularisers = _regularisers(method, config)
    if method == "em":
        r = retained
        model.replay_buffer.protect(
            r.observations, r.next_observations, r.actions, r.rewards, r.terminals
        )
    if config.reset_last_layer and method != "scratch":
        reset_last_layer(model)
    model.start_finetuning(retained.pretrain_data())
    return model


def _chunk_seed(seed: int, step: int) -> int:
    """The seed of the training episode that starts at ``step``."""
    return int(np.random.SeedSequence([seed, step]).generate_state(1)[0])


def _evaluate(
    model, env, prior, probes: Probes, config: RoboticConfig, seed: int, step: int
) -> tuple[dict, np.ndarray]:
    """The metrics row at ``step`` and the log-likelihood of the expert's and of π_pre's action
    at every probe state, ``(2, n)``."""
    eval_seed = 1_000_000 + seed * 1_000 + step // config.eval_every

    def act(obs: np.ndarray) -> np.ndarray:
        return model.predict(obs, deterministic=False)[0]

    ends = [run_episode(env, act, eval_seed + 100 * e)[0] for e in range(config.eval_episodes)]
    solved, score = [info["success"] for info in ends], [info["score"] for info in ends]
    per_stage = stage_success(
        model.actor, env, config.eval_episodes, seed=eval_seed, deterministic=False
    )
    row = {"step": step, "success": float(np.mean(solved)), "score": float(np.mean(score))}
    row |= {f"stage{k}": rate for k, rate in enumerate(per_stage)}
    obs, actions = probes.observations, probes.expert_actions
    loglik = np.stack([
        expert_log_likelihood(model.actor, obs, actions),
        expert_log_likelihood(model.actor, obs, probes.prior_actions),
    ])  # fmt: skip
    row["expert_loglik"], row["prior_loglik"] = map(float, loglik.mean(axis=1))
    row["kl_prior"] = kl_from_prior(prior.actor, model.actor, obs)
    for name, network, forward in (
        ("actor", "actor", lambda net: net(obs, deterministic=True)),
        ("critic", "critic", lambda net: net(obs, actions)),
    ):
        cka = cka_per_layer(getattr(prior, network), getattr(model, network), forward)
        row |= {f"cka/{name}.{layer}": value for layer, value in cka.items()}
    return row, loglik


def _summary(metrics: pd.DataFrame, stages: list[str], pretrained: tuple[str, ...]) -> dict:
    summary = {
        "success_final": float(metrics["success"].iloc[-1]),
        "success_mean": float(metrics["success"].mean()),
    }
    for k, stage in enumerate(stages):
        column = f"stage{k}"
        summary[f"{column}_mean"] = float(metrics[column].mean())
        if stage in pretrained:
            drop = forgetting(metrics["step"], metrics[column]).as_dict()
            summary |= {f"{column}_{key}": value for key, value in drop.items()}
    return summary

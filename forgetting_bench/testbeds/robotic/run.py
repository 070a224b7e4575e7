"""One RoboticSequence fine-tuning run (FPC §3): a matrix cell of testbed ``robotic``.

The pre-trained agent comes from the artefact cache (:mod:`.pretrained`, under
``$FORGETTING_BENCH_CACHE`` or ``~/.cache/forgetting-bench``), so every cell of a matrix that
needs the same pre-training shares one. The agent family (``agent``: ``sac``, ``ppo``, any
registered one; :mod:`forgetting_bench.agents.families`) builds, trains, checkpoints and probes
the agent; the method (any of :data:`forgetting_bench.registry.methods`: FT, scratch, L2, EWC,
BC, EM, KL, ...) decides what fine-tuning adds, with its parameters from the matrix. Both sit in
a :class:`FamilyLearner`; method ``ptgm`` (PTGM, which starts from models pre-trained on play
data rather than from π_pre) has its own :class:`~.ptgm.PTGMLearner`, run, checkpointed and
evaluated by the same loop (:mod:`.learner`).

Every ``eval_every`` steps the run records, per evaluation point (``metrics.csv``), with the
stochastic policy on ``eval_episodes`` episodes and the deterministic one on one more (the
Continual World protocol FPC follows): the whole sequence's success as FPC defines it, the
fraction of its stages solved (``success``; FPC Algorithm 2 returns the number of solved
environments, Fig. 3 plots "how many tasks it can solve on average"), the fraction of episodes
that solve every stage (``all_solved``), each stage's success evaluated on its own
(``stage<k>``), the same of the deterministic episode (``*_det``), and the probes on the
pre-training states: ``expert_loglik`` (mean log π_θ of the scripted expert's actions),
``prior_loglik`` (of π_pre's own actions: the scripted experts' actions often sit at ±1, where
a tanh-Gaussian has almost no density, so ``expert_loglik`` is dominated by a few saturated
actions), ``kl_prior`` (KL(π_pre ‖ π_θ)) and linear CKA against the pre-trained networks (FPC
App. B, "activations after each layer"): ``cka/actor.layer<j>`` and ``cka/critic.qf<i>.layer<j>``
of every trunk layer's post-activation output on all probe states, and ``cka/actor.head<k>``,
``cka/critic.qf<i>.head<k>`` of stage k's own head on stage k's probe states (a head never used
on a state does not enter its figure). ``arrays.npz`` keeps the probe states and each one's
log-likelihoods at every evaluation point (for FPC Fig. 4's PCA).

Seeds: everything random derives from the run's seed
(:func:`~forgetting_bench.seeding.derive_seed`). The evaluation is one fixed set of layouts per
run seed, the same at every evaluation point, so a curve moves with the policy rather than with
the draw of layouts; episode ``e`` of stage ``k`` on its own has the layout of stage ``k`` in the
whole-sequence episode ``e``. Its stochastic actions come from generators of its own, seeded from
``(seed, step)``, so that training does not depend on ``eval_episodes``; the regularisers' seeds
(BC's memory and batches, EWC's Fisher states) are the run's too
(:meth:`~forgetting_bench.methods.MethodConfig.regularisers`).
"""

from __future__ import annotations

import copy
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
import torch

from forgetting_bench import registry
from forgetting_bench.agents.acting import acting
from forgetting_bench.agents.buffers import EpisodicMemoryBuffer
from forgetting_bench.agents.families import AgentFamily
from forgetting_bench.agents.regularised import RegularisedAlgorithm
from forgetting_bench.agents.sb3_logging import make_logger
from forgetting_bench.agents.seed_batched_sac import SeedBatchedSAC
from forgetting_bench.config import renamed, require, require_choices, require_positive
from forgetting_bench.errors import ConfigError
from forgetting_bench.methods import MethodConfig
from forgetting_bench.metrics.cka import linear_cka
from forgetting_bench.metrics.forgetting import forgetting
from forgetting_bench.metrics.probes import ACTIVATIONS, cka_per_layer, kl_from_prior
from forgetting_bench.regularisers.functional import GaussianParams, sb3_dist_params
from forgetting_bench.regularisers.memory import StateMemory
from forgetting_bench.runs.checkpoints import Checkpoints
from forgetting_bench.runs.generators import own_generators
from forgetting_bench.runs.result import RunResult
from forgetting_bench.runs.resume import Record, resume
from forgetting_bench.runs.rundir import CHECKPOINTS, SB3_LOG, write_progress
from forgetting_bench.seeding import derive_seed
from forgetting_bench.storage import cache_dir
from forgetting_bench.testbeds.robotic.env import make_robotic_sequence
from forgetting_bench.testbeds.robotic.learner import Learner, evaluation_seeds, success_row
from forgetting_bench.testbeds.robotic.pretrained import PretrainConfig, pretrain
from forgetting_bench.testbeds.robotic.pretraining import Transitions
from forgetting_bench.testbeds.robotic.ptgm import PTGMLearner, check_ptgm
from forgetting_bench.testbeds.robotic.sequences import TaskSequence, load_sequence
from forgetting_bench.threads import torch_threads

SCRATCH_IGNORES = frozenset({
    "reset_last_layer",  # a fine-tuning option of the pre-trained agent
    "coef", "memory",  # what cells recorded as params before methods had their own
    "pretrain", "pretrain_episodes", "pretrain_epochs", "pretrain_sac_steps",  # probes only
    "pretrain_eval_every", "pretrain_retained_transitions", "pretrain_target_entropy",
    "pretrain_critic_epochs", "pretrain_labelled_episodes", "pretrain_idm_window",
    "pretrain_patience", "pretrain_max_epochs", "probe_states",
})  # fmt: skip
"""The parameters that a ``scratch`` run's success does not depend on: a setting that differs
from a scratch run only in these has that run as its forward-transfer reference (pre-training
still chooses the probe states of a scratch run, not what it learns)."""

VPT_ONLY = frozenset({
    "pretrain_labelled_episodes", "pretrain_idm_window", "pretrain_patience",
    "pretrain_max_epochs",
})  # fmt: skip
"""The pre-training parameters only VPT's foundations (``pretrain = "vpt*"``) read."""


def setting_params(params: dict[str, Any]) -> dict[str, Any]:
    """``params`` as far as they decide what a cell computes: without :data:`VPT_ONLY` unless
    it pre-trains a VPT foundation. So cells pre-trained otherwise are one setting whatever
    those are, and whether or not they recorded them (``pretrain_patience`` and
    ``pretrain_max_epochs`` came with VPT's early stopping: cells run before it lack them)."""
    if str(params.get("pretrain", "")).startswith("vpt"):
        return dict(params)
    return {k: v for k, v in params.items() if k not in VPT_ONLY}


@dataclass(frozen=True)
class RoboticConfig:
    """A fine-tuning run on a RoboticSequence: SAC with the CW network (FPC §3.1, App. B.1), or
    another agent family."""

    sequence: str = "main"
    """The sequence (``forgetting-bench list sequences``)."""
    agent: str = "sac"
    """The agent family (``forgetting-bench list``): ``sac`` (the CW network, FPC's agent) or
    ``ppo`` (SB3's Gaussian MLP policy, BC pre-training only)."""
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
    pretrain: Literal[
        "bc", "sac", "bc+sac", "bc+critic", "bc+critic+sac", "play", "play+critic", "vpt",
        "vpt+critic", "vpt-true", "vpt-labelled",
    ] = "bc"  # fmt: skip
    """How the pre-trained stages are learnt (see :mod:`.pretrained`); ``play`` and
    ``play+critic`` learn from play data, which method ``ptgm`` needs (PTGM learns from it);
    ``vpt*`` is VPT's foundation policy (BC of an inverse dynamics model's pseudo-labels) and
    its comparisons."""
    pretrain_episodes: int = 100
    """Noisy-expert episodes for BC pre-training (play data's episodes with ``play*``, PTGM's
    too), and episodes of the BC policy for the critic fit (``*+critic``)."""
    pretrain_epochs: int = 100
    """BC epochs."""
    pretrain_sac_steps: int = 200_000
    """The most SAC pre-training steps (``sac``, ``bc+sac``); the SAC phase's steps
    (``bc+critic+sac``)."""
    pretrain_eval_every: int = 10_000
    """SAC pre-training steps between evaluations (``sac``, ``bc+sac``: when to check whether
    to stop; ``bc+critic+sac``: the rows of its ``summary.json``'s ``sac_phase``)."""
    pretrain_retained_transitions: int = 10_000
    """The fewest transitions of π_pre's episodes kept for BC, EWC and EM (whole episodes are
    played until there are this many): FPC's memory size, 10,000 (Table 1), so that BC's and
    EM's memories of that size are full; ``summary.json``'s ``memory_held`` says what each
    memory held."""
    pretrain_critic_epochs: int = 20
    """Passes of the critic fit (``bc+critic``)."""
    pretrain_labelled_episodes: int = 10
    """VPT (``vpt*``): the first of the ``pretrain_episodes`` whose actions are known, which the
    inverse dynamics model learns from."""
    pretrain_idm_window: int = 2
    """VPT: w, the inverse dynamics model sees the states t − w .. t + w."""
    pretrain_patience: int = 20
    """VPT: the inverse dynamics model and the foundation's BC stop after this many epochs
    without a lower loss on their held-out episodes (``pretrain_epochs`` is not theirs)."""
    pretrain_max_epochs: int = 1_000
    """VPT: the most epochs of the inverse dynamics model and of the foundation's BC (a
    safeguard; the pre-training summary says whether it stopped them)."""
    reset_last_layer: Literal["none", "actor+critic", "actor"] = "none"
    """Re-initialise the output heads before fine-tuning, after the regularisers have captured
    π_pre (FPC Fig. 13 resets the policy's and the critics' last layer: ``actor+critic``)."""
    ent_coef_per_stage: bool = False
    """SAC: one entropy coefficient α per stage, chosen by the stage one-hot (Continual World's
    per-task α), in pre-training and fine-tuning: a new stage's α starts at SAC's initial 1.0
    while the pre-trained stages keep theirs."""
    pretrain_target_entropy: Literal["sac", "prior"] = "sac"
    """With ``ent_coef_per_stage``: each pre-trained stage's α is tuned towards SB3's −|A|
    (``sac``) or towards π_pre's own entropy there (``prior``; see :mod:`.pretrained`)."""
    learning_starts: int = 1_000
    """Off-policy steps of random actions before learning (also after loading π_pre)."""
    buffer_size: int = 100_000
    """Replay buffer size (transitions; off-policy agents)."""
    n_steps: int = 2_048
    """Environment steps per rollout (on-policy agents: SB3's ``n_steps``, its default; a
    multiple of PPO's minibatch of 64); ``eval_every`` must be a multiple, so that a checkpoint
    falls between two rollouts."""
    probe_states: int = 512
    """Pre-training states the probes (log-likelihood, KL, CKA) are computed on."""
    threads: int = 1
    """Torch threads of the run. Part of the computation (a matrix product summed in another
    order differs at about 1e-7), so it is fixed by the cell, not by ``--workers``."""

    def __post_init__(self) -> None:
        load_sequence(self.sequence)
        require_choices(self)
        require_positive(self, "steps", "eval_every", "eval_episodes", "width", "depth",
                         "pretrain_episodes", "pretrain_epochs", "buffer_size", "n_steps",
                         "probe_states", "threads", "pretrain_eval_every",
                         "pretrain_retained_transitions")  # fmt: skip
        require(
            self.steps % self.eval_every == 0,
            f"invalid steps={self.steps}; valid: a multiple of eval_every={self.eval_every}",
        )
        family = registry.families[self.agent]
        require(
            family.off_policy or self.eval_every % self.n_steps == 0,
            f"invalid eval_every={self.eval_every} for agent {self.agent!r}; valid: a multiple "
            f"of n_steps={self.n_steps} (a rollout must end where an evaluation begins)",
        )
        require(
            self.learning_starts >= 0 and self.pretrain_sac_steps >= 0, "step counts must be >= 0"
        )
        try:  # its own checks, when the matrix is read, naming the fields as a matrix does
            self.pretrain_config(seed=0)
        except ConfigError as error:
            raise renamed(error, PRETRAIN_NAMES) from None

    def pretrain_config(self, seed: int) -> PretrainConfig:
        """The cell's pre-training. π_pre's episodes played for the retained transitions
        (pre-training's 50) and for its evaluation (its 10 a stage) are at most the episodes
        π_pre learnt from: a smoke cell plays 2 (ours). Its probe episodes hold
        ``PROBE_POOL × probe_states`` transitions, which the probe states are drawn from."""
        few = self.pretrain_episodes
        return PretrainConfig(
            **{field: getattr(self, mine) for field, mine in PRETRAIN_FIELDS.items()},
            retained_episodes=min(PretrainConfig.retained_episodes, few),
            eval_episodes=min(PretrainConfig.eval_episodes, few),
            probe_transitions=PROBE_POOL * self.probe_states,
            seed=seed,
        )


PROBE_POOL = 4
"""The probe states are drawn from π_pre's probe episodes of this many times as many
transitions (so from about 24 episodes at the default 512 on drawer-close-push-wall: ours)."""


PRETRAIN_FIELDS = {
    "sequence": "sequence", "agent": "agent", "method": "pretrain", "width": "width",
    "depth": "depth", "expert_episodes": "pretrain_episodes", "bc_epochs": "pretrain_epochs",
    "sac_steps": "pretrain_sac_steps", "eval_every": "pretrain_eval_every",
    "critic_episodes": "pretrain_episodes", "critic_epochs": "pretrain_critic_epochs",
    "labelled_episodes": "pretrain_labelled_episodes", "idm_window": "pretrain_idm_window",
    "patience": "pretrain_patience", "max_epochs": "pretrain_max_epochs",
    "retained_transitions": "pretrain_retained_transitions",
    "ent_coef_per_stage": "ent_coef_per_stage", "target_entropy": "pretrain_target_entropy",
}  # fmt: skip
"""Each field of the cell's :class:`~.pretrained.PretrainConfig` that it sets -> the field of
:class:`RoboticConfig` (the matrix key) it is set from."""

PRETRAIN_NAMES = {
    field: mine for field, mine in PRETRAIN_FIELDS.items() if field not in (mine, "method")
}
"""What pre-training's errors are renamed by (:func:`~forgetting_bench.config.renamed`): the
fields a matrix names otherwise, but ``method``, which its message calls ``pretrain method``."""


def resolved(config: RoboticConfig) -> dict:
    """What the config's names stand for when the cell is made, recorded in its ``config.json``
    (a report reads the stages from there, not from today's sequence files): the sequence, and
    the agent family's algorithm and hyperparameters."""
    sequence = load_sequence(config.sequence)
    family = registry.families[config.agent]
    return {
        "sequence": {
            "name": sequence.name, "version": sequence.version,
            "stages": list(sequence.stages), "pretrained": list(sequence.pretrained),
        },
        "agent": {
            "algorithm": family.algorithm.__name__,
            "hyperparameters": dict(family.hyperparameters),
        },
    }  # fmt: skip


RESETS = {"none": (), "actor": ("actor",), "actor+critic": ("actor", "critic")}
"""``reset_last_layer`` -> the networks whose output layer is re-initialised."""


def check(config: RoboticConfig, method: MethodConfig) -> None:
    """Refuse, when the matrix is read, a method the config's agent family cannot run (or a
    PTGM cell the config cannot make, :func:`~.ptgm.check_ptgm`)."""
    if method.from_play:
        check_ptgm(config, method)
        return
    registry.families[config.agent].check(config.agent, method)
    layers = config.depth + 1  # the trunk's (SAC) or the policy path's (PPO), and the output
    require(
        method.train_last is None or method.train_last <= layers,
        f"invalid train_last={method.train_last} for method {method.name!r}; valid: 1 .. "
        f"{layers} (the actor's layers: depth={config.depth}, and its output layer)",
    )


def run_robotic(
    config: RoboticConfig, seed: int, method: MethodConfig, work_dir: Path | None = None
) -> RunResult:
    """Fine-tune with ``method`` and evaluate along the way.

    With ``work_dir`` (the cell's run directory) the run also logs through SB3's logger into
    ``work_dir/sb3/``, reports ``work_dir/progress.json`` and checkpoints into
    ``work_dir/checkpoints/`` at every evaluation point; called again after a kill, it resumes
    from the newest checkpoint that is whole and loads (a damaged one is discarded, saying so
    on stderr). Every training chunk between two evaluation points starts a new episode seeded
    from ``(seed, chunk)``, so a resumed run equals an uninterrupted one. The run uses
    ``config.threads`` torch threads (and restores the caller's count when it returns).
    """
    check(config, method)
    with torch_threads(config.threads):
        return _run(config, seed, method, work_dir)


def _run(
    config: RoboticConfig, seed: int, method: MethodConfig, work_dir: Path | None
) -> RunResult:
    cell = _Cell(config, seed, method, work_dir)
    for step in cell.steps():
        if step > 0:
            # The first call starts fine-tuning's own step count (and learning_starts).
            cell.learner.learn(config.eval_every, cell.episode_seed(step), first=cell.first(step))
        cell.measure(step)
    return cell.result()


def run_robotic_seeds(
    config: RoboticConfig,
    seeds: Sequence[int],
    method: MethodConfig,
    work_dirs: Sequence[Path | None],
    device: str = "auto",
) -> list[RunResult]:
    """:func:`run_robotic` of every seed, the seeds trained as one
    :class:`~forgetting_bench.agents.seed_batched_sac.SeedBatchedSAC` (agent ``sac`` only;
    :func:`batchable`). Each seed's run directory gets what its own run would write (metrics,
    checkpoints, SB3 log, progress); a batch resumes from the newest evaluation point that
    every seed has a whole checkpoint of. ``device``: where the batch computes (``auto``: CUDA
    when present)."""
    require(
        batchable(config, method),
        f"method {method.name!r} of agent {config.agent!r} cannot be seed-batched; valid: agent "
        "'sac' with a method that fine-tunes π_pre",
    )
    check(config, method)
    with torch_threads(config.threads):
        cells = [_Cell(config, seed, method, d) for seed, d in zip(seeds, work_dirs, strict=True)]
        _align(cells)
        batch = SeedBatchedSAC([cell.learner.model for cell in cells], device=device)
        for step in cells[0].steps():
            if step > 0:
                episodes = [cell.episode_seed(step) for cell in cells]
                batch.learn(config.eval_every, episodes, first=cells[0].first(step))
                batch.sync()
            for cell in cells:
                cell.measure(step)
        return [cell.result() for cell in cells]


def batchable(config: RoboticConfig, method: MethodConfig) -> bool:
    """Whether seeds of this cell can train as one batch: SAC with the CW network, fine-tuning
    (or from scratch), not PTGM."""
    return config.agent == "sac" and not method.from_play


def _align(cells: list[_Cell]) -> None:
    """Resume every cell of a batch from the same evaluation point: a cell that checkpointed
    further than another (a kill between two seeds' checkpoints) goes back to theirs."""
    common = min(cell.start for cell in cells)
    for cell in cells:
        if cell.start > common:
            cell.rewind(common)


class _Cell:
    """One seed's run: its learner, what it has measured, and its run directory."""

    def __init__(
        self, config: RoboticConfig, seed: int, method: MethodConfig, work_dir: Path | None
    ) -> None:
        self.config, self.seed, self.method, self.work_dir = config, seed, method, work_dir
        self.sequence = load_sequence(config.sequence)
        stages = self.sequence.stages
        self.known = [k for k, stage in enumerate(stages) if stage in self.sequence.pretrained]
        self._build()

    def _build(self) -> None:
        """The learner, resumed from the newest checkpoint that loads (or started)."""
        torch.manual_seed(self.seed)
        config, seed, method, work_dir = self.config, self.seed, self.method, self.work_dir
        self.learner: Learner = (
            PTGMLearner(config, seed, method, cache_dir())
            if method.from_play
            else FamilyLearner(config, seed, method)
        )
        resumed = resume(self.learner.resume, work_dir, config.eval_every) if work_dir else None
        if resumed is None:
            self.learner.start()
            self.record, self.start = Record(), 0
            if work_dir is not None:
                shutil.rmtree(work_dir / SB3_LOG, ignore_errors=True)
        else:
            self.record, self.start = resumed
        if work_dir is not None:
            self.learner.model.set_logger(make_logger(work_dir / SB3_LOG))
        self.learner.open_evaluation()  # its own env: training keeps its episode in its env

    def rewind(self, start: int) -> None:
        """Resume from the checkpoint before evaluation point ``start`` instead, discarding
        later ones, with a learner built afresh (loading a checkpoint also restored generators
        that a start from π_pre must find as a fresh run does)."""
        assert self.work_dir is not None
        checkpoints = Checkpoints(self.work_dir / CHECKPOINTS)
        while (latest := checkpoints.latest()) is not None and latest[0] >= start:
            checkpoints.discard(latest[0])
        self._build()

    def steps(self) -> range:
        """The evaluation points still to measure."""
        return range(self.start, self.config.steps + 1, self.config.eval_every)

    def episode_seed(self, step: int) -> int:
        """The seed of the training episode of the chunk ending at ``step``."""
        return derive_seed(self.seed, "training-episode", step // self.config.eval_every)

    def first(self, step: int) -> bool:
        return step == self.config.eval_every

    def measure(self, step: int) -> None:
        """Evaluate at ``step``, and log, report and checkpoint it into the run directory.

        The evaluation acts on generators of its own, seeded from ``(seed, step)``
        (:func:`~forgetting_bench.runs.generators.own_generators`): training draws as if it had
        not run, so that it does not depend on ``eval_episodes``, and a seed's evaluation is the
        same batched or alone."""
        with own_generators(derive_seed(self.seed, "evaluation-actions", step)):
            row, loglik = self.learner.evaluate(step, self.known)
        self.record.add(row, loglik)
        if self.work_dir is None:
            return
        model = self.learner.model
        for key, value in row.items():
            if key != "step":
                model.logger.record(f"eval/{key}", value)
        model.logger.dump(step)
        pretrained_success = float(np.mean([row[f"stage{k}"] for k in self.known]))
        write_progress(self.work_dir, step=step, steps=self.config.steps,
                       success=row["success"], pretrained=pretrained_success)  # fmt: skip
        if step < self.config.steps:
            with Checkpoints(self.work_dir / CHECKPOINTS).write(step) as directory:
                self.learner.save(directory)
                self.record.save(directory)

    def result(self) -> RunResult:
        self.learner.model.logger.close()  # its files, now rather than at garbage collection
        metrics = pd.DataFrame(self.record.rows)
        return RunResult(
            metrics=metrics,
            summary={**_summary(metrics, self.sequence), **self.learner.summary()},
            arrays={"probe_observations": self.learner.probe_observations, **self.record.arrays()},
        )


class FamilyLearner(Learner):
    """Fine-tuning with an agent family (:mod:`forgetting_bench.agents.families`): π_pre (or a
    fresh agent) with the method's regularisers, probed against π_pre."""

    def __init__(self, config: RoboticConfig, seed: int, method: MethodConfig) -> None:
        self.config, self.seed, self.method = config, seed, method
        self.family = family = registry.families[config.agent]
        self.env = make_robotic_sequence(config.sequence)
        artefact = pretrain(config.pretrain_config(seed), cache_dir())
        self.retained = artefact.transitions()
        self.settings = _settings(family, config, seed, method)
        # SB3 builds the (episodic-memory) replay buffer with these settings while loading.
        self.pretrained = family.load(artefact.model_path, self.env, **self.settings)
        self.prior = copy.deepcopy(self.pretrained.policy)  # π_pre, before anything modifies it
        self.probes = Probes.sample(
            artefact.probe_transitions(), config.probe_states, seed, self.env.one_hot_slice
        )
        self.probe_observations = self.probes.observations.numpy()

    def start(self) -> None:
        self.model = _start_finetuning(
            self.family, self.pretrained, self.method, self.config, self.retained, self.settings,
            self.seed,
        )  # fmt: skip

    def resume(self, directory: Path) -> None:
        self.model = self.family.resume(directory, self.env, self.method, seed=self.seed)

    def open_evaluation(self) -> None:
        self.eval_env = make_robotic_sequence(self.config.sequence)

    def learn(self, steps: int, episode_seed: int, first: bool) -> None:
        self.family.learn(self.model, steps, episode_seed, first)

    def evaluate(self, step: int, known: list[int]) -> tuple[dict, np.ndarray | None]:
        return _evaluate(
            self.family, self.model, self.eval_env, self.prior, self.probes, self.config,
            self.seed, step, known,
        )  # fmt: skip

    def save(self, directory: Path) -> None:
        self.family.save(self.model, directory)

    def summary(self) -> dict:
        """What the method's memories hold (``memory_held``): the pre-training states of each
        memory regulariser (BC's, BCEL's) and the transitions of episodic memory, against the
        ``memory_size`` configured; fewer when pre-training retained fewer."""
        held = {
            reg.name: len(reg.memory)
            for reg in self.model.regularisers
            if isinstance(getattr(reg, "memory", None), StateMemory)
        }
        if isinstance(getattr(self.model, "replay_buffer", None), EpisodicMemoryBuffer):
            held["em"] = self.model.replay_buffer.n_protected
        return {"memory_held": held, "retained_transitions": len(self.retained)} if held else {}


def _settings(
    family: AgentFamily, config: RoboticConfig, seed: int, method: MethodConfig
) -> dict[str, Any]:
    """The agent's keyword arguments: the config's values of the family's options."""
    options = {name: getattr(config, name) for name in family.options}
    return family.settings(method, seed=seed, **options)


@dataclass(frozen=True)
class Probes:
    """The fixed states of the pre-trained stages the probes run on (visited by π_pre in its
    probe episodes, which no memory holds), with the scripted expert's action, π_pre's own
    (sampled) action and the stage of each."""

    observations: torch.Tensor
    expert_actions: torch.Tensor
    prior_actions: torch.Tensor
    stages: np.ndarray
    """``(n,)`` the stage (index in the whole sequence, from the one-hot) of each state."""

    @classmethod
    def sample(cls, transitions: Transitions, n: int, seed: int, one_hot: slice) -> Probes:
        """``n`` of ``transitions`` (the probe episodes'), drawn without replacement;
        ``one_hot`` is where the stage one-hot sits in an observation."""
        rng = np.random.default_rng(derive_seed(seed, "probe-states"))
        keep = np.sort(rng.choice(len(transitions), min(n, len(transitions)), replace=False))
        arrays = (transitions.observations, transitions.expert_actions, transitions.actions)
        stages = transitions.observations[keep, one_hot].argmax(axis=1)
        return cls(*(torch.as_tensor(a[keep]) for a in arrays), stages)


def _start_finetuning(
    family: AgentFamily,
    model: RegularisedAlgorithm,
    method: MethodConfig,
    config: RoboticConfig,
    retained: Transitions,
    settings: dict[str, Any],
    seed: int,
) -> RegularisedAlgorithm:
    """The agent fine-tuning starts from: the pre-trained one (or a fresh one of the same
    architecture, from scratch) with the method (of the run seeded ``seed``) started on π_pre,
    then (optionally) its heads re-initialised."""
    reset = RESETS[config.reset_last_layer]
    if method.from_scratch:
        model = family.new(
            type(model.policy), model.env, policy_kwargs=model.policy_kwargs, **settings
        )
        reset = ()
    return family.start(model, method, retained.pretrain_data(), retained, reset, seed=seed)


def _evaluate(
    family: AgentFamily,
    model: RegularisedAlgorithm,
    env,
    prior,
    probes: Probes,
    config: RoboticConfig,
    seed: int,
    step: int,
    known: list[int],
) -> tuple[dict, np.ndarray]:
    """The metrics row at ``step`` and the log-likelihood of the expert's and of π_pre's action
    at every probe state, ``(2, n)``. ``known`` are the pre-trained stages (whose heads the CKA
    probes); ``prior`` is π_pre's policy."""
    with acting(model) as policy:
        row = {
            "step": step,
            **success_row(env, policy, evaluation_seeds(seed, config.eval_episodes)),
        }
    obs = probes.observations
    loglik = np.stack([
        family.log_likelihood(model.policy, obs, probes.expert_actions),
        family.log_likelihood(model.policy, obs, probes.prior_actions),
    ])  # fmt: skip
    row["expert_loglik"], row["prior_loglik"] = map(float, loglik.mean(axis=1))
    row["kl_prior"] = kl_from_prior(
        family.policy_network(prior), family.policy_network(model.policy), obs, sb3_dist_params
    )
    row |= _entropy(family, model, probes)
    row |= _cka(family, prior, model.policy, probes, known)
    return row, loglik


@torch.no_grad()
def _entropy(family: AgentFamily, model: RegularisedAlgorithm, probes: Probes) -> dict[str, float]:
    """SAC's entropy coefficient (``alpha``, or ``alpha_stage<k>`` with one per stage) and the
    actor's mean log-std on each pre-trained stage's probe states (``log_std_stage<k>``): how
    far the policy's spread is from where SAC's entropy target pulls it."""
    row: dict[str, float] = {}
    if getattr(model, "ent_coef_per_stage", False):
        for k, value in enumerate(torch.exp(model.log_ent_coef.detach()).tolist()):
            row[f"alpha_stage{k}"] = value
    elif hasattr(model, "ent_coefs"):
        row["alpha"] = float(model.ent_coefs(probes.observations[:1])[0])
    params = sb3_dist_params(family.policy_network(model.policy), probes.observations)
    if isinstance(params, GaussianParams):
        log_std = params.log_std.expand_as(params.mean).mean(dim=1)
        for k in np.unique(probes.stages):
            row[f"log_std_stage{k}"] = float(log_std[torch.as_tensor(probes.stages == k)].mean())
    return row


@torch.no_grad()
def _cka(family: AgentFamily, prior, policy, probes: Probes, known: list[int]) -> dict[str, float]:
    """Linear CKA against π_pre's networks (FPC App. B): the post-activation output of every
    trunk layer on all probe states (``cka/actor.layer<j>``, ``cka/critic.qf<i>.layer<j>``),
    and each pre-trained stage's own head on its own states, for multi-head networks
    (``cka/actor.head<k>``: the head's mean and log-std; ``cka/critic.qf<i>.head<k>``: its
    Q-value at π_pre's action)."""
    obs, actions = probes.observations, probes.prior_actions
    row = {}
    currents = family.probes(policy)
    for name, (reference, forward) in family.probes(prior).items():
        current = currents[name][0]
        cka = cka_per_layer(
            reference, current, lambda net, f=forward: f(net, obs, actions), ACTIVATIONS
        )
        row |= {f"cka/{name}.{label}": value for label, value in _layer_labels(cka).items()}
    for k in known:
        mine = torch.as_tensor(probes.stages == k)
        if int(mine.sum()) < 2:
            continue
        reference = family.heads(prior, obs[mine], actions[mine])
        current = family.heads(policy, obs[mine], actions[mine])
        for name, output in reference.items():
            row[f"cka/{name}.head{k}"] = linear_cka(output.numpy(), current[name].numpy())
    return row


def _layer_labels(by_module: dict[str, float]) -> dict[str, float]:
    """Activations by module name, in forward order (CW: ``trunk.2``, ``qf0.trunk.4``; SB3's
    MLP: ``latent_net.1``) -> by layer (``layer1``, ``qf0.layer2``): the j-th activation of a
    trunk (the module path less its last two parts names the network) is layer j's output."""
    labels, count = {}, {}
    for name, value in by_module.items():
        network = name.rsplit(".", 2)[0] if name.count(".") >= 2 else ""
        count[network] = count.get(network, 0) + 1
        labels[(f"{network}." if network else "") + f"layer{count[network]}"] = value
    return labels


def _summary(metrics: pd.DataFrame, sequence: TaskSequence) -> dict:
    summary = {}
    for column in ("success", "all_solved"):
        summary[f"{column}_final"] = float(metrics[column].iloc[-1])
        summary[f"{column}_mean"] = float(metrics[column].mean())
    for k, stage in enumerate(sequence.stages):
        column = f"stage{k}"
        summary[f"{column}_mean"] = float(metrics[column].mean())
        if stage in sequence.pretrained:
            drop = forgetting(metrics["step"], metrics[column]).as_dict()
            summary |= {f"{column}_{key}": value for key, value in drop.items()}
    return summary

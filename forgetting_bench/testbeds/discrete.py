"""What the discrete testbeds (``minigrid``, ``babyai``, ``montezuma``, ``nethack``) share: a PPO
fine-tuning cell whose task is measured in *parts* (rooms, stages, levels), each probed on its
own.

A testbed's config subclasses :class:`DiscreteConfig` and says what its parts are
(:attr:`~DiscreteConfig.parts`, and which are FAR), how π_pre is made (:meth:`pretrain`: a cached
artefact directory), what fine-tuning trains on (:meth:`training_env`) and how each part's
success is measured (:meth:`part_success`). :func:`run_discrete` does the rest, for every method
the PPO family runs (FT, scratch, BC, EWC, L2, kickstarting, VPT's KL, last layers only):

- π_pre is loaded from the artefact (``model.zip``), copied before anything modifies it, and
  the method's regularisers capture it on the artefact's retained states (``states.npz``:
  ``observations``, π_pre's sampled ``actions`` there, and ``expert_actions`` where an expert
  labelled them);
- every ``eval_every`` steps the run records (``metrics.csv``) each part's success
  (``<prefix><k>``: ``room2``, ``stage1``: the part's own goal from its start), ``success``
  (the whole task from its start: part 0's where that is the task,
  :attr:`DiscreteConfig.part0_is_task`), ``close`` and ``far`` (the means over CLOSE and FAR
  parts) and, on the artefact's ``probe_observations`` (none of them a retained state),
  ``prior_loglik`` (mean log π_θ of π_pre's actions), ``expert_loglik`` (of the expert's,
  where known) and ``kl_prior`` (KL(π_pre ‖ π_θ));
- with a run directory, it logs through SB3's logger, reports progress and checkpoints at every
  evaluation point, and a rerun resumes from the newest whole checkpoint; the chunk between two
  evaluation points starts from episodes seeded ``(seed, chunk)``, so a resumed run equals an
  uninterrupted one.

PPO's settings (:data:`PPO_SETTINGS`) are the MiniGrid ones of ``rl-starter-files`` (torch-ac):
Adam lr 1e-3, 4 epochs of minibatches of 256, γ 0.99, λ 0.95, clip 0.2, entropy 0.01, value
coefficient 0.5, gradient norm 0.5, rollouts of ``n_steps`` per env over ``n_envs`` envs (their
16 × 128 frames; ours 8 × 128 by default). A testbed may name another PPO family and its own
settings (:attr:`DiscreteConfig.family`, :meth:`DiscreteConfig.hyperparameters`): ``montezuma``
runs PPO with Random Network Distillation on Burda et al.'s.
"""

from __future__ import annotations

import copy
import hashlib
import json
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import gymnasium as gym
import numpy as np
import pandas as pd
import torch
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnv

from forgetting_bench import registry
from forgetting_bench.agents.acting import acting
from forgetting_bench.agents.families import PPO_FAMILY, PPOFamily
from forgetting_bench.agents.sb3_logging import make_logger
from forgetting_bench.config import (
    require,
    require_choices,
    require_positive,
    require_whole_rollouts,
)
from forgetting_bench.methods import MethodConfig
from forgetting_bench.metrics.forgetting import forgetting
from forgetting_bench.metrics.probes import kl_from_prior
from forgetting_bench.provenance import code_fingerprint, package_versions
from forgetting_bench.regularisers.base import PretrainData
from forgetting_bench.regularisers.functional import sb3_dist_params
from forgetting_bench.runs.checkpoints import Checkpoints
from forgetting_bench.runs.generators import own_generators
from forgetting_bench.runs.result import RunResult
from forgetting_bench.runs.resume import start_or_resume
from forgetting_bench.runs.rundir import CHECKPOINTS, SB3_LOG, write_progress
from forgetting_bench.seeding import derive_seed
from forgetting_bench.storage import atomic_write_json, cache_dir, cached_build, content_key
from forgetting_bench.threads import torch_threads

if TYPE_CHECKING:
    from forgetting_bench.testbeds import Testbed

PPO_SETTINGS = dict(
    learning_rate=1e-3, batch_size=256, n_epochs=4, gamma=0.99, gae_lambda=0.95,
    clip_range=0.2, ent_coef=0.01, vf_coef=0.5, max_grad_norm=0.5,
)  # fmt: skip
"""PPO's hyperparameters here (module docstring), over the family's."""

CODE = ("agents", "regularisers/base.py", "regularisers/functional.py", "seeding.py",
        "testbeds/discrete.py")  # fmt: skip
"""The package code every discrete artefact depends on (with the testbed's own modules)."""

PACKAGES = ("gymnasium", "numpy", "stable-baselines3", "torch")
"""The distributions whose versions shape every artefact's numbers (in its key; with the
testbed's :attr:`~DiscreteConfig.packages`)."""

BC_BATCH = 64
"""Behavioural cloning's minibatch (:func:`behavioural_cloning`)."""

ARTEFACT_FILES = ("model.zip", "states.npz", "summary.json")
"""What a pre-trained artefact holds; ``summary.json`` has ``parts``: π_pre's success per part.
``states.npz``: the retained states (``observations``, ``actions``, ``expert_actions``) and the
probe states (``probe_observations``, ``probe_actions``, ``probe_expert_actions``), disjoint."""

PROBE_SHARE = 0.25
"""The share of the state space held out for the probes (:func:`probe_side`; ours)."""


@dataclass(frozen=True)
class DiscreteConfig(ABC):
    """The settings every discrete cell has; a testbed's config adds its own (all with
    defaults, so a matrix sets any of them)."""

    width: int = 64
    """Width of the policy's and the value function's MLP."""
    depth: int = 2
    """Hidden layers of each MLP."""
    n_envs: int = 8
    """Environments PPO collects a rollout from."""
    n_steps: int = 128
    """Steps per environment per rollout."""
    steps: int = 307_200
    """Fine-tuning environment steps (all environments together)."""
    eval_every: int = 20_480
    """Steps between evaluation points: a multiple of a rollout (n_envs × n_steps)."""
    eval_episodes: int = 20
    """Episodes per part per evaluation."""
    probe_states: int = 512
    """States the probes (log-likelihoods, KL) run on: π_pre's (or its expert's), none of them
    a retained one (what BC, EWC and the others regularise on)."""
    threads: int = 1
    """Torch threads of the run (part of the computation: fixed by the cell)."""

    testbed: ClassVar[str] = "discrete"
    """The testbed's name: its seeds' purposes start with it (``minigrid/evaluation``)."""
    prefix: ClassVar[str] = "part"
    """The metrics' name of a part (``room``: ``room0``, ``room1``, ...)."""
    packages: ClassVar[tuple[str, ...]] = ("minigrid",)
    """The testbed's own distributions whose versions shape its artefacts (their key)."""
    family: ClassVar[PPOFamily] = PPO_FAMILY
    """The agent (PPO, or PPO with RND: :data:`~forgetting_bench.agents.families.RND_FAMILY`)."""
    part0_is_task: ClassVar[bool] = True
    """Part 0's own goal is the whole task's success (Montezuma's Room 1 key); otherwise
    :meth:`task_success` measures the task (MiniGrid's goal from room 0, BabyAI's box)."""

    def __post_init__(self) -> None:
        require_positive(self, "width", "depth", "n_envs", "n_steps", "steps", "eval_every",
                         "eval_episodes", "probe_states", "threads")  # fmt: skip
        require_whole_rollouts(self)
        require_choices(self)

    @property
    @abstractmethod
    def parts(self) -> tuple[str, ...]:
        """What each part is, in order (part 0 is where fine-tuning's episodes start)."""

    @property
    @abstractmethod
    def far(self) -> tuple[int, ...]:
        """The FAR parts: those π_pre knows and fine-tuning reaches late."""

    @abstractmethod
    def pretrain(self, seed: int) -> Path:
        """The cached artefact of π_pre (:data:`ARTEFACT_FILES`), built if not whole."""

    @abstractmethod
    def training_env(self) -> VecEnv:
        """The vectorised env fine-tuning trains on (episodes starting where the task does)."""

    @abstractmethod
    def part_success(
        self, model: Any, seed: int, trained_on: np.ndarray | None = None
    ) -> list[float]:
        """Each part's success (its own goal, from its start) under the stochastic policy of
        ``model``, on episodes drawn from ``seed`` (the same for every call with one seed).
        ``trained_on``: the states π_pre was trained on; a testbed whose evaluation starts could
        repeat them (BabyAI's, from its expert's episodes) draws none of those."""

    def task_success(self, model: Any, seed: int, trained_on: np.ndarray | None = None) -> float:
        """The whole task's success from its start, where part 0's is not it
        (``trained_on`` as for :meth:`part_success`)."""
        raise NotImplementedError(f"{self.testbed}: part 0's success is the task's")

    @abstractmethod
    def resolved(self) -> dict[str, Any]:
        """What the config stands for (its layout, rooms, expert), its parts and the agent,
        recorded in each cell's ``config.json``."""

    def check(self, method: MethodConfig) -> None:
        """Refuse, when the matrix is read, a method the cell cannot run."""
        require(
            not method.from_play,
            f"method {method.name!r} learns from play data, which testbed {self.testbed!r} has "
            "none of",
        )
        self.family.check("ppo", method)
        require(
            method.train_last is None or method.train_last <= self.depth + 1,
            f"invalid train_last={method.train_last} for method {method.name!r}; valid: 1 .. "
            f"{self.depth + 1} (the policy's layers: depth={self.depth}, and its output layer)",
        )

    def hyperparameters(self) -> dict[str, Any]:
        """The agent's hyperparameters here, over :attr:`family`'s (:data:`PPO_SETTINGS`)."""
        return PPO_SETTINGS

    def settings(self, method: MethodConfig, seed: int) -> dict[str, Any]:
        """The agent's keyword arguments (:meth:`hyperparameters`, the rollout, the
        network)."""
        return self.family.settings(
            method, seed=seed, n_steps=self.n_steps, **self.hyperparameters(),
            policy_kwargs=self.policy_kwargs(),
        )  # fmt: skip

    def policy_kwargs(self) -> dict[str, Any]:
        """The policy's keyword arguments: ``depth`` layers of ``width`` on its features."""
        return dict(net_arch=[self.width] * self.depth)

    def describe_parts(self) -> dict[str, Any]:
        """The parts as a cell's ``config.json`` records them (``resolved.parts``): what its
        ``<prefix><k>`` columns are, read later without the code (the report makes the config
        from the cell's parameters instead)."""
        return {"prefix": self.prefix, "names": list(self.parts), "far": list(self.far)}


def cached_artefact(
    config: DiscreteConfig,
    seed: int,
    fields: tuple[str, ...],
    code: tuple[str, ...],
    build: Callable[[dict[str, Any], Path], None],
) -> Path:
    """The artefact of π_pre for ``config`` and ``seed`` in the cache (:func:`cache_dir`),
    ``build(key_inputs, staging)`` writing :data:`ARTEFACT_FILES` if it is not whole. Its key
    hashes the config's ``fields``, the seed, its hyperparameters, the fingerprint of
    :data:`CODE` and the testbed's ``code``, and the versions of :data:`PACKAGES` and the
    testbed's ``packages``."""
    inputs = {
        "config": {name: getattr(config, name) for name in fields},
        "seed": seed, "ppo": config.hyperparameters(), "code": code_fingerprint(*CODE, *code),
        "packages": package_versions(*PACKAGES, *config.packages),
    }  # fmt: skip
    key = f"{config.testbed}-{content_key(inputs)}"
    return cached_build(
        cache_dir(), key, ARTEFACT_FILES, lambda out: build(inputs, out), "pre-trained agent"
    )


def vector_env(make: Callable[[], gym.Env], n_envs: int) -> VecEnv:
    """``n_envs`` copies of ``make()``, each in SB3's ``Monitor``."""
    return make_vec_env(make, n_envs=n_envs)


def success_rate(model: Any, episodes: Iterable[tuple[gym.Env, np.ndarray]]) -> float:
    """The fraction of ``episodes`` (an env just reset or restored, and its observation; each
    taken from the iterable once the one before has been played) that the stochastic policy of
    ``model`` plays to ``info["success"]`` (a ``Discrete`` action is stepped as an ``int``)."""
    solved = played = 0
    with acting(model) as act:
        for env, obs in episodes:
            done, info = False, {}
            while not done:
                action = act(obs, False)
                action = action.item() if action.ndim == 0 else action
                obs, _, terminated, truncated, info = env.step(action)
                done = terminated or truncated
            solved += bool(info.get("success"))
            played += 1
    return solved / played


def seeded_starts(
    env: gym.Env, seed: int, purpose: str, n: int
) -> Iterator[tuple[gym.Env, np.ndarray]]:
    """``n`` episodes of ``env`` for :func:`success_rate`, episode ``i`` reset with the seed
    of ``(seed, purpose, i)``."""
    return ((env, env.reset(seed=derive_seed(seed, purpose, i))[0]) for i in range(n))


def fresh_agent(config: DiscreteConfig, seed: int, policy: str, env: VecEnv, purpose: str) -> Any:
    """A new agent of ``config.family`` (``policy``: SB3's name) on ``env`` with the settings
    fine-tuning has, seeded from ``(seed, "<testbed>/<purpose>")``, logging nowhere: what a
    π_pre is made from."""
    settings = config.settings(registry.methods["finetune"].configure("finetune", {}), seed)
    settings["seed"] = derive_seed(seed, f"{config.testbed}/{purpose}") % 2**32
    return config.family.new(policy, env, **settings)


def pretrain_rl(
    config: DiscreteConfig,
    seed: int,
    inputs: dict[str, Any],
    out: Path,
    policy: str,
    env: VecEnv,
    retain_on: gym.Env,
    dtype: Any = np.float32,
) -> None:
    """Write the artefact (:data:`ARTEFACT_FILES`) of a π_pre learnt by RL: a fresh agent of
    ``config.family`` (``policy``: SB3's name) trained on ``env`` for ``config.pretrain_steps``;
    then ``config.retained_states`` and ``config.probe_states`` states it visits on
    ``retain_on`` (as ``dtype``, split by :func:`probe_side`), with its sampled actions;
    ``summary.json`` has each part's success and the key's ``inputs``."""
    start = time.perf_counter()
    testbed = config.testbed
    model = fresh_agent(config, seed, policy, env, "pretrain")
    steps = config.pretrain_steps  # type: ignore[attr-defined]
    if steps:
        config.family.learn(model, steps, derive_seed(seed, f"{testbed}/pretrain-episodes"), True)
    model.save(out / "model.zip")
    (observations, actions), (probes, probe_actions) = visit(
        model, retain_on, config.retained_states, config.probe_states,  # type: ignore[attr-defined]
        lambda i: derive_seed(seed, f"{testbed}/retained-episodes", i),
        derive_seed(seed, f"{testbed}/probe-side"), dtype,
    )  # fmt: skip
    np.savez(
        out / "states.npz", observations=observations, actions=actions,
        probe_observations=probes, probe_actions=probe_actions,
    )  # fmt: skip
    parts = config.part_success(model, derive_seed(seed, f"{testbed}/pretrain-evaluation"))
    atomic_write_json(out / "summary.json", {
        "parts": parts, "wall_seconds": round(time.perf_counter() - start, 1),
        "key": content_key(inputs), "key_inputs": inputs,
    })  # fmt: skip


def probe_side(observations: np.ndarray, seed: int) -> np.ndarray:
    """Whether each state is a probe state: the keyed hash (BLAKE2b, keyed by ``seed``) of its
    content falls in the lowest :data:`PROBE_SHARE` of its range. A state and its every copy
    fall on one side, so a probe state is never a retained one, however often π_pre visits it
    (in MiniGrid's far rooms 10,000 visits hold every state many times)."""
    key = seed.to_bytes(8, "little")
    cut = round(PROBE_SHARE * 2**16)
    return np.array([
        int.from_bytes(hashlib.blake2b(o.tobytes(), digest_size=2, key=key).digest()) < cut
        for o in observations
    ], dtype=bool)  # fmt: skip


def visit(
    model: Any, env: gym.Env, n: int, n_probe: int, episode_seed: Callable[[int], int],
    side_seed: int, dtype: Any = np.float32,
) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:  # fmt: skip
    """``n`` retained and ``n_probe`` probe states (:func:`probe_side` of ``side_seed``) that
    the stochastic policy of ``model`` visits on ``env`` (episode ``i`` seeded
    ``episode_seed(i)``), as ``dtype``, each with its sampled action there."""
    sides: tuple[tuple[list, list], ...] = (([], []), ([], []))
    wanted, episode = (n, n_probe), 0

    def wanting() -> bool:
        return any(len(states) < k for (states, _), k in zip(sides, wanted, strict=True))

    while wanting():
        if episode >= 100 * (n + n_probe):
            raise RuntimeError(
                f"π_pre visited {len(sides[1][0])} of {n_probe} probe states in {episode} episodes"
            )
        obs, _ = env.reset(seed=episode_seed(episode))
        done = False
        while not done and wanting():
            action = int(model.predict(obs, deterministic=False)[0])
            state = np.asarray(obs, dtype)
            side = int(probe_side(state[None], side_seed)[0])
            if len(sides[side][0]) < wanted[side]:
                sides[side][0].append(state)
                sides[side][1].append(action)
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
        episode += 1
    return tuple(  # type: ignore[return-value]
        (np.asarray(o, dtype), np.asarray(a, np.int64)) for o, a in sides
    )


def sampled_actions(model: Any, observations: np.ndarray, seed: int) -> np.ndarray:
    """π's sampled action at each of ``observations`` (its stochastic policy), drawn from
    ``seed``."""
    with torch.no_grad():
        logits = model.policy.get_distribution(torch.as_tensor(observations)).distribution.logits
        probabilities = torch.softmax(logits, dim=-1).numpy().astype(np.float64)
    rng = np.random.default_rng(seed)
    cumulative = probabilities.cumsum(axis=1)
    draws = rng.random((len(observations), 1)) * cumulative[:, -1:]
    return (draws > cumulative).sum(axis=1).astype(np.int64)


def behavioural_cloning(
    policy, observations: np.ndarray, actions: np.ndarray, epochs: int, seed: int
) -> float:
    """Fit an SB3 categorical policy to ``actions`` at ``observations`` by negative
    log-likelihood (Adam, lr 1e-3, minibatches of :data:`BC_BATCH`, reshuffled every epoch from
    ``seed``); the last epoch's mean loss (nats)."""
    obs, target = torch.as_tensor(observations), torch.as_tensor(actions)
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
    generator = torch.Generator().manual_seed(seed % 2**63)
    mean = float("nan")
    for _ in range(epochs):
        order, losses = torch.randperm(len(obs), generator=generator), []
        for i in range(0, len(obs), BC_BATCH):
            batch = order[i : i + BC_BATCH]
            loss = -policy.get_distribution(obs[batch]).log_prob(target[batch]).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append(loss.item())
        mean = float(np.mean(losses))
    return mean


def check(config: DiscreteConfig, method: MethodConfig) -> None:
    """Refuse, when the matrix is read, a method the cell cannot run (its config's ``check``)."""
    config.check(method)


def resolved(config: DiscreteConfig) -> dict[str, Any]:
    """What the cell's config stands for, recorded in its ``config.json``."""
    return config.resolved()


def resolved_agent(config: DiscreteConfig) -> dict[str, Any]:
    """The agent's algorithm and hyperparameters, for a cell's ``config.json``."""
    family = config.family
    return {
        "algorithm": family.algorithm.__name__,
        "hyperparameters": {**family.hyperparameters, **config.hyperparameters()},
    }


def run_discrete(
    config: DiscreteConfig, seed: int, method: MethodConfig, work_dir: Path | None = None
) -> RunResult:
    """Fine-tune π_pre (or, for ``scratch``, a fresh agent) with ``method``, evaluating every
    part along the way (module docstring); ``config.threads`` torch threads (the caller's
    count is restored on return). A method the cell cannot run is refused first."""
    config.check(method)
    with torch_threads(config.threads):
        return _run(config, seed, method, work_dir)


class FineTuning:
    """One run's agent: π_pre and its retained states from the artefact, the method's agent."""

    def __init__(self, config: DiscreteConfig, seed: int, method: MethodConfig) -> None:
        self.config, self.seed, self.method = config, seed, method
        artefact = config.pretrain(seed)
        states = np.load(artefact / "states.npz")
        summary = json.loads((artefact / "summary.json").read_text(encoding="utf-8"))
        self.pretrained_parts: list[float] = summary["parts"]
        observations = torch.as_tensor(states["observations"])
        experts = states.get("expert_actions")
        self.data = PretrainData(
            observations, torch.as_tensor(experts) if experts is not None else None
        )
        self.settings = config.settings(method, seed)
        self.env = config.training_env()
        self.pretrained = config.family.load(artefact / "model.zip", self.env, **self.settings)
        self.prior = copy.deepcopy(self.pretrained.policy)  # π_pre, before anything changes it
        self.probe_observations = torch.as_tensor(states["probe_observations"])
        self.probe_actions = {"prior_loglik": torch.as_tensor(states["probe_actions"])}
        if "probe_expert_actions" in states:
            self.probe_actions["expert_loglik"] = torch.as_tensor(states["probe_expert_actions"])

    def start(self) -> None:
        model = self.pretrained
        if self.method.from_scratch:
            model = self.config.family.new(type(model.policy), self.env, **self.settings)
        family = self.config.family
        self.model = family.start(model, self.method, self.data, None, (), seed=self.seed)

    def resume(self, directory: Path) -> None:
        self.model = self.config.family.resume(directory, self.env, self.method, seed=self.seed)

    def evaluate(self, step: int) -> dict[str, Any]:
        config, model = self.config, self.model
        seed = derive_seed(self.seed, f"{config.testbed}/evaluation")
        trained_on = self.data.observations.numpy()
        parts = config.part_success(model, seed, trained_on)
        close = [s for k, s in enumerate(parts) if k not in config.far]
        task = parts[0] if config.part0_is_task else config.task_success(model, seed, trained_on)
        row = {"step": step, **{f"{config.prefix}{k}": s for k, s in enumerate(parts)}}
        row |= {"success": task, "close": float(np.mean(close)) if close else np.nan,
                "far": float(np.mean([parts[k] for k in config.far]))}  # fmt: skip
        obs = self.probe_observations
        for name, actions in self.probe_actions.items():
            row[name] = float(config.family.log_likelihood(model.policy, obs, actions).mean())
        network = config.family.policy_network
        row["kl_prior"] = kl_from_prior(
            network(self.prior), network(model.policy), obs, sb3_dist_params
        )
        return row


def _run(
    config: DiscreteConfig, seed: int, method: MethodConfig, work_dir: Path | None
) -> RunResult:
    torch.manual_seed(seed)
    run = FineTuning(config, seed, method)
    record, first = start_or_resume(run.start, run.resume, work_dir, config.eval_every)
    model = run.model
    if work_dir is not None:
        model.set_logger(make_logger(work_dir / SB3_LOG))
    for step in range(first, config.steps + 1, config.eval_every):
        if step > 0:
            index = step // config.eval_every
            chunk = derive_seed(seed, f"{config.testbed}/training-episode", index)
            config.family.learn(model, config.eval_every, chunk, first=step == config.eval_every)
        # Its stochastic actions on generators of its own: training does not depend on it.
        with own_generators(derive_seed(seed, f"{config.testbed}/evaluation-actions", step)):
            row = run.evaluate(step)
        record.add(row, None)
        if work_dir is None:
            continue
        for key, value in row.items():
            if key != "step":
                model.logger.record(f"eval/{key}", value)
        model.logger.dump(step)
        write_progress(work_dir, step=step, steps=config.steps, success=row["success"],
                       pretrained=row["far"])  # fmt: skip
        if step < config.steps:
            with Checkpoints(work_dir / CHECKPOINTS).write(step) as directory:
                config.family.save(model, directory)
                record.save(directory)
    model.logger.close()  # its files, now rather than at garbage collection
    metrics = pd.DataFrame(record.rows)
    return RunResult(
        metrics=metrics,
        summary=_summary(metrics, config, run.pretrained_parts),
        arrays={"probe_observations": run.probe_observations.numpy()},
    )


def _summary(metrics: pd.DataFrame, config: DiscreteConfig, pretrained: list[float]) -> dict:
    """Final and mean success of the whole task, CLOSE and FAR; per part its success after
    pre-training (the artefact's evaluation) and mean, and for FAR parts (and FAR's mean) the
    forgetting measures (:func:`~forgetting_bench.metrics.forgetting.forgetting`)."""
    summary = {}
    for column in ("success", "close", "far"):
        summary[f"{column}_final"] = float(metrics[column].iloc[-1])
        summary[f"{column}_mean"] = float(metrics[column].mean())
    for k in range(len(config.parts)):
        column = f"{config.prefix}{k}"
        summary[f"{column}_pretrained"] = pretrained[k]
        summary[f"{column}_mean"] = float(metrics[column].mean())
        if k in config.far:
            drop = forgetting(metrics["step"], metrics[column]).as_dict()
            summary |= {f"{column}_{key}": value for key, value in drop.items()}
    drop = forgetting(metrics["step"], metrics["far"]).as_dict()
    return summary | {f"far_{key}": value for key, value in drop.items()}


def discrete_testbed(
    config: type[DiscreteConfig], description: str, heading: str, intro: str,
    scratch_ignores: frozenset[str], part: str = "part", **kwargs: Any,
) -> Testbed:  # fmt: skip
    """A discrete testbed as the matrix runner sees it: :func:`run_discrete` on ``config``'s
    cells (resumable), their checks and ``config.json``, and the report's section (``heading``,
    ``intro``, the scratch reference's ``scratch_ignores``, what a ``part`` is called)."""
    from forgetting_bench.testbeds import Testbed
    from forgetting_bench.testbeds.discrete_report import Section

    section = Section(config.testbed, config, heading, intro, scratch_ignores, part=part)
    return Testbed(
        description, config, run_discrete, resumable=True, resolve=resolved, check=check,
        report=section, **kwargs,
    )  # fmt: skip

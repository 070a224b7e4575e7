"""One MiniGrid state-coverage run (FPC's Montezuma setting at CPU scale, SPEC §1.4): a matrix
cell of testbed ``minigrid``.

PPO (:data:`~forgetting_bench.agents.families.PPO_FAMILY`, SB3's categorical MLP policy) is
pre-trained on :class:`~.env.MultiRoomCoverageEnv` with episodes starting only in the last
``far_rooms`` rooms (FAR), then fine-tuned with episodes starting in room 0, whose rooms before
the far ones (CLOSE) it has never seen. The pre-trained agent and the states it visits in the
far rooms (what BC and EWC retain, and the probes' states) are a cached artefact
(:func:`pretrain`), shared by every cell of the same pre-training and seed.

Every ``eval_every`` steps the run records (``metrics.csv``) each room's success, from
``eval_episodes`` episodes of the stochastic policy starting in that room (``room<k>``; the
same episode seeds at every evaluation point): ``success`` is room 0's (the whole task),
``close`` and ``far`` the means over CLOSE and FAR rooms; and, on the retained far-room states,
``prior_loglik`` (mean log π_θ of π_pre's own actions) and ``kl_prior`` (KL(π_pre ‖ π_θ)).

PPO's settings are the MiniGrid ones of ``rl-starter-files`` (torch-ac): Adam lr 1e-3, 4 epochs
of minibatches of 256, γ 0.99, λ 0.95, clip 0.2, entropy 0.01, value coefficient 0.5, gradient
norm 0.5, rollouts of ``n_steps`` per env over ``n_envs`` envs (their 16 × 128 frames; ours
8 × 128 by default).
"""

from __future__ import annotations

import copy
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
import torch
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger

from forgetting_bench import registry
from forgetting_bench.agents.families import PPO_FAMILY
from forgetting_bench.agents.regularised import RegularisedAlgorithm
from forgetting_bench.agents.sb3_logging import make_logger
from forgetting_bench.config import require
from forgetting_bench.methods import MethodConfig
from forgetting_bench.metrics.forgetting import forgetting
from forgetting_bench.metrics.probes import kl_from_prior
from forgetting_bench.provenance import code_fingerprint, package_versions
from forgetting_bench.regularisers.base import PretrainData
from forgetting_bench.regularisers.functional import sb3_dist_params
from forgetting_bench.runs.checkpoints import Checkpoints
from forgetting_bench.runs.result import RunResult
from forgetting_bench.runs.resume import Record, resume
from forgetting_bench.runs.rundir import CHECKPOINTS, SB3_LOG, write_progress
from forgetting_bench.seeding import derive_seed
from forgetting_bench.storage import atomic_write_json, cache_dir, cached_build, content_key
from forgetting_bench.testbeds.minigrid.env import MultiRoomCoverageEnv

PPO_SETTINGS = dict(
    learning_rate=1e-3, batch_size=256, n_epochs=4, gamma=0.99, gae_lambda=0.95,
    clip_range=0.2, ent_coef=0.01, vf_coef=0.5, max_grad_norm=0.5,
)  # fmt: skip
"""PPO's hyperparameters here (module docstring), over the family's."""

CODE = ("agents", "regularisers/base.py", "regularisers/functional.py", "seeding.py",
        "testbeds/minigrid/env.py", "testbeds/minigrid/run.py")  # fmt: skip
"""The package code a pre-trained artefact depends on (its key has their fingerprint)."""

PACKAGES = ("gymnasium", "minigrid", "numpy", "stable-baselines3", "torch")
FILES = ("model.zip", "states.npz", "summary.json")

SCRATCH_IGNORES = frozenset({"pretrain_steps", "retained_states", "probe_states"})
"""The parameters a ``scratch`` run's success does not depend on (its forward-transfer
reference is the scratch run that differs from a setting only in these)."""


@dataclass(frozen=True)
class MiniGridConfig:
    """A fine-tuning run on a MultiRoomCoverage layout (module docstring)."""

    rooms: int = 4
    """Rooms in the chain; the goal is in the last."""
    room_size: int = 6
    """The largest side of a room, walls included (MiniGrid's MultiRoom-S6)."""
    layout_seed: int = 0
    """The seed of the layout (the same for every run seed: seeds vary the agent)."""
    far_rooms: int = 2
    """FAR: the last ``far_rooms`` rooms, where pre-training episodes start."""
    observation: Literal["pose", "view"] = "pose"
    """``pose`` (the agent's cell, direction and the doors) or ``view`` (MiniGrid's egocentric
    view): :mod:`.env`."""
    steps_per_room: int = 20
    """The time limit is this many steps per room (MiniGrid's MultiRoom: 20)."""
    width: int = 64
    """Width of the policy's and the value function's MLP."""
    depth: int = 2
    """Hidden layers of each MLP."""
    n_envs: int = 8
    """Environments PPO collects a rollout from."""
    n_steps: int = 128
    """Steps per environment per rollout."""
    pretrain_steps: int = 122_880
    """PPO pre-training steps from the far rooms."""
    steps: int = 307_200
    """Fine-tuning environment steps (all environments together)."""
    eval_every: int = 20_480
    """Steps between evaluation points: a multiple of a rollout (n_envs × n_steps)."""
    eval_episodes: int = 20
    """Episodes per room per evaluation (and for pre-training's summary)."""
    retained_states: int = 10_000
    """Far-room states of π_pre kept for BC and EWC (visited by π_pre after pre-training)."""
    probe_states: int = 512
    """Of those, the states the probes (log-likelihood, KL) run on."""
    threads: int = 1
    """Torch threads of the run (part of the computation: fixed by the cell)."""

    def __post_init__(self) -> None:
        for name in ("rooms", "room_size", "far_rooms", "steps_per_room", "width", "depth",
                     "n_envs", "n_steps", "steps", "eval_every", "eval_episodes",
                     "retained_states", "probe_states", "threads"):  # fmt: skip
            value = getattr(self, name)
            require(value >= 1, f"invalid {name}={value!r}; valid: >= 1")
        require(self.rooms >= 2, f"invalid rooms={self.rooms}; valid: >= 2")
        require(self.room_size >= 4, f"invalid room_size={self.room_size}; valid: >= 4")
        require(
            self.far_rooms < self.rooms,
            f"invalid far_rooms={self.far_rooms}; valid: 1 .. {self.rooms - 1} (rooms - 1: "
            "room 0 is where fine-tuning starts)",
        )
        rollout = self.n_envs * self.n_steps
        require(
            self.eval_every % rollout == 0,
            f"invalid eval_every={self.eval_every}; valid: a multiple of n_envs × n_steps = "
            f"{rollout} (a rollout must end where an evaluation begins)",
        )
        require(
            self.steps % self.eval_every == 0,
            f"invalid steps={self.steps}; valid: a multiple of eval_every={self.eval_every}",
        )
        require(self.pretrain_steps >= 0, f"invalid pretrain_steps={self.pretrain_steps}")
        require(
            self.probe_states <= self.retained_states,
            f"invalid probe_states={self.probe_states}; valid: <= retained_states="
            f"{self.retained_states}",
        )
        self.make_env()  # the layout must fit the grid

    @property
    def far(self) -> tuple[int, ...]:
        return tuple(range(self.rooms - self.far_rooms, self.rooms))

    def make_env(self, start_rooms: tuple[int, ...] = (0,)) -> MultiRoomCoverageEnv:
        return MultiRoomCoverageEnv(
            rooms=self.rooms, room_size=self.room_size, layout_seed=self.layout_seed,
            start_rooms=start_rooms, observation=self.observation,
            max_steps=self.steps_per_room * self.rooms,
        )  # fmt: skip

    def settings(self, method: MethodConfig, seed: int) -> dict[str, Any]:
        """The agent's keyword arguments (PPO's here, the rollout, the network)."""
        return PPO_FAMILY.settings(
            method, seed=seed, n_steps=self.n_steps, **PPO_SETTINGS,
            policy_kwargs=dict(net_arch=[self.width] * self.depth),
        )  # fmt: skip


def training_env(config: MiniGridConfig, start_rooms: tuple[int, ...]):
    """The vectorised training env (``n_envs`` copies, each in SB3's ``Monitor``)."""
    return make_vec_env(lambda: config.make_env(start_rooms), n_envs=config.n_envs)


# ---- pre-training -------------------------------------------------------------------------


PRETRAIN_FIELDS = ("rooms", "room_size", "layout_seed", "far_rooms", "observation",
                   "steps_per_room", "width", "depth", "n_envs", "n_steps", "pretrain_steps",
                   "eval_episodes", "retained_states")  # fmt: skip
"""The config fields that shape the pre-trained artefact (its key)."""


def pretrain_key_inputs(config: MiniGridConfig, seed: int) -> dict[str, Any]:
    return {
        "config": {name: getattr(config, name) for name in PRETRAIN_FIELDS},
        "seed": seed, "ppo": PPO_SETTINGS,
        "code": code_fingerprint(*CODE), "packages": package_versions(*PACKAGES),
    }  # fmt: skip


def pretrain(config: MiniGridConfig, seed: int, cache: Path | None = None) -> Path:
    """The cached pre-training of ``config`` and ``seed`` (built now if not whole): a directory
    with ``model.zip`` (π_pre), ``states.npz`` (``observations`` and π_pre's sampled
    ``actions`` at ``retained_states`` far-room states) and ``summary.json`` (each room's
    success of π_pre, the wall time, the key's inputs)."""
    inputs = pretrain_key_inputs(config, seed)
    cache = Path(cache) if cache is not None else cache_dir()
    key = "minigrid-" + content_key(inputs)
    return cached_build(
        cache, key, FILES, lambda out: _build(config, seed, inputs, out), "pre-trained agent"
    )


def _build(config: MiniGridConfig, seed: int, inputs: dict[str, Any], out: Path) -> None:
    start = time.perf_counter()
    settings = config.settings(registry.methods["finetune"].configure("finetune", {}), seed)
    model = PPO_FAMILY.new(
        "MlpPolicy", training_env(config, config.far),
        **{**settings, "seed": derive_seed(seed, "minigrid/pretrain") % 2**32},
    )  # fmt: skip
    model.set_logger(Logger(None, []))
    if config.pretrain_steps:
        episodes = derive_seed(seed, "minigrid/pretrain-episodes")
        PPO_FAMILY.learn(model, config.pretrain_steps, episodes, first=True)
    model.save(out / "model.zip")
    observations, actions = _visit(model, config, seed)
    np.savez(out / "states.npz", observations=observations, actions=actions)
    rooms = room_success(model, config, derive_seed(seed, "minigrid/pretrain-evaluation"))
    atomic_write_json(out / "summary.json", {
        "rooms": rooms, "wall_seconds": round(time.perf_counter() - start, 1),
        "key": content_key(inputs), "key_inputs": inputs,
    })  # fmt: skip


def _visit(
    model: RegularisedAlgorithm, config: MiniGridConfig, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """``retained_states`` states π_pre visits from far-room starts, with its sampled actions."""
    env = config.make_env(config.far)
    observations, actions = [], []
    episode = 0
    while len(observations) < config.retained_states:
        obs, _ = env.reset(seed=derive_seed(seed, "minigrid/retained-episodes", episode))
        done = False
        while not done and len(observations) < config.retained_states:
            action = int(model.predict(obs, deterministic=False)[0])
            observations.append(obs)
            actions.append(action)
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
        episode += 1
    return np.asarray(observations, np.float32), np.asarray(actions, np.int64)


def room_success(model, config: MiniGridConfig, seed: int) -> list[float]:
    """Each room's success: the fraction of ``eval_episodes`` episodes of the stochastic policy
    starting in it that reach the goal (episode ``i`` of room ``k`` seeded from ``(seed, k, i)``,
    so every call with one seed plays the same starts)."""
    success = []
    for k in range(config.rooms):
        env = config.make_env((k,))
        solved = 0
        for i in range(config.eval_episodes):
            obs, _ = env.reset(seed=derive_seed(seed, f"minigrid/room{k}", i))
            done, info = False, {}
            while not done:
                obs, _, terminated, truncated, info = env.step(
                    int(model.predict(obs, deterministic=False)[0])
                )
                done = terminated or truncated
            solved += bool(info.get("success"))
        success.append(solved / config.eval_episodes)
    return success


# ---- fine-tuning --------------------------------------------------------------------------


def check(config: MiniGridConfig, method: MethodConfig) -> None:
    """Refuse, when the matrix is read, a method this testbed cannot run."""
    require(
        not method.from_play,
        f"method {method.name!r} learns from play data, which testbed 'minigrid' has none of",
    )
    PPO_FAMILY.check("ppo", method)
    require(
        method.train_last is None or method.train_last <= config.depth + 1,
        f"invalid train_last={method.train_last} for method {method.name!r}; valid: 1 .. "
        f"{config.depth + 1} (the policy's layers: depth={config.depth}, and its output layer)",
    )


def resolved(config: MiniGridConfig) -> dict[str, Any]:
    """The layout the config stands for (rooms' corners and sizes, doors, the goal's cell) and
    the agent's algorithm and hyperparameters, recorded in each cell's ``config.json``."""
    env = config.make_env()
    return {
        "layout": {
            "rooms": [{"top": [int(v) for v in r.top], "size": [int(v) for v in r.size]}
                      for r in env.rooms],
            "goal": [int(v) for v in env.goal_pos], "far": list(config.far),
        },
        "agent": {"algorithm": PPO_FAMILY.algorithm.__name__,
                  "hyperparameters": {**PPO_FAMILY.hyperparameters, **PPO_SETTINGS}},
    }  # fmt: skip


def run_minigrid(
    config: MiniGridConfig, seed: int, method: MethodConfig, work_dir: Path | None = None
) -> RunResult:
    """Fine-tune π_pre (or, for ``scratch``, a fresh agent) from room 0 with ``method``,
    evaluating every room along the way; with ``work_dir``, log, report progress and
    checkpoint at every evaluation point, and resume from the newest whole checkpoint (the
    chunk between two evaluation points starts from episodes seeded ``(seed, chunk)``, so a
    resumed run equals an uninterrupted one)."""
    check(config, method)
    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        return _run(config, seed, method, work_dir)
    finally:
        torch.set_num_threads(threads)


class FineTuning:
    """One run's agent: π_pre and its retained states from the cache, the method's agent."""

    def __init__(self, config: MiniGridConfig, seed: int, method: MethodConfig) -> None:
        self.config, self.seed, self.method = config, seed, method
        artefact = pretrain(config, seed)
        states = np.load(artefact / "states.npz")
        self.retained = torch.as_tensor(states["observations"])
        self.settings = config.settings(method, seed)
        self.env = training_env(config, (0,))
        self.pretrained = PPO_FAMILY.load(artefact / "model.zip", self.env, **self.settings)
        self.prior = copy.deepcopy(self.pretrained.policy)  # π_pre, before anything changes it
        rng = np.random.default_rng(derive_seed(seed, "minigrid/probe-states"))
        keep = np.sort(rng.choice(len(self.retained), config.probe_states, replace=False))
        self.probe_observations = self.retained[keep]
        self.probe_actions = torch.as_tensor(states["actions"][keep])
        summary = json.loads((artefact / "summary.json").read_text(encoding="utf-8"))
        self.pretrained_rooms: list[float] = summary["rooms"]

    def start(self) -> None:
        model = self.pretrained
        if self.method.from_scratch:
            model = PPO_FAMILY.new(type(model.policy), self.env, **self.settings)
        self.model = PPO_FAMILY.start(model, self.method, PretrainData(self.retained), None, ())

    def resume(self, directory: Path) -> None:
        self.model = PPO_FAMILY.resume(directory, self.env, self.method)

    def evaluate(self, step: int) -> dict[str, Any]:
        config, model = self.config, self.model
        rooms = room_success(model, config, derive_seed(self.seed, "minigrid/evaluation"))
        close = [s for k, s in enumerate(rooms) if k not in config.far]
        row = {"step": step, **{f"room{k}": s for k, s in enumerate(rooms)}}
        row |= {"success": rooms[0], "close": float(np.mean(close)),
                "far": float(np.mean([rooms[k] for k in config.far]))}  # fmt: skip
        obs = self.probe_observations
        loglik = PPO_FAMILY.log_likelihood(model.policy, obs, self.probe_actions)
        row["prior_loglik"] = float(loglik.mean())
        row["kl_prior"] = kl_from_prior(
            PPO_FAMILY.policy_network(self.prior), PPO_FAMILY.policy_network(model.policy), obs,
            sb3_dist_params,
        )  # fmt: skip
        return row


def _run(
    config: MiniGridConfig, seed: int, method: MethodConfig, work_dir: Path | None
) -> RunResult:
    torch.manual_seed(seed)
    run = FineTuning(config, seed, method)
    resumed = resume(run.resume, work_dir, config.eval_every) if work_dir is not None else None
    if resumed is None:
        run.start()
        record, first = Record(), 0
        if work_dir is not None:
            shutil.rmtree(work_dir / SB3_LOG, ignore_errors=True)
    else:
        record, first = resumed
    model = run.model
    model.set_logger(make_logger(work_dir / SB3_LOG) if work_dir is not None else Logger(None, []))
    for step in range(first, config.steps + 1, config.eval_every):
        if step > 0:
            chunk = derive_seed(seed, "minigrid/training-episode", step // config.eval_every)
            PPO_FAMILY.learn(model, config.eval_every, chunk, first=step == config.eval_every)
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
                PPO_FAMILY.save(model, directory)
                record.save(directory)
    metrics = pd.DataFrame(record.rows)
    return RunResult(
        metrics=metrics,
        summary=_summary(metrics, config, run.pretrained_rooms),
        arrays={"probe_observations": run.probe_observations.numpy()},
    )


def _summary(metrics: pd.DataFrame, config: MiniGridConfig, pretrained: list[float]) -> dict:
    summary = {}
    for column in ("success", "close", "far"):
        summary[f"{column}_final"] = float(metrics[column].iloc[-1])
        summary[f"{column}_mean"] = float(metrics[column].mean())
    for k in range(config.rooms):
        column = f"room{k}"
        summary[f"{column}_pretrained"] = pretrained[k]
        summary[f"{column}_mean"] = float(metrics[column].mean())
        if k in config.far:
            drop = forgetting(metrics["step"], metrics[column]).as_dict()
            summary |= {f"{column}_{key}": value for key, value in drop.items()}
    drop = forgetting(metrics["step"], metrics["far"]).as_dict()
    return summary | {f"far_{key}": value for key, value in drop.items()}

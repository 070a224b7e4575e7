"""GAS with population-based training (issue 17): the schedule is searched, not set.

The GAS paper ("Growing Up Together", which extends Farquhar et al.'s growing action spaces of
2020) grows its action space under PBT (Jaderberg et al., 2017): each member of a population
trains with its own *frontier* (the level its mixture is at,
:func:`~forgetting_bench.gas.schedules.frontier_mixture`) and learning rate, and the paper ranks
its members by evaluation games (TrueSkill against archived members), not by their training
return. Every ``perturb_every`` evaluation chunks, once every member has reported there (Tune's
synchronous mode; Jaderberg et al., Appendix A.1), Ray Tune's
:class:`~ray.tune.schedulers.PopulationBasedTraining` has the members in the bottom quarter by
score copy a member of the top quarter (its weights, optimiser state and record, from its
checkpoint) and mutate its hyperparameters: the frontier moves one level up or down (or, with
probability 1/4, is drawn afresh), the learning rate is multiplied by 0.8 or 1.2 (or drawn
afresh, log-uniformly from 1e-4 to 1e-3). The score (:data:`SCORES`, method parameter
``score``) is by default the member's success at the finest level at the chunk's end, on
selection episodes apart from the evaluation's (``success``: our stand-in for the paper's
evaluation games, which are played with the full action space), or the mean return of its
training episodes in the chunk, at the levels it acts at (``return``: the score before issue
34, which favours a member that acts coarsely on a task that coarse actions solve fastest).
Every member starts at level 0 and the configured learning rate.

A cell of testbed ``gas`` with ``schedule = "pbt"`` runs such a population on Ray (a local
cluster of ``population`` CPUs is started if none is connected; each member a trial of one CPU
and ``threads`` torch threads) and records, at each evaluation point, the row of the member with
the best score there (its every-level success and its frontier: an evaluation the ranking did
not see, so not the largest of the members' noisy evaluations), and
``population_success``, the members' mean finest-level success. Every member trains ``steps``
steps, so the population's compute is ``population`` times a cell's. Tune keeps the experiment
in the run directory (``pbt/population``), and each member appends its reports to its own log
(``pbt/reports``), which the cell's rows are read from: a rerun after a kill restores the
experiment and finishes the members from their last checkpoints. The members' episodes and
evaluations are seeded from the cell's seed and their index, and the scheduler's draws (which
member to copy, the mutations, a resampled learning rate) from the cell's seed. Ranking the whole
population at once makes the copies independent of the order in which members report, so a PBT
cell run from the start reproduces step for step. (Asynchronously, a member that reports before
the others have is ranked among nobody: on a busy machine a population could go without a single
copy.) A cell resumed after a kill continues from the members' checkpoints with fresh scheduler
draws.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import os
import random
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from stable_baselines3.common.logger import Logger

from forgetting_bench.gas.schedules import Fixed
from forgetting_bench.methods import MethodConfig
from forgetting_bench.runs.generators import own_generators
from forgetting_bench.runs.result import RunResult
from forgetting_bench.runs.resume import Record
from forgetting_bench.seeding import derive_seed
from forgetting_bench.storage import atomic_write_text
from forgetting_bench.testbeds.discrete import seeded_starts, success_rate
from forgetting_bench.testbeds.gas.run import Cell, GASConfig, summary

MEMBER_PREFIX = "member"
"""A member's trial name and log: ``member<index>``."""

MEMBER = "member.json"
"""A member checkpoint's step and its record's rows (beside the agent's training state)."""

LR_RANGE = (1e-4, 1e-3)
"""Where a resampled learning rate is drawn from (log-uniformly)."""


def _finite(value: float) -> float:
    return 0.0 if np.isnan(value) else float(value)


SCORES: dict[str, Callable[[dict[str, Any]], float]] = {
    "success": lambda row: _finite(row["selection_success"]),
    "return": lambda row: _finite(row["return"]),
}
"""What ranks a member, from its metrics row at an evaluation point: ``success``, its success at
the finest level on selection episodes (:func:`selection_success`); ``return``, the mean return
of its training episodes in the chunk (0 where none ended)."""


def selection_success(cell: Cell, step: int) -> float:
    """The finest level's success of ``cell`` at ``step`` on ``eval_episodes`` episodes of
    their own (starts and actions seeded apart from the evaluation's): what the ``success``
    score ranks by. The cell's row is the best-ranked member's evaluation; ranked by that same
    evaluation, it would be the largest of the members' noisy estimates, biased upwards."""
    env = cell.eval_envs[-1]
    with own_generators(derive_seed(cell.seed, "gas/pbt/selection-actions", step)):
        starts = seeded_starts(env, cell.seed, "gas/pbt/selection", cell.config.eval_episodes)
        return success_rate(cell.model, starts)


def member_report(row: dict[str, Any], index: int, score: str) -> dict[str, Any]:
    """What member ``index`` reports to Tune (and appends to its log) for its metrics ``row``:
    ``score`` is the value PBT ranks it by (:data:`SCORES`)."""
    return {"score": SCORES[score](row), "step": row["step"], "member": index,
            "row": json.dumps(row)}  # fmt: skip


def _member(
    hyper: dict[str, Any], config: GASConfig, seed: int, keep: float, score: str, reports: str
) -> None:
    """One member of the population, as a Ray Tune function trainable, ranked by ``score``
    (:data:`SCORES`); each report is also appended to the member's own file in ``reports``."""
    from ray import tune

    torch.set_num_threads(config.threads)
    index = int(tune.get_context().get_trial_name().removeprefix(MEMBER_PREFIX))
    log = Path(reports) / f"{MEMBER_PREFIX}{index}.jsonl"
    member_seed = derive_seed(seed, "gas/pbt/member", index)
    levels = config.levels.levels
    frontier, lr = float(hyper["frontier"]), float(hyper["learning_rate"])
    cell = Cell(dataclasses.replace(config, learning_rate=lr), member_seed,
                Fixed(levels, keep, level=frontier))  # fmt: skip
    checkpoint = tune.get_checkpoint()
    if checkpoint is None:
        cell.start()
        record, step = Record(), 0
    else:
        with checkpoint.as_directory() as directory:
            cell.resume(Path(directory))
            state = json.loads((Path(directory) / MEMBER).read_text(encoding="utf-8"))
        record, step = Record(state["rows"]), int(state["step"])
        cell.growth.schedule = Fixed(levels, keep, level=frontier)  # this member's, mutated
    model = cell.model
    assert model is not None
    model.learning_rate = lr
    model._setup_lr_schedule()
    model.set_logger(Logger(None, []))
    while step <= config.steps:
        row = cell.advance(step) | {"learning_rate": lr, "member": index}
        if score == "success":
            row["selection_success"] = selection_success(cell, step)
        record.add(row, None)
        with tempfile.TemporaryDirectory() as directory:
            cell.save(Path(directory))
            state = {"step": step + config.eval_every, "rows": record.rows}
            atomic_write_text(Path(directory) / MEMBER, json.dumps(state))
            report = member_report(row, index, score)
            _append(log, report)
            tune.report(report, checkpoint=tune.Checkpoint.from_directory(directory))
        step += config.eval_every


def _append(log: Path, report: dict[str, Any]) -> None:
    """One line more in ``log``, on disk before the member goes on."""
    with open(log, "a", encoding="utf-8") as handle:
        handle.write(json.dumps(report) + "\n")
        handle.flush()
        os.fsync(handle.fileno())


def _reports(directory: Path) -> list[pd.DataFrame]:
    """Each member's reports, in the order it made them (``order``); a line torn by a kill is
    left out (the member reports that step again when it resumes)."""
    members = []
    for log in sorted(directory.glob(f"{MEMBER_PREFIX}*.jsonl")):
        rows = []
        for line in log.read_text(encoding="utf-8").splitlines():
            with contextlib.suppress(json.JSONDecodeError):
                rows.append(json.loads(line))
        members.append(pd.DataFrame(rows).assign(order=range(len(rows))))
    return members


def _log_uniform(draws: random.Random, low: float, high: float) -> float:
    return math.exp(draws.uniform(math.log(low), math.log(high)))


@contextlib.contextmanager
def _drawing_from(draws: random.Random) -> Iterator[None]:
    """Tune's PBT makes its draws (which member to copy, the mutations) with the functions of
    the ``random`` module, whose one generator other parts of Ray's driver also draw from, at
    times that depend on scheduling; while Tune runs, its PBT module draws from ``draws``."""
    from ray.tune.schedulers import pbt

    pbt.random = draws
    try:
        yield
    finally:
        pbt.random = random


def _member_name(trial: Any) -> str:
    return f"{MEMBER_PREFIX}{trial.config['member']}"


def run_pbt(
    config: GASConfig, seed: int, method: MethodConfig, work_dir: Path | None = None
) -> RunResult:
    """A PBT population's cell (module docstring)."""
    import ray

    population, levels = method.params["population"], config.levels.levels
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # with verbose=0: Tune prints nothing
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=min(population, os.cpu_count() or 1), include_dashboard=False,
                 log_to_driver=False, configure_logging=False)  # fmt: skip
    try:
        with tempfile.TemporaryDirectory() as scratch:
            root = Path(scratch) if work_dir is None else work_dir
            return _run(config, seed, method, root / "pbt", population, levels)
    finally:
        if started:
            ray.shutdown()


def _run(
    config: GASConfig, seed: int, method: MethodConfig, storage: Path, population: int,
    levels: int,
) -> RunResult:  # fmt: skip
    from ray import tune
    from ray.tune.schedulers import PopulationBasedTraining

    draws = random.Random(derive_seed(seed, "gas/pbt/scheduler"))
    scheduler = PopulationBasedTraining(
        time_attr="training_iteration",
        perturbation_interval=method.params["perturb_every"],
        synch=True,
        hyperparam_mutations={
            "frontier": list(range(levels)),
            "learning_rate": functools.partial(_log_uniform, draws, *LR_RANGE),
        },
    )
    reports = storage / "reports"
    reports.mkdir(parents=True, exist_ok=True)
    trainable = tune.with_resources(
        tune.with_parameters(_member, config=config, seed=seed, keep=method.params["keep"],
                             score=method.params["score"], reports=str(reports.resolve())),
        {"cpu": 1},
    )  # fmt: skip
    path = storage / "population"
    if tune.Tuner.can_restore(str(path)):
        tuner = tune.Tuner.restore(str(path), trainable, resume_unfinished=True)
    else:
        for stale in reports.glob(f"{MEMBER_PREFIX}*.jsonl"):  # of a run Tune cannot restore
            stale.unlink()
        members = tune.grid_search(list(range(population)))
        space = {"frontier": 0, "learning_rate": config.learning_rate, "member": members}
        tuner = tune.Tuner(
            trainable,
            param_space=space,
            tune_config=tune.TuneConfig(
                scheduler=scheduler,
                metric="score",
                mode="max",
                num_samples=1,
                trial_name_creator=_member_name,
                trial_dirname_creator=_member_name,
                # A copied member restarts in its own process, not a new one (which imports
                # torch and SB3 again): measured, a test-sized population's run took 27 s
                # without this and 9.5 s with it.
                reuse_actors=True,
            ),
            run_config=tune.RunConfig(
                name="population",
                storage_path=str(storage.resolve()),
                verbose=0,
                checkpoint_config=tune.CheckpointConfig(num_to_keep=3),
            ),
        )
    with _drawing_from(draws):
        grid = tuner.fit()
    if grid.errors:
        raise RuntimeError(f"PBT: {len(grid.errors)} members failed; first: {grid.errors[0]}")
    # The members' own logs, not Tune's result dataframes: a member that copied another may
    # miss rows there (Tune restores its progress.csv from storage, where it may not be yet).
    return _population_result(_reports(reports), levels)


def _population_result(members: list[pd.DataFrame], levels: int) -> RunResult:
    """At each evaluation step, the row of the member with the best score there (ties: the
    lowest member; a member that reported the step twice: its later report), and the members'
    mean finest-level success. ``members``: each one's reports, in its ``order``."""
    reports = pd.concat(members, ignore_index=True)
    order = ["score", "member", "order"]
    reports = reports.sort_values(order, ascending=[False, True, False], kind="stable")
    rows = []
    for step, at in reports.groupby("step", sort=True):
        best = json.loads(at["row"].iloc[0])
        latest = at.sort_values("order").drop_duplicates("member", keep="last")
        successes = [json.loads(r)["success"] for r in latest["row"]]
        rows.append({**best, "step": int(step), "population_success": float(np.mean(successes))})
    metrics = pd.DataFrame(rows)
    first = ["step", *(f"level{k}" for k in range(levels)), "success", "frontier", "return"]
    metrics = metrics[first + [c for c in metrics if c not in first]]
    return RunResult(metrics=metrics, summary=summary(metrics, levels))

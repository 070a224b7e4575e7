"""Testbed ``gas``: cells end to end at tiny budgets (PointReach and a Meta-World stage),
resumed to the same numbers; bad settings refused in one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from forgetting_bench.errors import ConfigError
from forgetting_bench.testbeds.gas import run as gas_run
from forgetting_bench.testbeds.gas.run import GASConfig, check, run_gas
from forgetting_bench.testbeds.robotic.metaworld_stages import ScriptedExpert

TINY = dict(steps=512, eval_every=256, n_envs=2, n_steps=128, eval_episodes=2, max_steps=40,
            width=16, depth=1)  # fmt: skip


@pytest.mark.parametrize("schedule", ["linear", "triggered"])
def test_a_run_measures_every_level_and_resumes_to_the_same_numbers(
    tmp_path: Path, make_method, schedule: str
) -> None:
    config = GASConfig(**TINY)
    method = make_method("gas", schedule=schedule, threshold=0.0, window=1, keep=0.25)
    reference = run_gas(config, 0, method, work_dir=tmp_path)
    assert sorted(int(p.name) for p in (tmp_path / "checkpoints").iterdir()) == [0, 256]
    resumed = run_gas(config, 0, method, work_dir=tmp_path)  # from 256
    pd.testing.assert_frame_equal(resumed.metrics, reference.metrics)
    metrics = reference.metrics
    assert list(metrics) == ["step", *(f"level{k}" for k in range(5)), "success", "frontier",
                             "return"]  # fmt: skip
    assert (metrics["success"] == metrics["level4"]).all()
    # the frontier of each chunk's one rollout: linear is at 0 for the first, at the finest
    # level (4) from half the steps on; triggered (any return, every episode) grows one level
    # per chunk
    expected = [0.0, 4.0] if schedule == "linear" else [0.0, 1.0]
    assert np.isnan(metrics["frontier"][0]) and list(metrics["frontier"][1:]) == expected
    assert reference.summary["level0_drop"] >= 0


def test_training_does_not_depend_on_the_evaluation_s_episodes(
    make_method, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The evaluation's stochastic actions come from generators of its own, so two runs that
    differ only in ``eval_episodes`` train the same weights, bit for bit."""
    weights, advance = [], gas_run.Cell.advance

    def recording(cell, step: int):
        row = advance(cell, step)
        weights.append({k: v.clone() for k, v in cell.model.policy.state_dict().items()})
        return row

    monkeypatch.setattr(gas_run.Cell, "advance", recording)
    for episodes in (1, 2):
        run_gas(GASConfig(**{**TINY, "eval_episodes": episodes}), 0, make_method("gas"))
    one, two = weights[2], weights[5]  # after training, in either run
    assert all(torch.equal(one[name], two[name]) for name in one)
    assert not all(torch.equal(weights[0][name], one[name]) for name in one)  # it trained


def test_scratch_acts_at_the_finest_level_alone(make_method) -> None:
    metrics = run_gas(GASConfig(**TINY), 0, make_method("scratch")).metrics
    assert list(metrics["frontier"][1:]) == [4.0, 4.0]


def test_a_metaworld_stage_with_discretised_actions(make_method) -> None:
    config = GASConfig(task="reach-v3", bins=(2, 3), holds=(2, 1), **TINY)
    assert config.levels.space.nvec.tolist() == [3, 3, 3, 3]  # x, y, z, gripper
    metrics = run_gas(config, 0, make_method("gas")).metrics
    assert list(metrics) == ["step", "level0", "level1", "success", "frontier", "return"]


@pytest.mark.parametrize("reward", ["task", "success"])
def test_a_metaworld_stage_rewards_success_alone_when_asked(reward: str) -> None:
    config = GASConfig(task="drawer-close-v3", reward=reward, **{**TINY, "max_steps": 200})
    env, expert = config.make_task(), ScriptedExpert("drawer-close-v3")
    obs, _ = env.reset(seed=0)
    rewards, terminated, info = [], False, {}
    while not terminated:
        obs, r, terminated, truncated, info = env.step(expert(obs))
        rewards.append(r)
        assert not truncated
    assert info["success"]  # the episode ends on the step that succeeds
    t = len(rewards)
    if reward == "success":
        assert rewards == [0.0] * (t - 1) + [pytest.approx(1 - 0.9 * t / config.max_steps)]
    else:  # Meta-World's shaping: positive before success
        assert min(rewards[:-1]) > 0


@pytest.mark.parametrize(
    ("values", "message"),
    [
        (dict(bins=(2, 4, 5)), "not nested"),
        (dict(holds=(8, 4)), "holds"),
        (dict(task="reach-v9"), "reach-v9"),
        (dict(eval_every=300), "eval_every=300"),
        (dict(reward="dense"), "invalid value 'dense' for 'reward'; valid: task, success"),
    ],
)
def test_bad_settings_are_refused_in_one_line(values: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        GASConfig(**{**TINY, **values})


def test_bad_method_parameters_are_refused(make_method) -> None:
    with pytest.raises(ConfigError, match=r"keep=1\.5"):
        check(GASConfig(**TINY), make_method("gas", keep=1.5))
    with pytest.raises(ConfigError, match=r"grow_until=0\.0"):
        check(GASConfig(**TINY), make_method("gas", grow_until=0.0))


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:Consider boosting PBT performance")
def test_a_pbt_population_on_a_local_ray_cluster(tmp_path: Path, make_method) -> None:
    """Ray Tune's PBT over two members: they report every chunk, the bottom one copies the top
    one and mutates its learning rate (and frontier); the cell records the best member's row
    at each step; a rerun restores the finished experiment and returns the same numbers, and so
    does a run from the start (synchronous PBT, seeded draws). The first run starts its own
    local cluster; the other two share one the test starts (each start and stop costs
    seconds)."""
    import ray

    config = GASConfig(**{**TINY, "steps": 256})  # one copy, after the first report
    method = make_method("gas", schedule="pbt", population=2, perturb_every=1)
    # A log left by a run Tune cannot restore is not this run's.
    stale = tmp_path / "pbt" / "reports" / "member0.jsonl"
    stale.parent.mkdir(parents=True)
    stale.write_text(json.dumps({"score": 99.0, "step": 0, "member": 0, "row": "{}"}) + "\n")
    result = run_gas(config, 0, method, work_dir=tmp_path)
    assert not ray.is_initialized()  # the cell's own cluster is stopped
    metrics = result.metrics
    assert list(metrics["step"]) == [0, 256]
    assert {"level0", "success", "frontier", "learning_rate", "member",
            "population_success"} <= set(metrics)  # fmt: skip
    members = [pd.read_csv(p) for p in (tmp_path / "pbt" / "population").glob("m*/progress.csv")]
    assert len(members) == 2 and all(m["step"].iloc[-1] == 256 for m in members)
    reports = pd.concat(members)  # a member that copied another may report a step again
    rates = [json.loads(row)["learning_rate"] for row in reports["row"]]
    assert any(rate != config.learning_rate for rate in rates)  # mutated
    # The cell's rows come from the members' own logs, which hold every step of both (Tune's
    # result dataframe of a member that copied another can miss some).
    logs = sorted((tmp_path / "pbt" / "reports").glob("member*.jsonl"))
    for log in logs:
        lines = [json.loads(line) for line in log.read_text().splitlines()]
        assert {line["step"] for line in lines} == {0, 256} and 99.0 not in {
            line["score"] for line in lines
        }, log
    assert len(logs) == 2
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        again = run_gas(config, 0, method, work_dir=tmp_path)
        pd.testing.assert_frame_equal(again.metrics, metrics)
        anew = run_gas(config, 0, method, work_dir=tmp_path / "anew")
        pd.testing.assert_frame_equal(anew.metrics, metrics)
    finally:
        ray.shutdown()

"""The Montezuma's Revenge state-coverage testbed: its env on the real game (the ALE's ROM),
and its cells end to end at tiny budgets."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from forgetting_bench.agents.rnd import RNDPPO
from forgetting_bench.errors import ConfigError
from forgetting_bench.testbeds import MONTEZUMA_ID
from forgetting_bench.testbeds.discrete import run_discrete
from forgetting_bench.testbeds.montezuma.env import (
    CLOSE_ROOMS,
    FLOOR,
    PLAYER_X,
    make_montezuma,
)
from forgetting_bench.testbeds.montezuma.run import MontezumaConfig

TINY = dict(
    n_envs=2, n_steps=64, pretrain_steps=128, steps=256, eval_every=128, eval_episodes=1,
    probe_steps=20, max_steps=100, retained_states=32, probe_states=16, width=16,
    rnd_features=32, rnd_width=16,
)  # fmt: skip

RIGHT, LEFT, DOWN, NOOP = 3, 4, 5, 0


def test_the_env_has_a_gym_id_passes_the_checker_and_starts_in_its_room() -> None:
    for room in (1, 7):
        env = gym.make(MONTEZUMA_ID, start_room=room)
        check_env(env.unwrapped)
        obs, info = env.reset(seed=0)
        assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8
        assert env.action_space == gym.spaces.Discrete(18)
        assert info["room"] == room and info["lives"] == 6 and not info["success"]
    with pytest.raises(ValueError, match=r"invalid start_room=3; valid: \(1, 7\)"):
        make_montezuma(3)


def _room7(end_on_success: bool = True, confined: bool = False):
    env = make_montezuma(
        7, sticky=0.0, noop_max=0, end_on_success=end_on_success, end_on_life_loss=True,
        confined=confined,
    )  # fmt: skip
    _, info = env.reset(seed=0)
    return env, env.unwrapped.ale, info


def _play(env, actions) -> dict:
    info: dict = {}
    for action in actions:
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return info


def _to_the_ladder(wait: int, **kwargs):
    """Room 7, ``wait`` steps for the gates, then right to the ladder down."""
    env, ale, info = _room7(**kwargs)
    _play(env, [NOOP] * wait)
    while ale.getRAM()[PLAYER_X] < 77 and info.get("lives", 6) == 6:
        info = _play(env, [RIGHT])
    return env, ale, info


def test_room_7_is_the_game_s_laser_corridor_which_a_timed_plan_leaves_by_its_ladder() -> None:
    """The game set Room 7 up itself: walking straight in meets a laser gate (a life lost);
    waiting 10 steps for the gates, walking to the ladder and climbing down reaches the room
    below alive (a success); walking back out to Room 6 is none."""
    env, ale, info = _room7()
    assert ale.getRAM()[PLAYER_X] < 10  # at the left edge
    info = _play(env, [RIGHT] * 30)
    assert info["lives"] == 5 and not info["success"]
    successes = []
    for wait in (9, 10, 11):
        env, _, _ = _to_the_ladder(wait)
        info = _play(env, [DOWN] * 60)
        successes.append((info["room"], info["success"], info["lives"]))
    assert successes[1] == (13, True, 6)
    assert not successes[0][1] and not successes[2][1]  # the gates' window is narrow
    env, _, _ = _room7()
    info = _play(env, [LEFT] * 20)
    assert info["room"] == 6 and not info["success"]


def test_room_7_is_on_the_pyramid_s_second_floor_whose_ladder_goes_down_to_13_then_21() -> None:
    """The pyramid's layout below Room 7 (FPC's, the game's): one floor down Room 13, two
    down Room 21, the floor byte counting 1, 2, 3 (on the top floor's 0 the game took the
    rooms below to be 11 and 17)."""
    env, ale, _ = _to_the_ladder(10, end_on_success=False)
    assert ale.getRAM()[FLOOR] == 1
    rooms, floors = [7], [1]
    for _ in range(120):
        info = _play(env, [DOWN])
        if info["room"] != rooms[-1]:
            rooms.append(info["room"])
            floors.append(int(ale.getRAM()[FLOOR]))
    assert rooms == [7, 13, 21] and floors == [1, 2, 3]


def test_confined_episodes_end_on_entering_a_close_room() -> None:
    """Walking back out of Room 7 ends a confined episode in Room 6, unsolved; a random policy
    from Room 7 acts in no CLOSE room; pre-training's episodes are confined ones."""
    env, _, _ = _room7(end_on_success=False, confined=True)
    for _ in range(20):
        _, _, terminated, _, info = env.step(LEFT)
        if terminated:
            break
    assert terminated and info["room"] == 6 and not info["success"]
    env = make_montezuma(7, confined=True, max_steps=300)
    rng = np.random.default_rng(0)
    for episode in range(4):
        env.reset(seed=episode)
        done, acted_in = False, set()
        while not done:
            _, _, terminated, truncated, info = env.step(int(rng.integers(18)))
            done = terminated or truncated
            if not done:
                acted_in.add(info["room"])
        assert not acted_in & CLOSE_ROOMS
    with pytest.raises(ValueError, match=r"invalid confined=True from room 1; valid: from room 7"):
        make_montezuma(1, confined=True)
    # π_pre's training episodes, for the testbed and analysis/montezuma_pretraining.py alike.
    pretraining = MontezumaConfig(n_envs=2).pretraining_env()
    assert pretraining.get_attr("confined") == [True] * 2
    assert pretraining.get_attr("start_room") == [7] * 2


def test_starts_are_drawn_by_the_seed_and_the_lasers_phase() -> None:
    env = make_montezuma(7)
    first = [env.reset(seed=s)[1]["episode_frame_number"] for s in range(8)]
    again = [env.reset(seed=s)[1]["episode_frame_number"] for s in range(8)]
    assert first == again and len(set(first)) > 1


def test_bad_configs_are_refused_in_one_line() -> None:
    with pytest.raises(ConfigError, match=r"invalid sticky=1.0; valid: 0 <= sticky < 1"):
        MontezumaConfig(sticky=1.0)
    with pytest.raises(ConfigError, match="invalid minibatches=3; valid: a divisor of"):
        MontezumaConfig(minibatches=3)


@pytest.mark.slow
def test_a_run_probes_both_rooms_and_resumes_to_the_same_numbers(
    tmp_path: Path, make_method
) -> None:
    """RND-PPO's state (its statistics, the intrinsic return) is in the checkpoint: a run
    continued from its last one ends with the uninterrupted run's metrics."""
    config = MontezumaConfig(**TINY)
    work_dir = tmp_path / "kl"
    reference = run_discrete(config, 0, make_method("kl"), work_dir=work_dir)
    assert sorted(int(p.name) for p in (work_dir / "checkpoints").iterdir()) == [0, 128]
    resumed = run_discrete(config, 0, make_method("kl"), work_dir=work_dir)  # from 128
    pd.testing.assert_frame_equal(resumed.metrics, reference.metrics)
    metrics = reference.metrics
    assert list(metrics["step"]) == [0, 128, 256]
    assert (metrics["success"] == metrics["part0"]).all() and (
        metrics["far"] == metrics["part1"]
    ).all()
    states = np.load(config.pretrain(0) / "states.npz")
    assert (
        states["observations"].shape == (32, 4, 84, 84) and states["observations"].dtype == np.uint8
    )
    assert states["probe_observations"].shape == (16, 4, 84, 84)
    retained = {o.tobytes() for o in states["observations"]}
    assert not retained & {o.tobytes() for o in states["probe_observations"]}
    model = RNDPPO.load(config.pretrain(0) / "model.zip", device="cpu")
    assert model.gamma == 0.999 and model.int_gamma == 0.99 and model.batch_size == 32


def _pretraining_script():
    """``analysis/montezuma_pretraining.py`` as a module (it is a script, not in the package)."""
    path = Path(__file__).resolve().parents[2] / "analysis" / "montezuma_pretraining.py"
    spec = importlib.util.spec_from_file_location("montezuma_pretraining", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_the_pretraining_curve_resumes_and_extends_to_the_uninterrupted_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The curve's script checkpoints each seed at every probe point: a curve run to 128 steps
    and rerun to 256 learns only the last 128 and has the rows, and ends with the weights, of one
    run to 256 at once; a rerun with another interval is refused in one line."""
    script, config = _pretraining_script(), MontezumaConfig(**TINY)
    family = type(script.RND_FAMILY)
    learn, learnt = family.learn, []

    def counted(self, model, steps, *args, **kwargs):
        learnt.append(steps)
        return learn(self, model, steps, *args, **kwargs)

    monkeypatch.setattr(family, "learn", counted)
    whole, extended = tmp_path / "whole", tmp_path / "extended"
    script.main(["--steps", "256", "--every", "128", "--out", str(whole)], config)
    script.main(["--steps", "128", "--every", "128", "--out", str(extended)], config)
    assert list(pd.read_csv(extended / "pretraining.csv")["step"]) == [0, 128]
    learnt.clear()
    script.main(["--steps", "256", "--every", "128", "--out", str(extended)], config)
    assert learnt == [128]
    pd.testing.assert_frame_equal(
        pd.read_csv(extended / "pretraining.csv"), pd.read_csv(whole / "pretraining.csv")
    )
    weights = [
        RNDPPO.load(
            out / "checkpoints" / "seed0" / "256" / "model.zip", device="cpu"
        ).policy.state_dict()
        for out in (whole, extended)
    ]
    assert weights[0].keys() == weights[1].keys()
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    with pytest.raises(SystemExit, match=r"other settings \(every: \[128\] there, \[64\] asked\)"):
        script.main(["--steps", "256", "--every", "64", "--out", str(extended)], config)

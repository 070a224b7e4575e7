"""The NetHack imperfect-cloning testbed on the real game (NLE): its terminal observation, saved
games, the bot, the NLD-layout loader, and its cells end to end at tiny budgets.

NLE is the ``nethack`` extra, outside ``.[dev]`` (it pins gymnasium 1.2.0): .ci/run runs this
module in an environment of its own."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import torch

nle = pytest.importorskip("nle", reason="the nethack extra: .ci/run tests it in its own venv")

from gymnasium.utils.env_checker import check_env  # noqa: E402
from nle import nethack  # noqa: E402
from nle.env.tasks import TASK_ACTIONS  # noqa: E402

from forgetting_bench.cli import main  # noqa: E402
from forgetting_bench.errors import ConfigError  # noqa: E402
from forgetting_bench.testbeds import NETHACK_ID  # noqa: E402
from forgetting_bench.testbeds.discrete import run_discrete  # noqa: E402
from forgetting_bench.testbeds.nethack import nld  # noqa: E402
from forgetting_bench.testbeds.nethack.bot import DOWN, DescendingBot, play  # noqa: E402
from forgetting_bench.testbeds.nethack.encoder import NetHackEncoder  # noqa: E402
from forgetting_bench.testbeds.nethack.env import ACTIONS, NetHackLevels  # noqa: E402
from forgetting_bench.testbeds.nethack.observation import (  # noqa: E402
    COLUMNS,
    CROP,
    LAYOUT,
    OBSERVATION_SIZE,
    ROWS,
    STATUS,
    Observer,
)
from forgetting_bench.testbeds.nethack.run import NetHackConfig  # noqa: E402

TINY = dict(
    n_envs=2, n_steps=32, steps=128, eval_every=64, eval_episodes=1, levels=2, max_steps=300,
    probe_steps=30, clone_games=2, clone_epochs=1, retained_states=64, probe_states=16, width=16,
    features=32,
)  # fmt: skip

START = dict(zip(LAYOUT, np.cumsum([0, *LAYOUT.values()])[:-1].tolist(), strict=True))
"""Where each part of the observation starts."""
TRAIL_START, CROP_START = START["trail"], START["crop_chars"]
PREVIOUS_START, STATUS_START = START["previous_chars"], START["status"]
CENTRE = CROP * CROP // 2


def _bot_game(env: NetHackLevels, seed: int, steps: int, each=None) -> tuple[list, list, dict]:
    """The bot's first ``steps`` steps of game ``seed``: observations, actions, last info;
    ``each(bot, raw, obs)`` is called after each of its choices."""
    obs, info = env.reset(seed=seed)
    bot, observations, actions = DescendingBot(seed), [], []
    for _ in range(steps):
        action = bot.act(env.raw)
        if each:
            each(bot, env.raw, obs)
        observations.append(obs)
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return observations, actions, info


def test_the_env_has_a_gym_id_passes_the_checker_and_reads_the_terminal() -> None:
    env = gym.make(NETHACK_ID)
    check_env(env.unwrapped)
    obs, info = env.reset(seed=0)
    assert obs.shape == (OBSERVATION_SIZE,) and obs.dtype == np.float32
    assert env.action_space == gym.spaces.Discrete(23) and info == {"dlvl": 1, "success": False}
    assert tuple(int(a) for a in TASK_ACTIONS) == ACTIONS  # NetHackScore's, in its order
    assert obs[CROP_START + CENTRE] == ord("@")  # the crop is centred on the agent
    blstats = env.unwrapped.raw["blstats"]
    status = dict(zip(STATUS, obs[STATUS_START:], strict=True))
    read = {"dexterity": nethack.NLE_BL_DEX, "constitution": nethack.NLE_BL_CON,
            "intelligence": nethack.NLE_BL_INT, "wisdom": nethack.NLE_BL_WIS,
            "charisma": nethack.NLE_BL_CHA, "depth": nethack.NLE_BL_DEPTH,
            "gold": nethack.NLE_BL_GOLD, "hit_points": nethack.NLE_BL_HP,
            "max_hit_points": nethack.NLE_BL_HPMAX, "energy": nethack.NLE_BL_ENE,
            "max_energy": nethack.NLE_BL_ENEMAX, "armour_class": nethack.NLE_BL_AC,
            "experience_level": nethack.NLE_BL_XP, "time": nethack.NLE_BL_TIME}  # fmt: skip
    assert {k: status[k] for k in read} == {k: float(blstats[i]) for k, i in read.items()}
    assert min(status["strength"], 18) == min(float(blstats[nethack.NLE_BL_STR25]), 18)


def test_the_observation_crops_around_the_cursor_and_pads_at_the_edges() -> None:
    chars = np.full((24, 80), ord(" "), np.uint8)
    colours = np.zeros((24, 80), np.int8)
    chars[1, 0], colours[1, 0] = ord("@"), 7  # the map's top-left cell
    line = b"Dlvl:3 $:12 HP:-1(15) T:4321"
    chars[23, : len(line)] = np.frombuffer(line, np.uint8)
    obs = Observer().observe(chars, colours, np.array([1, 0]))  # a first terminal
    crop = obs[CROP_START : CROP_START + CROP * CROP].reshape(CROP, CROP)
    half = CROP // 2
    assert crop[half, half] == ord("@") and (crop[:half] == 0).all() and (crop[:, :half] == 0).all()
    assert np.array_equal(obs[PREVIOUS_START : STATUS_START - CROP * CROP], crop.ravel())
    status = dict(zip(STATUS, obs[STATUS_START:], strict=True))
    read = ("depth", "gold", "hit_points", "max_hit_points", "time", "strength", "more")
    assert tuple(status[name] for name in read) == (3, 12, -1, 15, 4321, 0, 0)


def test_the_previous_cells_show_the_stairs_the_bot_descends_from() -> None:
    """The terminal shows ``@`` on the stairs; the previous step's cells in the crop's window
    show ``>`` at its centre whenever the bot descends, and each step's previous cells are the
    terminal before it around the cursor now."""
    env = NetHackLevels()
    terminals = []
    observations, actions, _ = _bot_game(
        env, 5, 3_000, lambda bot, raw, obs: terminals.append((raw["tty_chars"][1:22].copy(),
                                                               raw["tty_cursor"].copy()))
    )  # fmt: skip
    descents = [t for t, action in enumerate(actions) if action == DOWN]
    assert len(descents) >= 2  # seed 5: to Dlvl 6 in 725 steps
    for t in descents:
        assert observations[t][CROP_START + CENTRE] == ord("@")
        assert observations[t][PREVIOUS_START + CENTRE] == ord(">")
    padded = [np.pad(chars, CROP // 2) for chars, _ in terminals]
    for t in range(1, len(observations)):
        row, column = terminals[t][1]
        r, c = min(max(int(row) - 1, 0), ROWS - 1), min(max(int(column), 0), COLUMNS - 1)
        window = padded[t - 1][r : r + CROP, c : c + CROP]
        assert np.array_equal(observations[t][PREVIOUS_START:PREVIOUS_START + CROP * CROP],
                              window.ravel())  # fmt: skip


def test_the_trail_is_where_the_agent_stood_on_its_level_and_all_the_bot_remembers() -> None:
    """The trail marks the cursor's cells since the level's start (not at ``--More--``) and
    starts again on a new level; the bot keeps nothing between steps but the observation's
    trail and the previous display."""
    env, stood, level, checked = NetHackLevels(), set(), 1, []

    def each(bot: DescendingBot, raw: dict, obs: np.ndarray) -> None:
        nonlocal level
        depth = int(raw["blstats"][nethack.NLE_BL_DEPTH])
        if depth != level:
            stood.clear()
            level = depth
        if b"--More--" not in raw["tty_chars"].tobytes():
            stood.add((int(raw["tty_cursor"][0]) - 1, int(raw["tty_cursor"][1])))
        trail = obs[TRAIL_START:CROP_START].reshape(ROWS, COLUMNS)
        assert {tuple(cell) for cell in np.argwhere(trail)} == stood
        assert np.array_equal(bot.trail.cells, trail)
        checked.append(depth)

    _bot_game(env, 5, 3_000, each)
    assert max(checked) >= 3
    assert vars(DescendingBot(0)).keys() == {"rng", "trail", "previous"}


def test_a_saved_game_is_restored_by_replay_to_the_same_game() -> None:
    env = NetHackLevels()
    _, actions, _ = _bot_game(env, 3, 200)
    env.reset(seed=3)
    for action in actions[:120]:
        at_save = env.step(action)[0]
    saved = env.save()
    assert saved.actions == tuple(actions[:120])
    tail = [env.step(a)[0] for a in actions[120:]]
    restored = NetHackLevels()
    first, _ = restored.reset(options={"game": saved})
    assert np.array_equal(first, at_save)
    again = [restored.step(a)[0] for a in actions[120:]]
    assert all(np.array_equal(a, b) for a, b in zip(tail, again, strict=True))
    assert not np.array_equal(NetHackLevels().reset(seed=4)[0], env.reset(seed=3)[0])


def test_the_bot_descends_and_success_is_descending_alive() -> None:
    """Seeds 0–9, 3,000 steps: the bot's deepest levels (2, 1, 1, 2, 1, 7, 6, 2, 2, 1); a
    probe from the bot's arrival on a level ends, with success, when it reaches the next."""
    env = NetHackLevels(max_steps=3_000)
    games = [play(env, seed, 3_000) for seed in range(10)]
    deepest = np.array([game["deepest"] for game in games])
    assert deepest.mean() >= 2 and (deepest >= 2).sum() >= 5 and (deepest >= 3).sum() >= 2
    deep = next(game for game in games if game["deepest"] >= 3)
    probe = NetHackLevels(max_steps=3_000, probe=True)
    second = deep["arrivals"][2]
    _, info = probe.reset(options={"game": second})
    assert info == {"dlvl": 2, "success": False}
    onwards = deep["arrivals"][3].actions[len(second.actions) :]
    for t, action in enumerate(onwards):
        _, _, terminated, _, info = probe.step(action)
        assert terminated == (t == len(onwards) - 1) and info["success"] == terminated
    assert info["dlvl"] == 3


def test_nld_layout_games_load_as_they_were_played(tmp_path: Path) -> None:
    """NLE records the bot's games as ttyrecs; indexed by nle.dataset, the loader reads back
    exactly the observations and actions played (the quit's answer dropped)."""
    env = NetHackLevels(max_steps=150, savedir=str(tmp_path / "nle" / "bot"))
    played = []
    for seed in (0, 1):
        observations, actions, _ = _bot_game(env, seed, 150)
        env.quit()
        played.append((observations, actions))
    env.close()
    nld.index(tmp_path / "nle", "bot", tmp_path / "nld.db")
    data = nld.load(tmp_path / "nld.db", "bot")
    assert np.array_equal(data.observations, np.asarray(played[0][0] + played[1][0]))
    assert np.array_equal(data.actions, np.asarray(played[0][1] + played[1][1]))
    assert np.array_equal(np.unique(data.games), [1, 2]) and data.dropped > 0
    first = nld.load(tmp_path / "nld.db", "bot", games=1)
    assert np.array_equal(first.actions, played[0][1])


def test_the_encoder_reads_map_crop_and_status() -> None:
    encoder = NetHackEncoder(NetHackLevels().observation_space, features_dim=24)
    env = NetHackLevels()
    torch_obs = torch.as_tensor(np.stack([env.reset(seed=s)[0] for s in range(2)]))
    features = encoder(torch_obs)
    assert features.shape == (2, 24) and torch.isfinite(features).all()
    for start, end in ((0, ROWS * COLUMNS), (TRAIL_START, CROP_START),
                       (CROP_START, CROP_START + CROP * CROP),
                       (PREVIOUS_START, PREVIOUS_START + CROP * CROP),
                       (STATUS_START, OBSERVATION_SIZE)):  # fmt: skip
        changed = torch_obs.clone()
        changed[:, start:end] = changed[:, start:end].flip(1)
        assert not torch.allclose(encoder(changed), features)


def test_bad_configs_are_refused_in_one_line(make_method) -> None:
    with pytest.raises(ConfigError, match=r"invalid levels=1; valid: >= 2"):
        NetHackConfig(levels=1)
    with pytest.raises(ConfigError, match=r"invalid nld_database='nope\.db': no such file"):
        NetHackConfig(nld_database="nope.db").check(make_method("finetune"))


def test_a_run_evaluates_each_level_and_resumes_to_the_same_numbers(
    tmp_path: Path, make_method
) -> None:
    config = NetHackConfig(**TINY)
    work_dir = tmp_path / "kl"
    reference = run_discrete(config, 0, make_method("kl"), work_dir=work_dir)
    assert sorted(int(p.name) for p in (work_dir / "checkpoints").iterdir()) == [0, 64]
    resumed = run_discrete(config, 0, make_method("kl"), work_dir=work_dir)  # from 64
    pd.testing.assert_frame_equal(resumed.metrics, reference.metrics)
    metrics = reference.metrics
    assert list(metrics["step"]) == [0, 64, 128]
    assert (metrics["success"] == metrics["level0"]).all()
    assert (metrics["far"] == metrics["level1"]).all()
    assert metrics["expert_loglik"].notna().all() and metrics["kl_prior"].iloc[0] == 0
    states = np.load(config.pretrain(0) / "states.npz")
    assert states["observations"].shape == (64, OBSERVATION_SIZE)
    assert set(np.unique(states["expert_actions"])) <= set(range(len(ACTIONS)))
    assert states["probe_observations"].shape == (16, OBSERVATION_SIZE)
    retained = {o.tobytes() for o in states["observations"]}
    assert not retained & {o.tobytes() for o in states["probe_observations"]}


def test_a_clone_can_be_made_from_an_nld_database(tmp_path: Path) -> None:
    """``nld_database`` clones from a dataset's first ``clone_games`` games instead of the
    bot's (here a database of the bot's games, as NLD-AA's would be given)."""
    env = NetHackLevels(max_steps=100, savedir=str(tmp_path / "nle" / "bot"))
    for seed in (5, 6, 7):
        play(env, seed, 100)
    env.close()
    nld.index(tmp_path / "nle", "mine", tmp_path / "nld.db")
    config = NetHackConfig(**{**TINY, "nld_database": str(tmp_path / "nld.db"),
                              "nld_dataset": "mine"})  # fmt: skip
    summary = (config.pretrain(0) / "summary.json").read_text()
    assert '"expert_games": 2' in summary and '"expert_frames": 200' in summary


def test_the_smoke_matrix_runs_from_the_cli_and_is_reported(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """nethack:smoke end to end (the bot's games recorded, read back and cloned; its five
    methods), and the report's section with its tables and figures."""
    out, report = tmp_path / "out", tmp_path / "report"
    assert main(["run", "nethack:smoke", "--out", str(out), "--no-progress"]) == 0
    assert "5 ran, 0 already complete, 0 failed" in capsys.readouterr().out
    assert main(["report", str(out), "--out", str(report)]) == 0
    page = (report / "report.md").read_text()
    assert "### nethack" in page and "nethack_levels.png" in page and "| kl" in page
    assert "level 1: Dlvl 2 (FAR)" in page

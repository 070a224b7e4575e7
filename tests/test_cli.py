"""The console entry point, called in-process: output, exit statuses, bad input."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pandas as pd
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from forgetting_bench import __version__
from forgetting_bench.cli import main
from forgetting_bench.experiment.matrix import load_matrix


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    try:
        code = main(list(argv))
    except SystemExit as exit_:  # argparse's --help, --version and usage errors
        code = int(exit_.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def test_version_and_help(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "--version")
    assert code == 0 and out.strip() == f"forgetting-bench {__version__}"
    code, out, _ = run(capsys, "--help")
    assert code == 0
    for command in ("list", "run", "report", "mdp", "apple"):
        assert command in out
    code, out, _ = run(capsys, "apple", "--help")
    assert code == 0 and "--pretrain-episodes" in out and "istance" in out


def test_help_cites_the_papers_sections(capsys: pytest.CaptureFixture[str]) -> None:
    outputs = [run(capsys, *argv)[1] for argv in (["--help"], ["mdp", "--help"],
               ["apple", "--help"], ["run", "--help"], ["list"])]  # fmt: skip
    assert not any("SPEC" in out for out in outputs)  # a document that does not ship
    top, mdp, apple, run_help, _ = (" ".join(out.split()) for out in outputs)
    assert "FPC Fig. 2, App. A" in top and "FPC Fig. 2, App. A" in mdp
    assert "FPC App. A.1, Algorithm 1" in apple
    assert "--add" in run_help and "default preset" in run_help


def test_list_shows_sequences_methods_and_presets(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "list")
    assert code == 0
    assert "main" in out and "peg-unplug-side-v3" in out
    assert "apple" in out and "finetune" in out and "scratch" in out
    assert "toy:full" in out and "toy:smoke" in out
    presets = {line.split()[0]: line for line in out.splitlines() if line.startswith("    main:")}
    assert "(default)" in presets["main:laptop"] and "(default)" not in presets["main:quick"]


def test_mdp_json_holds_the_final_theta_and_value(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "mdp", "--scenario", "state-coverage", "--json")
    assert code == 0
    result = json.loads(out)
    assert result["final_theta"] == pytest.approx(1 / 9, abs=1e-4)
    assert result["final_value"] == pytest.approx(20 / 9, abs=1e-6)


def test_apple_json_summarises_phases_and_forgetting(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(
        capsys,
        "apple",
        "--M",
        "5",
        "--c",
        "0.3",
        "--seeds",
        "3",
        "--pretrain-episodes",
        "50",
        "--finetune-episodes",
        "100",
        "--eval-every",
        "50",
        "--json",
    )
    assert code == 0
    result = json.loads(out)
    assert result["seeds"] == [0, 1, 2]
    for key in (
        "phase2_pretrained",
        "phase2_final",
        "full_final",
        "reach_phase2_final",
        "phase2_max_drop",
    ):
        assert 0 <= result["mean"][key] <= 1
        low, high = result["ci90"][key]
        assert low <= result["mean"][key] + 1e-12 and result["mean"][key] <= high + 1e-12
    assert len(result["per_seed"]) == 3


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["run", "nope", "--out", "{out}"],
            "unknown matrix 'nope'; known: babyai, bc-memory, gas, gas-metaworld, main, minigrid, "
            "montezuma, nethack, network-size, "
            "other-sequences, ppo, prefix, ptgm, ptgm-ablations, reset-last-layer, toy, vpt, "
            "vpt-ppo",
        ),
        (
            ["run", "toy:nope", "--out", "{out}"],
            "unknown preset of matrix 'toy' 'nope'; known: full, smoke",
        ),
        (["run", "{bad}", "--out", "{out}"], "malformed TOML"),
        (["run", "toy", "--out", "{out}", "--workers", "0"], "must be >= 1, got 0"),
        (
            ["run", "main:quick", "--out", "{out}", "--methods", "finetune,nope"],
            "unknown method 'nope' in this matrix; known: bc, em, kl, l2, ewc, mas, agem, packnet, "
            "scratch, finetune",
        ),
        (["run", "toy", "--out", "{out}", "--seeds", "20"], "unknown seed '20' in this matrix"),
        (["run", "toy", "--out", "{out}", "--executor", "dask"], "invalid choice: 'dask'"),
        (["run", "toy", "--out", "{file}"], "exists and is not a directory"),
        (["run", "toy", "--out", "{file}/sub"], "is below"),
        (["report", "{out}", "--out", "{file}"], "exists and is not a directory"),
        (["apple", "--M", "-3"], "M"),
        (["apple", "--finetune-episodes", "-1"], "finetune_episodes"),
        (["apple", "--seeds", "-2"], "must be >= 1, got -2"),
        (["mdp", "--scenario", "nope"], "invalid choice: 'nope'"),
        (["mdp", "--lr", "-1"], "lr must be > 0"),
        (["report", "{out}"], "not a results directory"),
        (["frobnicate"], "invalid choice: 'frobnicate'"),
        (
            ["check", "mian"],
            "unknown sequence 'mian'; known: alt, drawer-close-push-wall, drawer-pick",
        ),
        (["check", "main", "--noise", "-1"], "invalid --noise -1.0; valid: a finite number >= 0"),
        (["check", "main", "--episodes", "0"], "must be >= 1, got 0"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, argv: list[str], message: str
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[[experiment]\n")
    file = tmp_path / "a-file"
    file.write_text("x")
    before = sorted(tmp_path.rglob("*"))
    values = {"out": str(tmp_path / "out"), "bad": str(bad), "file": str(file)}
    code, _, err = run(capsys, *[a.format(**values) for a in argv])
    assert code == 2
    assert len(err.strip().splitlines()) == 1, err
    assert err.startswith("forgetting-bench") and message in err
    assert sorted(tmp_path.rglob("*")) == before


def test_bad_cell_in_a_matrix_file_names_the_experiment(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    matrix = tmp_path / "neg.toml"
    matrix.write_text(
        '[[experiment]]\nname = "neg"\ntestbed = "apple"\nparams.finetune_episodes = -10\n'
    )
    code, _, err = run(capsys, "run", str(matrix), "--out", str(tmp_path / "out"))
    assert code == 2 and "experiment 'neg'" in err and "finetune_episodes" in err
    assert not (tmp_path / "out").exists()


def test_dry_run_lists_cells_and_writes_nothing(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    code, out, err = run(capsys, "run", "toy", "--out", str(tmp_path / "out"), "--dry-run")
    assert code == 0
    lines = out.strip().splitlines()
    assert len(lines) == 2 + 10 * 20 and all(line.startswith("todo") for line in lines)
    assert "202 cells in toy:full" in err
    assert not (tmp_path / "out").exists()
    argv = ["run", "main:quick", "--out", str(tmp_path / "out"), "--dry-run"]
    code, out, err = run(capsys, *argv, "--methods", "finetune,bc", "--seeds", "0,2")
    chosen = {
        c.run_id
        for c in load_matrix("main")[0].cells("quick")
        if c.method in ("finetune", "bc") and c.seed in (0, 2)
    }
    assert code == 0 and {line.split()[1] for line in out.splitlines()} == chosen


@pytest.mark.slow
def test_failures_are_listed_and_exit_1(
    capsys: pytest.CaptureFixture[str], tiny_matrix: Path, tmp_path: Path
) -> None:
    out_dir = tmp_path / "out"
    code, out, _ = run(capsys, "run", str(tiny_matrix), "--out", str(out_dir), "--dry-run")
    victim = out.splitlines()[0].split()[1]
    (out_dir / "cells").mkdir(parents=True)
    (out_dir / "cells" / victim).write_text("in the way")
    code, out, err = run(capsys, "run", str(tiny_matrix), "--out", str(out_dir), "--no-progress")
    assert code == 1
    assert "1 failed" in out and f"FAILED {victim}" in err


def test_check_runs_the_env_checker_and_the_expert(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "check", "drawer-pick", "--episodes", "1")
    assert code == 0
    assert "env checker passed on the stitched env and every stage" in out
    assert "whole sequence, 1 expert episodes: 100% solved, 2.00 of 2 stages" in out
    assert "drawer-open-v3           100%" in out and "pick-place-v3            100%" in out
    assert "steps/s" in out


@pytest.mark.slow
def test_a_ptgm_smoke_cell_runs_from_its_matrix_and_is_reported(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """ptgm:smoke's PTGM cell end to end from the CLI: play data, models, the high level, its
    metrics, and the report's page with it (measured: 15 s on a busy core)."""
    monkeypatch.setenv("FORGETTING_BENCH_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "out"
    argv = ["run", "ptgm:smoke", "--out", str(out), "--methods", "ptgm", "--no-progress"]
    code, printed, _ = run(capsys, *argv)
    assert code == 0 and "1 ran, 0 already complete, 0 failed" in printed
    (cell,) = (out / "cells").glob("robotic-ptgm-*")
    metrics = (cell / "metrics.csv").read_text().splitlines()
    assert len(metrics) == 1 + 3 and "kl_prior" in metrics[0] and "env_steps" in metrics[0]
    assert json.loads((cell / "summary.json").read_text())["ptgm"]["clusters"]["n"] == 8
    code, _, _ = run(capsys, "report", str(out), "--out", str(tmp_path / "report"))
    page = (tmp_path / "report" / "report.md").read_text()
    assert code == 0 and "robotic_kl_0.png" in page and "| ptgm" in page


def _tensorboard_steps(cell: Path) -> dict[str, list[int]]:
    """The steps of each scalar in the TensorBoard event files of ``cell``'s SB3 log."""
    log = EventAccumulator(str(cell / "sb3"))
    log.Reload()
    return {tag: [event.step for event in log.Scalars(tag)] for tag in log.Tags()["scalars"]}


@pytest.mark.slow
@pytest.mark.parametrize("matrix", ["vpt", "vpt-ppo"])
def test_a_vpt_smoke_cell_runs_from_its_matrix_and_is_reported(
    matrix: str,
    capsys: pytest.CaptureFixture[str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    documented_log_keys: Callable[[str], bool],
) -> None:
    """The smoke preset's adapter-style VPT cell end to end from the CLI, with SAC and with
    PPO: VPT's foundation (the IDM's pseudo-labels of 3 episodes, 2 labelled), fine-tuning of
    the last two layers with the KL in place of the entropy, every key of its SB3 log in the
    docs' table, and the report's page with it."""
    monkeypatch.setenv("FORGETTING_BENCH_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "out"
    argv = ["run", f"{matrix}:smoke", "--out", str(out), "--methods", "vpt-kl-last",
            "--no-progress"]  # fmt: skip
    code, printed, _ = run(capsys, *argv)
    assert code == 0 and "1 ran, 0 already complete, 0 failed" in printed
    (cell,) = (out / "cells").glob("robotic-vpt-kl-last-*")
    (pretrained,) = (tmp_path / "cache").glob("*/summary.json")
    idm = json.loads(pretrained.read_text())["idm"]
    assert idm["labelled_steps"] > 0 and idm["unlabelled_steps"] > 0
    metrics = (cell / "metrics.csv").read_text().splitlines()
    assert len(metrics) == 1 + 3 and "cka/actor.layer1" in metrics[0]
    # What `tensorboard --logdir RESULTS` shows: training and every evaluation point.
    scalars = _tensorboard_steps(cell)
    assert scalars["eval/success"] == [int(row.split(",")[0]) for row in metrics[1:]]
    assert any(tag.startswith("train/") for tag in scalars)
    keys = set(pd.read_csv(cell / "sb3" / "progress.csv")["key"])
    assert all(map(documented_log_keys, keys)), keys
    code, _, _ = run(capsys, "report", str(out), "--out", str(tmp_path / "report"))
    assert code == 0 and "| vpt-kl-last" in (tmp_path / "report" / "report.md").read_text()


@pytest.mark.slow
@pytest.mark.parametrize(
    ("matrix", "part", "methods"),
    [
        ("minigrid", "room", None),
        ("babyai", "stage", None),
        ("montezuma", "part", "finetune,ewc,kl"),
    ],
)
def test_a_discrete_smoke_matrix_runs_and_is_reported(
    matrix: str,
    part: str,
    methods: str | None,
    capsys: pytest.CaptureFixture[str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """minigrid:smoke, babyai:smoke and montezuma:smoke end to end from the CLI: π_pre (PPO
    from the far rooms; the BabyAI bot's clone; RND-PPO from Room 7), its methods, and the
    report's section with its tables and figures. Montezuma runs three of its five (a cell of
    its CNN takes 5-12 s here; BC and scratch are the same code as MiniGrid's): fine-tuning, the
    reference of the report's differences, EWC, whose Fisher is the one part the CNN changes,
    and KL."""
    monkeypatch.setenv("FORGETTING_BENCH_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "out"
    argv = ["run", f"{matrix}:smoke", "--out", str(out), "--no-progress"]
    if methods is not None:  # else the matrix's five
        argv += ["--methods", methods]
    count = 5 if methods is None else len(methods.split(","))
    code, printed, _ = run(capsys, *argv)
    assert code == 0 and f"{count} ran, 0 already complete, 0 failed" in printed
    for cell in (out / "cells").glob(f"{matrix}-*"):
        scalars = _tensorboard_steps(cell)
        assert len(scalars["eval/success"]) == 3 and "train/entropy_loss" in scalars, cell
    code, _, _ = run(capsys, "report", str(out), "--out", str(tmp_path / "report"))
    page = (tmp_path / "report" / "report.md").read_text()
    assert code == 0 and f"### {matrix}" in page and f"{matrix}_{part}s.png" in page
    assert "| kl" in page and "FAR: max drop" in page and "FAR: mean: − finetune" in page
    seeds = pd.read_csv(tmp_path / "report" / "tables" / f"{matrix}_seeds.csv")
    summaries = {cell.name: json.loads((cell / "summary.json").read_text())
                 for cell in (out / "cells").glob(f"{matrix}-*")}  # fmt: skip
    assert dict(zip(seeds["run_id"], seeds["far_mean"], strict=True)) == pytest.approx(
        {run_id: summary["far_mean"] for run_id, summary in summaries.items()}
    )

"""The analysis scripts (one per FPC figure/table) on fake run directories."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from fake_cells import robotic_config, robotic_metrics, robotic_summary, write_cell

from forgetting_bench.experiment.matrix import load_matrix

ANALYSIS = Path(__file__).resolve().parents[2] / "analysis"


def _script(name: str, *args: Path | str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(ANALYSIS / f"{name}.py"), *map(str, args)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip


@pytest.mark.slow
def test_tables_and_cka_scripts_pair_each_setting_and_warn_of_broken_cells(tmp_path: Path) -> None:
    matrix, preset = load_matrix("reset-last-layer:smoke")
    for cell in matrix.cells(preset):
        level = {"scratch": 0.4, "finetune": 0.8, "bc": 0.6}[cell.method]
        stages = ("hammer-v3", "push-wall-v3")
        write_cell(tmp_path, cell.run_id, cell.to_dict(), robotic_metrics(level, 2),
                   robotic_summary(level, stages, stages[1:]))  # fmt: skip
    write_cell(tmp_path, "garbage", {"testbed": "robotic"}, "not a table\n")
    out = tmp_path / "analysis"

    tables = _script("fpc_tables", tmp_path, out)
    assert tables.returncode == 0, tables.stderr
    assert (
        "warning: broken cell garbage left out: config.json is not a cell record" in tables.stderr
    )
    table4 = pd.read_csv(out / "fpc_table4.csv", dtype=str).set_index("setting")
    assert table4.loc["reset_last_layer=actor+critic · stages solved / N (FPC)", "bc"] == "0.12"
    assert table4.loc["reset_last_layer=actor+critic · all stages solved", "finetune"] == "0.11"
    references = (out / "fpc_references.csv").read_text()
    assert "the scratch runs of `reset_last_layer=none`" in references

    cka = _script("fpc_fig12", tmp_path, out)
    assert cka.returncode == 0, cka.stderr
    assert (out / "fpc_fig12_1.png").stat().st_size > 10_000


def test_same_pretraining_matches_seeds_whose_evaluations_agree_before_learning(
    tmp_path: Path,
) -> None:
    stages = ("hammer-v3", "push-wall-v3")
    reference, results = tmp_path / "reference", tmp_path / "results"
    for seed in (0, 1, 2):
        write_cell(reference, f"robotic-finetune-s{seed}", robotic_config("finetune", seed),
                   robotic_metrics(0.8, 2), robotic_summary(0.8, stages, stages[1:]))  # fmt: skip
    for seed, level in ((0, 0.8), (1, 0.4)):  # steps 0 and 100 of 0.4's ramp differ at 100
        metrics = robotic_metrics(level, 2)
        metrics.loc[metrics["step"] > 100, "success"] = 0.0  # after learning: not compared
        write_cell(results, f"robotic-mas-s{seed}", robotic_config("mas", seed), metrics,
                   robotic_summary(level, stages, stages[1:]))  # fmt: skip
    check = _script("same_pretraining", results, reference, "--methods", "mas", "--before", "100")
    assert check.returncode == 0, check.stderr
    assert check.stdout == "mas: 1 of 2 seeds equal finetune's at steps <= 100; differing: [1]\n"

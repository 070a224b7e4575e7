"""The discrete testbeds' report numbers against hand computation: forward transfer whose CI
carries the reference's spread, each method minus fine-tuning with its own CI and the smallest
detectable difference, and the per-seed table they come from."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from forgetting_bench.metrics.power import minimum_detectable_difference
from forgetting_bench.report.results import Results
from forgetting_bench.testbeds.discrete_report import _transfer, per_seed, versus

WHOLE = {"finetune": [0.2, 0.3, 0.4], "bc": [0.5, 0.6, 0.9], "scratch": [0.1, 0.2, 0.3]}
"""Each cell's whole-task success (a flat curve: its AUC)."""
FAR_MEAN = {"finetune": [0.3, 0.5, 0.4], "bc": [1.0, 0.9, 1.0], "scratch": [0.0, 0.1, 0.0]}


def _results(whole: dict[str, list[float]]) -> tuple[Results, pd.DataFrame]:
    rows, tables = [], {}
    for method, values in whole.items():
        for seed, value in enumerate(values):
            run_id = f"minigrid-{method}-s{seed}"
            far = FAR_MEAN[method][seed]
            tables[run_id] = pd.DataFrame({"step": [0, 10], "success": [value, value],
                                           "far": [far, far]})  # fmt: skip
            rows.append({"run_id": run_id, "testbed": "minigrid", "method": method, "seed": seed,
                         "summary.far_mean": far, "summary.far_max_drop": 1 - far})  # fmt: skip
    runs = pd.DataFrame(rows)
    return Results(Path("."), runs, tables=tables), runs


def test_forward_transfer_s_interval_carries_the_reference_s_spread() -> None:
    """The same means, a reference whose seeds vary: the estimate is unchanged, the CI wider
    (a CI from the reference's mean alone would be the same)."""
    widths = []
    for scratch in ([0.2, 0.2, 0.2], [0.0, 0.2, 0.4]):
        results, runs = _results({**WHOLE, "scratch": scratch})
        reference = runs[runs["method"] == "scratch"]
        table = _transfer(results, runs, reference, ["success"]).set_index("method")
        assert table.loc["bc", "mean"] == pytest.approx((2 / 3 - 0.2) / 0.8)
        widths.append(table.loc["bc", "high"] - table.loc["bc", "low"])
    assert widths[1] > widths[0] + 0.05


def test_each_method_minus_fine_tuning_with_its_ci_and_detectable_difference() -> None:
    results, runs = _results(WHOLE)
    seeds = per_seed(results, runs, runs[runs["method"] == "scratch"])
    assert len(seeds) == 9 and seeds["reference"].sum() == 3
    bc = seeds[seeds["method"] == "bc"]
    assert np.allclose(bc["transfer.success"], (np.array(WHOLE["bc"]) - 0.2) / 0.8)
    table = versus(seeds).set_index("measure")
    assert set(table["method"]) == {"bc"}  # neither fine-tuning nor scratch against itself
    transfer = table.loc["forward transfer: whole task: − finetune"]
    assert transfer["mean"] == pytest.approx((2 / 3 - 0.3) / 0.8)
    far = table.loc["FAR: mean: − finetune"]
    assert far["mean"] == pytest.approx(np.mean(FAR_MEAN["bc"]) - np.mean(FAR_MEAN["finetune"]))
    assert far["low"] < far["mean"] < far["high"]
    mde = table.loc["FAR: mean: smallest detectable", "mean"]
    assert mde == pytest.approx(minimum_detectable_difference(FAR_MEAN["bc"], FAR_MEAN["finetune"]))

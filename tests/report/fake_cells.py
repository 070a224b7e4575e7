"""Fake run directories: cells written as the run-directory contract says, without running
(``from fake_cells import ...``: pytest puts this test directory on the path)."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from forgetting_bench.runs.rundir import (
    CELLS,
    COMPLETE,
    CONFIG,
    METRICS,
    RUN,
    SUMMARY,
)
from forgetting_bench.storage import manifest
from forgetting_bench.testbeds.robotic.run import RoboticConfig, resolved

SYSTEM = {"python": "3.11", "git_commit": "abc123", "code": "fingerprint-1"}


def write_cell(
    results: Path,
    run_id: str,
    config: dict[str, Any] | list,
    metrics: pd.DataFrame | str,
    summary: dict[str, Any] | None = None,
    system: dict[str, Any] | None = None,
) -> Path:
    """Write one complete cell (its ``COMPLETE`` vouching for the files as written: a garbage
    file passes the checksum and must be caught by reading it)."""
    path = results / CELLS / run_id
    path.mkdir(parents=True)
    if isinstance(config, dict):
        config = {**config, "run_id": run_id}
    (path / CONFIG).write_text(json.dumps(config))
    run = {"command": ["test"], "started_at": "2024-01-01T00:00:00+00:00"}
    (path / RUN).write_text(json.dumps({**run, "system": system or SYSTEM}))
    text = metrics if isinstance(metrics, str) else metrics.to_csv(index=False)
    (path / METRICS).write_text(text)
    (path / SUMMARY).write_text(json.dumps(summary or {}))
    seal(path)
    return path


def seal(path: Path) -> None:
    """(Re)write the cell's ``COMPLETE`` with the manifest of its files as they are now."""
    files = manifest(path, exclude={COMPLETE})
    (path / COMPLETE).write_text(json.dumps({"finished_at": "now", "files": files}))


def robotic_metrics(level: float, n_stages: int = 4, steps: int = 3) -> pd.DataFrame:
    """Metrics of a robotic cell whose success climbs linearly from 0 to ``level``; every stage
    and whole-sequence quantity follows it (all-solved at half of it), CKA at 1 - level / 2."""
    ramp = np.linspace(0.0, level, steps)
    columns: dict[str, Any] = {"step": np.arange(steps) * 100, "success": ramp}
    columns |= {"all_solved": ramp / 2, "success_det": ramp, "all_solved_det": ramp / 2}
    for k in range(n_stages):
        columns |= {f"stage{k}": ramp, f"stage{k}_det": ramp}
    columns |= {"expert_loglik": -ramp, "prior_loglik": -ramp, "kl_prior": ramp}
    columns |= {
        "cka/actor.layer0": 1 - ramp / 2,
        f"cka/actor.head{n_stages - 1}": 1 - ramp / 2,
        "cka/critic.qf0.layer0": 1 - ramp / 2,
    }
    return pd.DataFrame(columns)


def robotic_summary(level: float, stages: tuple[str, ...], pretrained: tuple[str, ...]) -> dict:
    summary: dict[str, Any] = {"success_final": level, "success_mean": level / 2}
    summary |= {"all_solved_final": level / 2, "all_solved_mean": level / 4}
    for k, stage in enumerate(stages):
        summary[f"stage{k}_mean"] = level / 2
        if stage in pretrained:
            forgetting = {"reference": 1.0, "max_drop": 1 - level, "drop_area": 0.1,
                          "steps_until_recovery": None}  # fmt: skip
            summary |= {f"stage{k}_{key}": value for key, value in forgetting.items()}
    return summary


def robotic_config(method: str, seed: int, **params: Any) -> dict[str, Any]:
    """A robotic cell's ``config.json`` at the default parameters (and ``params``), with the
    resolved sequence recorded as the runner records it."""
    config = RoboticConfig(**params)
    return {
        "testbed": "robotic",
        "method": method,
        "seed": seed,
        "params": asdict(config),
        "resolved": resolved(config),
    }


def legacy_config(method: str, seed: int, memory: int = 10_000, **params: Any) -> dict[str, Any]:
    """:func:`robotic_config` as cells wrote it before methods had parameters of their own: the
    method's ``coef`` (-1: its default) and BC's or EM's ``memory`` among the testbed's
    ``params``, no ``method_params``."""
    config = robotic_config(method, seed, **params)
    config["params"] |= {"coef": -1.0, "memory": memory}
    return config

"""The registry of testbeds and the methods each can run: what a matrix cell may name.

A *method* is a function ``(config, seed) -> RunResult``; the config is the testbed's frozen
dataclass, so a matrix's ``params`` are exactly that dataclass's fields. A resumable method also
takes the run directory (``work_dir``), where it keeps checkpoints and reports progress.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import partial
from typing import Any

from forgetting_bench.agents.reinforce import AppleConfig, run_apple
from forgetting_bench.errors import UnknownNameError
from forgetting_bench.experiment.result import RunResult
from forgetting_bench.experiment.robotic import METHODS as ROBOTIC_METHODS
from forgetting_bench.experiment.robotic import RoboticConfig, resolved, run_robotic
from forgetting_bench.testbeds.two_state_mdp import MDPConfig, run_mdp


@dataclass(frozen=True)
class Method:
    """One way of training on a testbed."""

    description: str
    run: Callable[..., RunResult]
    """``run(config, seed)``, or ``run(config, seed, work_dir=...)`` when ``resumable``."""
    resumable: bool = False
    """Checkpoints into (and resumes from) the run directory it is given as ``work_dir``."""


@dataclass(frozen=True)
class Testbed:
    """A testbed: its config dataclass and the methods that run on it."""

    description: str
    config: type
    methods: Mapping[str, Method]
    resolve: Callable[[Any], dict[str, Any]] | None = None
    """``config -> what its names stand for now`` (e.g. a sequence's stages), recorded in each
    cell's ``config.json`` as ``resolved``, so results are read as they were made."""

    def method(self, name: str) -> Method:
        try:
            return self.methods[name]
        except KeyError:
            raise UnknownNameError("method", name, list(self.methods)) from None


TESTBEDS: dict[str, Testbed] = {
    "mdp": Testbed(
        "two-state MDP of FPC Fig. 2 and App. A: exact gradient ascent on v0(theta)",
        MDPConfig,
        {"finetune": Method("projected gradient ascent from the pre-trained theta0", run_mdp)},
    ),
    "apple": Testbed(
        "AppleRetrieval of FPC App. A.1: REINFORCE (Algorithm 1), a two-parameter sigmoid policy",
        AppleConfig,
        {
            "finetune": Method(
                "pre-train on phase 2, then fine-tune on the full task",
                partial(run_apple, pretrain=True),
            ),
            "scratch": Method(
                "train on the full task from a random init (the forward-transfer baseline)",
                partial(run_apple, pretrain=False),
            ),
        },
    ),
    "robotic": Testbed(
        "RoboticSequence of FPC 3.1 (Algorithm 2): SAC fine-tuning of a pre-trained agent",
        RoboticConfig,
        {
            method: Method(description, partial(run_robotic, method=method), resumable=True)
            for method, description in ROBOTIC_METHODS.items()
        },
        resolve=resolved,
    ),
}


def testbed(name: str) -> Testbed:
    """The registered testbed ``name``; :class:`UnknownNameError` lists the valid ones."""
    try:
        return TESTBEDS[name]
    except KeyError:
        raise UnknownNameError("testbed", name, list(TESTBEDS)) from None

"""AppleRetrieval as a testbed of the matrix runner."""

from __future__ import annotations

from forgetting_bench.methods import MethodConfig
from forgetting_bench.runs.result import RunResult
from forgetting_bench.testbeds import Testbed
from forgetting_bench.testbeds.apple.reinforce import AppleConfig, run_apple
from forgetting_bench.testbeds.apple.report import section


def run(config: AppleConfig, seed: int, method: MethodConfig) -> RunResult:
    """``finetune``: pre-train on phase 2, then fine-tune on the full task; ``scratch``: train
    on the full task from a random init."""
    return run_apple(config, seed, pretrain=not method.from_scratch)


TESTBED = Testbed(
    "AppleRetrieval of FPC App. A.1: REINFORCE (Algorithm 1), a two-parameter sigmoid policy",
    AppleConfig,
    run,
    methods=("finetune", "scratch"),
    report=section,
)

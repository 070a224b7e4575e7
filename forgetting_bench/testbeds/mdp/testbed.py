"""The two-state MDP as a testbed of the matrix runner."""

from __future__ import annotations

from forgetting_bench.methods import MethodConfig
from forgetting_bench.runs.result import RunResult
from forgetting_bench.testbeds import Testbed
from forgetting_bench.testbeds.mdp.report import section
from forgetting_bench.testbeds.mdp.two_state_mdp import MDPConfig, run_mdp


def run(config: MDPConfig, seed: int, method: MethodConfig) -> RunResult:
    """``finetune`` is the only method: projected gradient ascent from the pre-trained θ0."""
    return run_mdp(config, seed)


TESTBED = Testbed(
    "two-state MDP of FPC Fig. 2 and App. A: exact gradient ascent on v0(theta)",
    MDPConfig,
    run,
    methods=("finetune",),
    report=section,
)

"""RoboticSequence as a testbed of the matrix runner."""

from __future__ import annotations

from forgetting_bench.testbeds import Testbed
from forgetting_bench.testbeds.robotic.run import (
    RoboticConfig,
    batchable,
    check,
    resolved,
    run_robotic,
    run_robotic_seeds,
)
from forgetting_bench.testbeds.robotic.section import section

TESTBED = Testbed(
    "RoboticSequence of FPC 3.1 (Algorithm 2): SAC or PPO fine-tuning of a pre-trained agent",
    RoboticConfig,
    run_robotic,
    resumable=True,
    resolve=resolved,
    check=check,
    report=section,
    run_seeds=run_robotic_seeds,
    can_batch=batchable,
)

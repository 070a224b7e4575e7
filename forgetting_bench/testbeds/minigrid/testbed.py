"""MiniGrid's state-coverage setting as a testbed of the matrix runner."""

from __future__ import annotations

from forgetting_bench.testbeds import Testbed
from forgetting_bench.testbeds.minigrid.report import section
from forgetting_bench.testbeds.minigrid.run import MiniGridConfig, check, resolved, run_minigrid

TESTBED = Testbed(
    "MiniGrid multi-room state coverage (FPC's Montezuma setting at CPU scale): PPO "
    "pre-trained from the far rooms, fine-tuned from the first",
    MiniGridConfig,
    run_minigrid,
    resumable=True,
    resolve=resolved,
    check=check,
    report=section,
)

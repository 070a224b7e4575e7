"""What one cell of a matrix returns to the runner."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd


@dataclass(frozen=True)
class RunResult:
    """The outcome of one run (one cell: testbed, method, parameters, seed)."""

    metrics: pd.DataFrame
    """One row per evaluation point; the first column is ``step`` (the testbed's unit of training
    progress: ascent iterations for the two-state MDP, episodes for AppleRetrieval), the others are
    numeric metrics documented in the run-directory contract."""
    summary: dict[str, Any] = field(default_factory=dict)
    """JSON-ready headline numbers of the run (final values, forgetting summaries)."""
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    """Larger per-run data (probe states, per-state probe values), saved as ``arrays.npz``."""

    def __post_init__(self) -> None:
        assert list(self.metrics.columns[:1]) == ["step"], self.metrics.columns

"""forgetting-bench: forgetting of pre-trained capabilities when fine-tuning RL agents."""

from __future__ import annotations

# First, before numpy and torch load: the numeric code paths that make a run's bits the same
# on every x86 CPU (forgetting_bench.numerics); the processes started from here inherit them.
from forgetting_bench import numerics as _numerics

_numerics.pin()

from forgetting_bench import testbeds as _testbeds  # noqa: E402, F401 (registers the gymnasium ids)
from forgetting_bench.provenance import VERSION as __version__  # noqa: E402

__all__ = ["__version__"]

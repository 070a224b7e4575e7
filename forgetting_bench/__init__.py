"""forgetting-bench: forgetting of pre-trained capabilities when fine-tuning RL agents."""

from __future__ import annotations

from forgetting_bench import testbeds as _testbeds  # noqa: F401 (registers the gymnasium ids)
from forgetting_bench.provenance import VERSION as __version__

__all__ = ["__version__"]

"""Every seed of a run derived from the run's seed, a purpose and an index (``SeedSequence``).

A run has one seed; everything random it does draws from seeds that :func:`derive_seed` makes
from ``(run seed, purpose, index)``. Different purposes or indices give independent streams, and
so do different run seeds: unlike arithmetic offsets (``1_000_000 + 1000·seed + i``), seeds of
one run never reappear in another run or for another purpose.

>>> derive_seed(0, "evaluation", 3) == derive_seed(0, "evaluation", 3)
True
>>> derive_seed(0, "evaluation", 3) != derive_seed(1, "evaluation", 3)
True
"""

from __future__ import annotations

import hashlib

import numpy as np


def _purpose_word(purpose: str) -> int:
    """A stable 32-bit number for ``purpose`` (the same in every process and Python version)."""
    return int.from_bytes(hashlib.sha256(purpose.encode()).digest()[:4], "little")


def derive_seed(seed: int, purpose: str, index: int = 0) -> int:
    """A 63-bit seed for the ``index``-th draw of ``purpose`` in the run seeded ``seed``.

    Args:
        seed: the run's seed (>= 0).
        purpose: what the seed is for, e.g. ``"evaluation"``, ``"probe-states"``,
            ``"pretrain/expert-data"``; a stable name, since changing it changes the numbers.
        index: which of the purpose's draws (>= 0): an episode, an evaluation point, a chunk.
    """
    if seed < 0 or index < 0:
        raise ValueError(f"seed and index must be >= 0, got seed={seed}, index={index}")
    words = np.random.SeedSequence([seed, _purpose_word(purpose), index]).generate_state(2)
    return (int(words[0]) << 31) ^ int(words[1])

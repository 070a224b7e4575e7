"""Draws that leave a run's random streams where they were: an evaluation between two training
chunks, say.

SB3 samples training's actions from torch's process-wide generator and its replay batches from
numpy's, so anything else that draws from them between two chunks (a stochastic evaluation)
changes what training draws next: the run would depend on how many episodes the evaluation
played. Inside :func:`own_generators` it draws from its own seed instead, and training goes on
as if it had never run.
"""

from __future__ import annotations

import random
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch


@contextmanager
def own_generators(seed: int) -> Iterator[None]:
    """Run the block on the process-wide generators seeded from ``seed`` (>= 0; torch's CPU
    one, numpy's legacy global one and Python's), then put each back in the state it was in.

    What the block draws is a function of ``seed`` alone (pass
    :func:`~forgetting_bench.seeding.derive_seed` of the run's seed, a purpose and the step),
    and what runs after the block draws as if it had never run. CUDA's generators are left
    alone: every agent here acts on the CPU.
    """
    states = torch.get_rng_state(), np.random.get_state(), random.getstate()
    try:
        torch.default_generator.manual_seed(seed)
        np.random.seed(seed % 2**32)  # the legacy generator takes 32 bits
        random.seed(seed)
        yield
    finally:
        torch.set_rng_state(states[0])
        np.random.set_state(states[1])
        random.setstate(states[2])

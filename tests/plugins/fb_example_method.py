"""An example plugin (docs/extending.md): the method ``bc+l2``, behavioural cloning of π_pre and
an L2 pull towards its trunk at once, from the registered regularisers ``bc`` and ``l2``."""

from __future__ import annotations

from forgetting_bench import registry
from forgetting_bench.methods import Method, Uses

BC_L2 = Method(
    "behavioural cloning of π_pre and L2 towards its trunk, together",
    regularisers=(
        Uses("bc"),  # parameters coef, memory_size, batch_size (its seed is the run's)
        Uses("l2", prefix="l2_", fixed={"target": "actor"}, defaults={"coef": 1.0}),
    ),
)

registry.methods.register("bc+l2", BC_L2)

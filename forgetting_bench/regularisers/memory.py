"""A fixed memory of pre-training states and per-state targets, replayed in seeded random batches
(BC's π_pre outputs, BCEL's expert actions)."""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Mapping
from typing import ClassVar

import numpy as np
import torch
from torch import Tensor, nn
from typing_extensions import override

from forgetting_bench.errors import CheckpointError, ConfigError
from forgetting_bench.regularisers.base import (
    PretrainData,
    Regulariser,
    check_keys,
    require_data,
    strip_prefix,
)
from forgetting_bench.regularisers.functional import DistParams, sb3_dist_params


def seeded_subset(n: int, size: int, seed: int) -> Tensor:
    """``(min(n, size),)`` indices into ``n`` rows: all of them if ``n <= size``, else ``size``
    distinct ones drawn at random under ``seed``, in increasing order (same seed, same subset)."""
    if n <= size:
        return torch.arange(n)
    generator = torch.Generator().manual_seed(seed)
    return torch.randperm(n, generator=generator)[:size].sort().values


class StateMemory:
    """Up to ``capacity`` rows of named tensors (all with the same leading axis ``n``), sampled
    ``batch_size`` rows at a time, with replacement.

    Both the subset kept (when more rows are offered than fit) and the batches are drawn from
    generators seeded by ``seed`` (split with ``numpy.random.SeedSequence``): the same seed keeps
    the same subset and draws the same batches. The rows and the batch generator's state go into
    :meth:`state_dict`, so a restored memory continues the same sequence of batches.
    """

    def __init__(self, capacity: int, batch_size: int, seed: int) -> None:
        if capacity < 1:
            raise ConfigError(f"memory_size must be >= 1, got {capacity}")
        if batch_size < 1:
            raise ConfigError(f"batch_size must be >= 1, got {batch_size}")
        self.capacity, self.batch_size = capacity, batch_size
        subset_seed, batch_seed = np.random.SeedSequence(seed).generate_state(2)
        self._subset_seed = int(subset_seed)
        self._batches = torch.Generator().manual_seed(int(batch_seed))
        self.rows: dict[str, Tensor] | None = None

    def __len__(self) -> int:
        return 0 if self.rows is None else len(next(iter(self.rows.values())))

    def keep_indices(self, n: int) -> Tensor:
        """``(min(n, capacity),)`` the rows kept of ``n`` offered (:func:`seeded_subset`)."""
        return seeded_subset(n, self.capacity, self._subset_seed)

    def store(self, rows: dict[str, Tensor]) -> None:
        """Keep ``rows`` (already subset with :meth:`keep_indices`), detached copies."""
        lengths = {len(value) for value in rows.values()}
        assert len(lengths) == 1 and 0 < min(lengths) <= self.capacity, lengths
        self.rows = {key: value.detach().clone() for key, value in rows.items()}

    def sample(self) -> dict[str, Tensor]:
        """A random batch: ``{key: (batch_size, ...)}``."""
        assert self.rows is not None
        index = torch.randint(len(self), (self.batch_size,), generator=self._batches)
        return {key: value[index.to(value.device)] for key, value in self.rows.items()}

    def state_dict(self) -> dict[str, Tensor]:
        """``memory.<key>`` for each stored tensor and ``sampler_state`` (the batch generator);
        ``{}`` while empty."""
        if self.rows is None:
            return {}
        state = {f"memory.{key}": value for key, value in self.rows.items()}
        state["sampler_state"] = self._batches.get_state()
        return state

    def load_state_dict(self, state: Mapping[str, Tensor]) -> None:
        """Restore what :meth:`state_dict` returned (``{}``: empty); without ``sampler_state``
        the batch generator goes on from where it is."""
        rows = strip_prefix(state, "memory.")
        if len({len(value) for value in rows.values()}) > 1:
            lengths = {key: len(value) for key, value in rows.items()}
            raise CheckpointError(f"memory state: columns of different lengths {lengths}")
        self.rows = rows or None
        if "sampler_state" in state:
            self._batches.set_state(state["sampler_state"])


class MemoryRegulariser(Regulariser):
    """Base of the regularisers that replay stored pre-training states with per-state targets
    (BC, BCEL): ``start`` fills a :class:`StateMemory` with what :meth:`_rows` returns for the
    kept states; ``penalty`` draws a batch of it; the memory is the saved state. Actor only.

    The state is ``memory.<column>`` for each stored column (one of :attr:`columns`) and
    ``sampler_state``; a strict load refuses missing and unexpected keys, ``strict=False``
    ignores unexpected keys and a missing ``sampler_state`` (the batches then differ from the
    saved run's), but never a missing column.
    """

    columns: ClassVar[tuple[frozenset[str], ...]]
    """The sets of columns a memory may store, one per kind of policy (Gaussian, categorical)."""

    def __init__(
        self,
        coef: float = 1.0,
        memory_size: int = 10_000,
        batch_size: int = 128,
        seed: int = 0,
        dist_params: DistParams = sb3_dist_params,
    ) -> None:
        super().__init__(coef, "actor")
        self.memory = StateMemory(memory_size, batch_size, seed)
        self.dist_params = dist_params

    @abstractmethod
    def _rows(self, network: nn.Module, data: PretrainData, keep: Tensor) -> dict[str, Tensor]:
        """What to store for the kept states ``data.observations[keep]``, on ``network``'s
        device: ``{key: (len(keep), ...)}``."""

    @override
    def start(self, network: nn.Module, data: PretrainData | None) -> None:
        data = require_data(self, data)
        keep = self.memory.keep_indices(len(data.observations))
        self.memory.store(self._rows(network, data, keep))

    def _batch(self) -> dict[str, Tensor]:
        """A random batch of the memory, ``{key: (batch_size, ...)}``."""
        self._started(self.memory.rows)
        return self.memory.sample()

    @override
    def state_dict(self) -> dict[str, Tensor]:
        return self.memory.state_dict()

    @override
    def load_state_dict(self, state: Mapping[str, Tensor], strict: bool = True) -> None:
        if not state:
            self.memory.load_state_dict({})
            return
        stored = {key.removeprefix("memory.") for key in state if key.startswith("memory.")}
        # The kind of memory the state is closest to names what is missing.
        kind = max(self.columns, key=lambda columns: len(columns & stored))
        wanted = {f"memory.{column}" for column in kind} | {"sampler_state"}
        missing = wanted - state.keys() if strict else wanted - state.keys() - {"sampler_state"}
        check_keys(self, missing, state.keys() - wanted, strict)
        self.memory.load_state_dict({key: value for key, value in state.items() if key in wanted})

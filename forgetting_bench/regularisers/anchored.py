"""Weight-space regularisers: a penalty on how far the protected parameters moved from θ_pre."""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Mapping
from typing import Literal

import torch
from torch import nn
from typing_extensions import override

from forgetting_bench.regularisers.base import (
    ParameterSelector,
    PretrainData,
    Regulariser,
    check_keys,
    shared_parameters,
    strip_prefix,
    verify_anchors,
)


class AnchoredRegulariser(Regulariser):
    """Adds ``coef · distance(θ, θ_pre)`` over the protected parameters; a subclass says what
    the distance is (:meth:`distance`: L2's squared one, or the L1 of ``docs/extending.md``).

    ``start`` keeps a detached copy of the selected parameters as the anchors θ_pre. The state is
    ``anchor.<parameter name>`` for each; a strict load refuses other keys, and :meth:`verify`
    (the first ``penalty`` after the load) refuses a state that lacks an anchor for a parameter
    ``parameters`` selects or has one for a parameter the network does not have.
    ``strict=False`` keeps the anchors it is given (parameters without one are then not
    protected) and ignores other keys.
    """

    def __init__(
        self,
        coef: float,
        target: Literal["actor", "critic"] = "actor",
        parameters: ParameterSelector | None = None,
    ) -> None:
        super().__init__(coef, target)
        self.parameters = parameters or shared_parameters
        self._anchors: dict[str, torch.Tensor] | None = None
        self._unverified = False  # a strict load whose anchors the network has not checked

    @abstractmethod
    def distance(
        self, params: Mapping[str, torch.Tensor], anchors: Mapping[str, torch.Tensor]
    ) -> torch.Tensor:
        """How far ``params`` are from the ``anchors`` (the parameters of that name), unscaled."""

    @override
    def start(self, network: nn.Module, data: PretrainData | None) -> None:
        self._anchors = {
            name: param.detach().clone() for name, param in self.parameters(network).items()
        }
        self._unverified = False

    @override
    def penalty(self, network: nn.Module, observations: torch.Tensor) -> torch.Tensor:
        if self._unverified:
            self.verify(network)
        anchors = self._started(self._anchors)
        # Anchors name what is protected (chosen at start), so later freezing does not matter.
        return self.coef * self.distance(dict(network.named_parameters()), anchors)

    @override
    def state_dict(self) -> dict[str, torch.Tensor]:
        anchors = self._anchors or {}
        return {f"anchor.{name}": value for name, value in anchors.items()}

    @override
    def load_state_dict(self, state: Mapping[str, torch.Tensor], strict: bool = True) -> None:
        check_keys(self, (), [key for key in state if not key.startswith("anchor.")], strict)
        self._anchors = strip_prefix(state, "anchor.") if state else None
        self._unverified = strict and self._anchors is not None

    @override
    def verify(self, network: nn.Module) -> None:
        verify_anchors(self, self._started(self._anchors), self.parameters(network), network)
        self._unverified = False

"""Adam for weights stacked on a seed axis, each seed at its own step.

S Adam optimisers of S networks are one Adam over the stacked weights — Adam is elementwise —
except for the step count in the bias corrections, which differs between seeds whose
optimisers did not take the same number of steps (π_pre's critic fitted on a different number
of batches per seed). :class:`SeedAdam` keeps a step per seed; :func:`stack_adam` and
:func:`unstack_adam` move the state of S ``torch.optim.Adam`` in and out of it.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch
from torch import Tensor, nn
from torch.optim.adam import adam

from forgetting_bench.errors import ConfigError


class SeedAdam(torch.optim.Optimizer):
    """``torch.optim.Adam`` for parameters ``(S, ...)`` whose seeds count their steps apart:
    ``state["step"]`` is ``(S,)``. Each seed's slice of each parameter is one tensor of
    ``torch.optim.adam.adam`` (the functional Adam, fused), with its seed's step, so seed k moves
    exactly as its own Adam would, in one fused call for all."""

    def __init__(
        self,
        params: Iterable[nn.Parameter],
        lr: float = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        weight_decay: float = 0.0,
    ) -> None:
        super().__init__(params, dict(lr=lr, betas=betas, eps=eps, weight_decay=weight_decay))

    @torch.no_grad()
    def step(self, closure: None = None) -> None:  # type: ignore[override]
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            params, grads, exp_avgs, exp_avg_sqs, steps = self._slices(group)
            if params:
                adam(
                    params, grads, exp_avgs, exp_avg_sqs, [], steps, fused=True, amsgrad=False,
                    beta1=beta1, beta2=beta2, lr=group["lr"], weight_decay=group["weight_decay"],
                    eps=group["eps"], maximize=False,
                )  # fmt: skip

    def _slices(self, group: dict) -> tuple[list[Tensor], ...]:
        """Per seed, views of every parameter with a gradient, of its gradient, moments and
        step: updated in place, they update the stack. Kept while the gradients are the same
        tensors (``zero_grad(set_to_none=False)`` keeps them)."""
        with_grad = [p for p in group["params"] if p.grad is not None]
        key = [(id(p), id(p.grad)) for p in with_grad]
        cached = group.get("_slices")
        if cached is not None and cached[0] == key:
            return cached[1]
        columns: tuple[list[Tensor], ...] = ([], [], [], [], [])
        for param in with_grad:
            state = self.state[param]
            if not state:
                state["step"] = torch.zeros(len(param), device=param.device)
                state["exp_avg"] = torch.zeros_like(param)
                state["exp_avg_sq"] = torch.zeros_like(param)
            tensors = (param, param.grad, state["exp_avg"], state["exp_avg_sq"], state["step"])
            for column, tensor in zip(columns, tensors, strict=True):
                column.extend(tensor.unbind())
        group["_slices"] = (key, columns)
        return columns

    def state_dict(self) -> dict:  # the cached views are not state
        state = super().state_dict()
        for group in state["param_groups"]:
            group.pop("_slices", None)
        return state


def stack_adam(
    optimizers: Sequence[torch.optim.Optimizer], params: Sequence[nn.Parameter]
) -> SeedAdam:
    """One :class:`SeedAdam` over ``params`` (stacked, in the order each optimiser holds its
    own), with the settings of ``optimizers`` (S ``torch.optim.Adam``, the same settings) and
    each one's state: its moments stacked, its step count, a member that never stepped at 0."""
    first = optimizers[0]
    for optimizer in optimizers:
        settings = optimizer.defaults
        if type(optimizer) is not torch.optim.Adam or settings["amsgrad"] or settings["maximize"]:
            raise ConfigError("seed batching needs the members' optimisers to be plain Adam")
        if any(settings[key] != first.defaults[key] for key in ("lr", "betas", "eps")):
            raise ConfigError("the members' optimisers have different settings")
    settings = {key: first.defaults[key] for key in ("lr", "betas", "eps", "weight_decay")}
    stacked = SeedAdam(params, **settings)
    owns = [optimizer.param_groups[0]["params"] for optimizer in optimizers]
    for i, param in enumerate(params):
        pairs = zip(optimizers, owns, strict=True)
        mine = [(optimizer.state.get(own[i], {}), own[i]) for optimizer, own in pairs]
        if not any(state for state, _ in mine):
            continue
        steps = [float(state.get("step", 0)) for state, _ in mine]
        stacked.state[param] = {"step": torch.tensor(steps, device=param.device)}
        for key in ("exp_avg", "exp_avg_sq"):
            moments = [state.get(key, torch.zeros_like(own)) for state, own in mine]
            stacked.state[param][key] = torch.stack(moments).to(param)
    return stacked


@torch.no_grad()
def unstack_adam(stacked: SeedAdam, k: int, member: torch.optim.Optimizer) -> None:
    """Seed k's part of ``stacked``'s state into the member's ``torch.optim.Adam`` (the
    parameters match by position: :func:`stack_adam` keeps the member's order)."""
    params = zip(member.param_groups[0]["params"], stacked.param_groups[0]["params"], strict=True)
    for own, param in params:
        state = stacked.state.get(param)
        if not state or state["step"][k] == 0:
            continue
        member.state[own] = {
            "step": torch.tensor(float(state["step"][k])),
            "exp_avg": state["exp_avg"][k].to(own.device, copy=True),
            "exp_avg_sq": state["exp_avg_sq"][k].to(own.device, copy=True),
        }

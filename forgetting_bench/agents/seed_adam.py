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
from torch import nn

from forgetting_bench.errors import ConfigError


class SeedAdam(torch.optim.Optimizer):
    """``torch.optim.Adam``'s update (no AMSGrad, no decoupled weight decay) for parameters
    ``(S, ...)``, with ``state["step"]`` a ``(S,)`` count per seed: seed k's slice moves as
    seed k's own Adam would (the bias corrections in float64, as Adam's Python scalars)."""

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
            for param in group["params"]:
                if param.grad is None:
                    continue
                grad = param.grad
                if group["weight_decay"]:
                    grad = grad.add(param, alpha=group["weight_decay"])
                state = self.state[param]
                if not state:
                    state["step"] = torch.zeros(len(param), dtype=torch.float64)
                    state["exp_avg"] = torch.zeros_like(param)
                    state["exp_avg_sq"] = torch.zeros_like(param)
                state["step"] += 1
                state["exp_avg"].lerp_(grad, 1 - beta1)
                state["exp_avg_sq"].mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
                step, shape = state["step"], (-1,) + (1,) * (param.dim() - 1)
                step_size = (group["lr"] / (1 - beta1**step)).to(param).view(shape)
                correction2 = (1 - beta2**step).sqrt().to(param).view(shape)
                denom = (state["exp_avg_sq"].sqrt() / correction2).add_(group["eps"])
                param.addcdiv_(state["exp_avg"] * step_size, denom, value=-1)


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
        stacked.state[param] = {"step": torch.tensor(steps, dtype=torch.float64)}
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

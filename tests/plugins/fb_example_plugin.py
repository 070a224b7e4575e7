"""An example plugin (docs/extending.md): the regulariser ``l1`` and the testbed ``quadratic``.

A matrix names this module in ``plugins = ["fb_example_plugin"]`` (with its folder on
``PYTHONPATH``), or an installed package names it in an entry point of the group
``forgetting_bench.plugins``; either way, importing it registers both. ``l1`` is then also a
method (fine-tuning with it alone, ``params.l1.coef`` in a matrix) on every testbed that runs
any method.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd
import torch
from torch import nn
from typing_extensions import override

from forgetting_bench import registry
from forgetting_bench.config import require
from forgetting_bench.methods import MethodConfig
from forgetting_bench.regularisers.anchored import AnchoredRegulariser
from forgetting_bench.report.results import Results
from forgetting_bench.runs.result import RunResult
from forgetting_bench.seeding import derive_seed
from forgetting_bench.testbeds import Testbed


class L1(AnchoredRegulariser):
    """Adds ``coef · Σ_i |θ_i − θ_pre,i|`` over the protected parameters: a pull towards π_pre
    whose price per unit of distance does not fall as a parameter nears its anchor (unlike L2's),
    so a parameter the new task needs little moves not at all.

    Args:
        coef: λ, the weight of the penalty (per unit of parameter).
        target: which network the agent passes, ``"actor"`` or ``"critic"``.

    The protected parameters are the network's shared trunk
    (:func:`~forgetting_bench.regularisers.base.shared_parameters`); the anchors, the state
    (``anchor.<parameter name>``) and its checks are L2's
    (:class:`~forgetting_bench.regularisers.anchored.AnchoredRegulariser`).
    """

    name = "l1"
    summary = "L1 towards the pre-trained parameters of the shared trunk"

    def __init__(self, coef: float = 1.0, target: Literal["actor", "critic"] = "actor") -> None:
        super().__init__(coef, target)

    @override
    def distance(
        self, params: Mapping[str, torch.Tensor], anchors: Mapping[str, torch.Tensor]
    ) -> torch.Tensor:
        return torch.stack([(params[name] - a).abs().sum() for name, a in anchors.items()]).sum()


registry.regularisers.register("l1", L1)


@dataclass(frozen=True)
class QuadraticConfig:
    """Fine-tuning one weight θ from the pre-training task's optimum to a new task's: the loss
    is ``(θ − optimum)²``, what was learnt is ``(θ − pretrained_optimum)²``."""

    pretrained_optimum: float = 0.0
    """The pre-training task's optimum: θ_pre, where fine-tuning starts."""
    optimum: float = 1.0
    """The fine-tuning task's optimum."""
    steps: int = 100
    """Gradient steps of fine-tuning."""
    eval_every: int = 10
    """Steps between evaluation points."""
    learning_rate: float = 0.1
    """Step size of plain gradient descent."""
    noise: float = 0.1
    """Standard deviation of the Gaussian noise added to each gradient (0: deterministic)."""

    def __post_init__(self) -> None:
        require(self.steps >= 1 and self.eval_every >= 1, "steps and eval_every must be >= 1")
        require(
            self.steps % self.eval_every == 0,
            f"invalid steps={self.steps}; valid: a multiple of eval_every={self.eval_every}",
        )
        require(self.learning_rate > 0, f"invalid learning_rate={self.learning_rate}; valid: > 0")
        require(self.noise >= 0, f"invalid noise={self.noise}; valid: >= 0")


class Weight(nn.Module):
    """The one parameter θ, as a network, so that weight-space regularisers protect it."""

    def __init__(self, value: float) -> None:
        super().__init__()
        self.theta = nn.Parameter(torch.tensor(value, dtype=torch.float64))


def run_quadratic(config: QuadraticConfig, seed: int, method: MethodConfig) -> RunResult:
    """Gradient descent on the new task, from θ_pre (or, for ``scratch``, from θ ~ N(0, 1)),
    with every regulariser of ``method`` added to the loss.

    ``metrics``: per evaluation point ``step``, ``theta``, ``loss`` (the new task's, without the
    penalties) and ``pretrained_loss`` (the forgetting: 0 at θ_pre); ``summary``: their final
    values.
    """
    noise = np.random.default_rng(derive_seed(seed, "quadratic/gradient-noise"))
    start = config.pretrained_optimum
    if method.from_scratch:
        start = float(np.random.default_rng(derive_seed(seed, "quadratic/init")).normal())
    weight = Weight(start)
    regularisers = method.regularisers(seed)
    for regulariser in regularisers:  # the toy has one network: every regulariser protects it
        regulariser.start(weight, None)
    optimiser = torch.optim.SGD(weight.parameters(), lr=config.learning_rate)
    no_observations = torch.zeros((0, 1), dtype=torch.float64)
    rows = []
    for step in range(config.steps + 1):
        theta = weight.theta.item()
        if step % config.eval_every == 0:
            rows.append({
                "step": step,
                "theta": theta,
                "loss": (theta - config.optimum) ** 2,
                "pretrained_loss": (theta - config.pretrained_optimum) ** 2,
            })  # fmt: skip
        if step == config.steps:
            break
        optimiser.zero_grad()
        loss = (weight.theta - config.optimum) ** 2
        for regulariser in regularisers:
            loss = loss + regulariser.penalty(weight, no_observations)
        loss.backward()
        weight.theta.grad += config.noise * noise.standard_normal()
        optimiser.step()
    metrics = pd.DataFrame(rows)
    summary = {key: float(metrics[key].iloc[-1]) for key in ("theta", "loss", "pretrained_loss")}
    return RunResult(metrics, summary)


def quadratic_section(results: Results, out: Path) -> list[str]:
    """The report's section: per method, the final θ and both losses, mean over seeds (a
    section may also write tables and figures under ``out``, see ``report.page``)."""
    runs = results.of("quadratic")
    columns = {f"summary.{key}": key for key in ("theta", "loss", "pretrained_loss")}
    table = runs.groupby("method")[list(columns)].mean().rename(columns=columns)
    return ["## Quadratic (an example plugin)", "", table.to_markdown(floatfmt=".3f"), ""]


registry.testbeds.register(
    "quadratic",
    Testbed(
        "a 1-D quadratic: fine-tune one weight towards a new optimum (an example plugin)",
        QuadraticConfig,
        run_quadratic,
        methods=("finetune", "scratch", "l1", "l2"),
        report=quadratic_section,
    ),
)

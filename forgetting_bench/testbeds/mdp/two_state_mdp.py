"""The two-state MDP of FPC (Fig. 2, App. A): forgetting of pre-trained capabilities in one number.

States s0 (CLOSE, where every episode starts) and s1 (FAR, reachable only through s0); a single
action; the policy is one parameter θ ∈ [0, 1]:

- from s0: to s1 with probability θ, reward 1; stay in s0 with probability 1 − θ, reward r0;
- from s1: stay with probability f(θ), reward 1; back to s0 with probability 1 − f(θ), reward r1.

θ drives the behaviour in *both* states through f, so improving s0 changes s1: the shared
parameters of a network in miniature. With discount γ = 0.9 the best value is 1/(1 − γ) = 10, at
θ = 1 where f = 1. *Fine-tuning* is projected gradient ascent on v0(θ) from a pre-trained θ0.

Two scenarios (:data:`SCENARIOS`):

- ``state-coverage``: the policy was pre-trained on s1 only (θ0 = 0, f(0) = 1: perfect in FAR) but
  the fine-tuning episode starts in s0, which it never leaves. Raising θ to reach s1 lowers f
  (FAR is forgotten: f = 7/9 at the end), so the ascent stops at an interior local maximum
  (θ = 1/9, v0 = 20/9) and never finds θ = 1.
- ``imperfect-cloning``: the policy imitates the optimum θ = 1 imperfectly (θ0 = 1 − ε), so f is
  slightly below 1 and the agent falls back from s1 to s0. v0 dips towards the kink of f at
  θ = 1 − ε/2 before rising to 10 at θ = 1, so the gradient at θ0 points *away* from the
  optimum next to it: the ascent walks θ down to ≈ 0.08 (v0 ≈ 9.93), unlearning the cloned move
  to s1 and settling for the 0.99 per step of staying in s0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol, TypeVar

import numpy as np
import pandas as pd
import torch
from numpy.typing import ArrayLike

from forgetting_bench.config import require
from forgetting_bench.errors import UnknownNameError
from forgetting_bench.runs.result import RunResult

T = TypeVar("T", float, np.ndarray, torch.Tensor)

IMPERFECT_CLONING_EPS = 0.05
"""ε of the imperfect-cloning scenario: how far the cloned θ0 lies from the optimum θ = 1."""


class StayProbability(Protocol):
    """f(θ), elementwise: a float, numpy array or torch tensor in, the same kind and shape out."""

    def __call__(self, theta: T, /) -> T: ...


def state_coverage_f(theta: T) -> T:
    """f(θ) = 2|θ − 0.5| of the state-coverage scenario (probability of staying in s1).

    Elementwise over a float, a numpy array or a torch tensor (differentiable).
    """
    return 2 * abs(theta - 0.5)


def imperfect_cloning_f(theta: T, eps: float = IMPERFECT_CLONING_EPS) -> T:
    """f(θ) of the imperfect-cloning scenario (probability of staying in s1).

    f(θ) = 1 − ε/(1 − ε/2)·θ for θ ≤ 1 − ε/2 and 2θ − 1 above it; the two lines meet at
    θ = 1 − ε/2 (f = 1 − ε). Elementwise over a float, a numpy array or a torch tensor.
    """
    falling = 1 - eps / (1 - eps / 2) * theta
    rising = 2 * theta - 1
    # The falling line lies above the rising one exactly left of their crossing, so f is their
    # maximum; max(a, b) = (a + b + |a − b|)/2 needs only arithmetic and abs, which numpy and
    # torch (with autograd) both provide, where np.where would break the autograd graph.
    return (falling + rising + abs(falling - rising)) / 2


@dataclass(frozen=True)
class Scenario:
    """One instance of the two-state MDP: rewards, the coupling f and the pre-trained start."""

    name: str
    """Identifier (the key in :data:`SCENARIOS` for the built-in ones)."""
    f: StayProbability
    """f(θ): probability of staying in s1 under policy θ, a function [0, 1] → [0, 1] that works
    elementwise on floats, numpy arrays and torch tensors (it is differentiated with autograd)."""
    r0: float
    """Reward for staying in s0."""
    r1: float
    """Reward for falling back from s1 to s0."""
    theta0: float
    """Pre-trained policy parameter, where fine-tuning starts (in [0, 1])."""
    gamma: float = 0.9
    """Discount factor, in [0, 1)."""

    def __post_init__(self) -> None:
        require(0 <= self.gamma < 1, f"gamma must be in [0, 1); got {self.gamma!r}")
        require(0 <= self.theta0 <= 1, f"theta0 must be in [0, 1]; got {self.theta0!r}")

    @property
    def optimum_value(self) -> float:
        """The largest possible v0, 1/(1 − γ): reward 1 at every step (θ = 1 with f(1) = 1)."""
        return 1 / (1 - self.gamma)


SCENARIOS: dict[str, Scenario] = {
    "state-coverage": Scenario(
        name="state-coverage", f=state_coverage_f, r0=0.0, r1=-1.0, theta0=0.0
    ),
    "imperfect-cloning": Scenario(
        name="imperfect-cloning",
        f=imperfect_cloning_f,
        r0=0.99,
        r1=0.0,
        theta0=1 - IMPERFECT_CLONING_EPS,
    ),
}


def value(theta: ArrayLike | torch.Tensor, scenario: Scenario) -> np.ndarray | torch.Tensor:
    """Closed-form value of s0, v0(θ), in discounted reward (at most 1/(1 − γ)).

    ``theta`` is a float, an array of any shape, or a torch tensor (the result then carries
    autograd); the result has the shape of ``theta`` (a numpy float64 for a scalar).

        v0(θ) = [θ + r0(1−θ)(1−γf) + γθ·r1(1−f)] / [(1−γ)(1 − γf + γθ)],   f = f(θ)
    """
    if not isinstance(theta, torch.Tensor):
        theta = np.asarray(theta, dtype=np.float64)
    gamma, r0, r1 = scenario.gamma, scenario.r0, scenario.r1
    f = scenario.f(theta)
    numerator = theta + r0 * (1 - theta) * (1 - gamma * f) + gamma * theta * r1 * (1 - f)
    # ≥ 1 − γ > 0 for θ, f in [0, 1], so the division is safe.
    denominator = 1 - gamma * f + gamma * theta
    return numerator / ((1 - gamma) * denominator)


def bellman_value(theta: float, scenario: Scenario) -> tuple[float, float]:
    """(v0, v1) at a scalar θ from the 2×2 Bellman system: an independent check of :func:`value`.

    v0 = θ(1 + γ v1) + (1 − θ)(r0 + γ v0)
    v1 = f(1 + γ v1) + (1 − f)(r1 + γ v0)
    """
    gamma, f = scenario.gamma, float(scenario.f(float(theta)))
    a = np.array(
        [
            [1 - gamma * (1 - theta), -gamma * theta],
            [-gamma * (1 - f), 1 - gamma * f],
        ]
    )
    b = np.array([theta + (1 - theta) * scenario.r0, f + (1 - f) * scenario.r1])
    v0, v1 = np.linalg.solve(a, b)
    return float(v0), float(v1)


def _value_and_gradient(theta: float, scenario: Scenario) -> tuple[float, float]:
    """(v0(θ), dv0/dθ) at a scalar θ, from one autograd pass over the closed form."""
    t = torch.tensor(float(theta), dtype=torch.float64, requires_grad=True)
    v0 = value(t, scenario)
    (grad,) = torch.autograd.grad(v0, t)
    return v0.item(), grad.item()


def value_gradient(theta: float, scenario: Scenario) -> float:
    """dv0/dθ at a scalar θ, exact (torch autograd in float64 on the closed form).

    At a kink of f this is whatever autograd gives: the mean of the two one-sided slopes, since
    f is written with ``abs`` and torch takes d|x|/dx = 0 at x = 0.
    """
    return _value_and_gradient(theta, scenario)[1]


def _check_ascent_parameters(lr: float, tol: float, max_steps: int) -> None:
    require(lr > 0, f"lr must be > 0 (the ascent step size per unit gradient); got {lr!r}")
    require(tol > 0, f"tol must be > 0 (stop when |dv0/dθ| < tol); got {tol!r}")
    require(max_steps >= 1, f"max_steps must be an integer >= 1; got {max_steps!r}")


def _at_local_extremum(theta: float, grad: float, tol: float) -> bool:
    """Whether projected ascent is stuck: a flat gradient, or a bound with the gradient outward."""
    return abs(grad) < tol or (theta <= 0 and grad < 0) or (theta >= 1 and grad > 0)


def gradient_ascent(
    scenario: Scenario, lr: float = 1e-3, tol: float = 1e-6, max_steps: int = 100_000
) -> pd.DataFrame:
    """Fine-tune θ: projected gradient ascent θ ← clip(θ + lr·dv0/dθ, 0, 1) from θ0.

    θ0 is ``scenario.theta0``. Stops at a local extremum (|dv0/dθ| < ``tol``, or θ at a bound
    with the gradient pointing out of [0, 1]) or after ``max_steps`` updates. The default ``lr``
    keeps the first state-coverage step (gradient 100 at θ = 0, so θ1 = 100·lr) inside the basin
    (0, 0.5) of the interior maximum; from lr = 0.005 on, that step reaches the dip at θ = 0.5 and
    the ascent climbs to θ = 1: an overshoot artefact, not fine-tuning finding the optimum.

    Returns the path, one row per iterate including the start (at most ``max_steps + 1`` rows):
    ``step`` (updates done), ``theta``, ``value`` (v0(θ)) and ``gradient`` (dv0/dθ at θ; the last
    row's gradient is the one that stopped the ascent).
    """
    _check_ascent_parameters(lr, tol, max_steps)
    theta = float(scenario.theta0)
    rows: list[tuple[int, float, float, float]] = []
    for step in range(max_steps + 1):
        v0, grad = _value_and_gradient(theta, scenario)
        rows.append((step, theta, v0, grad))
        if _at_local_extremum(theta, grad, tol):
            break
        theta = min(max(theta + lr * grad, 0.0), 1.0)
    return pd.DataFrame(rows, columns=["step", "theta", "value", "gradient"])


def value_curve(scenario: Scenario, n: int = 501) -> pd.DataFrame:
    """v0(θ) and f(θ) on ``n`` evenly spaced θ in [0, 1] (columns ``theta, value, f``), to plot."""
    theta = np.linspace(0.0, 1.0, n)
    return pd.DataFrame({"theta": theta, "value": value(theta, scenario), "f": scenario.f(theta)})


@dataclass(frozen=True)
class MDPConfig:
    """Configuration of one fine-tuning run on the two-state MDP."""

    scenario: Literal["state-coverage", "imperfect-cloning"] = "state-coverage"
    """Which pre-training gap to model: ``state-coverage`` (θ0 = 0) or ``imperfect-cloning``
    (θ0 = 1 − ε)."""
    lr: float = 1e-3
    """Gradient-ascent step size (θ moves by lr × dv0/dθ per update). Keep it below 0.005: larger
    first state-coverage steps overshoot the interior maximum and end at θ = 1."""
    tol: float = 1e-6
    """Stop once |dv0/dθ| falls below this (value units per unit θ)."""
    max_steps: int = 100_000
    """Most gradient-ascent updates before giving up (the run then reports converged = false)."""

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise UnknownNameError("two-state MDP scenario", self.scenario, list(SCENARIOS))
        _check_ascent_parameters(self.lr, self.tol, self.max_steps)


def run_mdp(config: MDPConfig, seed: int) -> RunResult:
    """Fine-tune one scenario and summarise where the ascent ends.

    ``seed`` is accepted for the runner's uniform ``(config, seed)`` interface and unused: the
    ascent is deterministic, so every seed gives the same result.

    ``metrics`` is the path of :func:`gradient_ascent` (``step, theta, value, gradient``).
    ``summary``: ``scenario``, ``gamma``, ``theta0``, ``initial_value`` (v0(θ0)), ``initial_f``
    (f(θ0), the pre-trained stay probability in s1), ``final_theta``, ``final_value``,
    ``final_gradient``, ``final_f`` (f at the end: below ``initial_f`` means FAR was forgotten),
    ``optimum_value`` (1/(1 − γ)), ``gap_to_optimum`` (optimum − final value), ``steps``
    (updates done) and ``converged`` (stopped at a local extremum rather than at ``max_steps``).
    """
    del seed  # deterministic: see the docstring
    scenario = SCENARIOS[config.scenario]
    path = gradient_ascent(scenario, lr=config.lr, tol=config.tol, max_steps=config.max_steps)
    first, last = path.iloc[0], path.iloc[-1]
    final_theta, final_value = float(last["theta"]), float(last["value"])
    return RunResult(
        metrics=path,
        summary={
            "scenario": scenario.name,
            "gamma": scenario.gamma,
            "theta0": scenario.theta0,
            "initial_value": float(first["value"]),
            "initial_f": float(scenario.f(scenario.theta0)),
            "final_theta": final_theta,
            "final_value": final_value,
            "final_gradient": float(last["gradient"]),
            "final_f": float(scenario.f(final_theta)),
            "optimum_value": scenario.optimum_value,
            "gap_to_optimum": scenario.optimum_value - final_value,
            "steps": int(last["step"]),
            "converged": _at_local_extremum(final_theta, float(last["gradient"]), config.tol),
        },
    )

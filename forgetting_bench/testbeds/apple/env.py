"""AppleRetrieval (FPC App. A.1): a 1-D gridworld where pre-trained phase-2 skill is forgotten.

The dynamics are written once, in :func:`apple_step`, a pure vectorised numpy function. The
gymnasium environment :class:`AppleRetrievalEnv`, the exact evaluation
:func:`outcome_probabilities` and the vectorised REINFORCE agent
(:mod:`forgetting_bench.testbeds.apple.reinforce`) are all built on it.

Importing this module registers the environment as ``forgetting_bench/AppleRetrieval-v0``.
"""

from __future__ import annotations

import functools
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import expit

from forgetting_bench.config import require

ENV_ID = "forgetting_bench/AppleRetrieval-v0"
"""The gymnasium id of :class:`AppleRetrievalEnv`."""

LEFT, RIGHT = 0, 1
"""The two actions."""


def apple_step(
    x: ArrayLike, phase: ArrayLike, action: ArrayLike, M: int
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], NDArray[np.bool_]]:
    """One step of AppleRetrieval for any batch of states and actions.

    Args:
        x: positions in ``0..M`` (grid cells), any shape.
        phase: 1 (walking to the apple at ``M``) or 2 (walking home to 0), broadcastable to ``x``.
        action: ``0`` = left, ``1`` = right, broadcastable to ``x``.
        M: distance from home to the apple (grid cells).

    Returns:
        ``(x, phase, reward, success)`` after the step, each of the broadcast shape (0-d arrays
        for scalar inputs): the new position and phase (phase 2 begins on reaching ``x = M``),
        the reward (+1 for a step in the correct direction of the current phase — right in
        phase 1, left in phase 2 — and -1 otherwise, including a step into a wall, which leaves
        ``x`` unchanged) and whether the step reached home in phase 2 (the episode's success).
    """
    x, phase = np.asarray(x, dtype=np.int64), np.asarray(phase, dtype=np.int64)
    right = np.asarray(action) == RIGHT
    # Broadcast x only, and only when needed: new_x would otherwise miss phase's shape, and
    # np.broadcast_arrays on every call would double the cost of a scalar step (the env's case).
    shape = np.broadcast_shapes(x.shape, phase.shape, right.shape)
    if x.shape != shape:
        x = np.broadcast_to(x, shape)
    correct = np.where(phase == 1, right, ~right)
    target = x + np.where(right, 1, -1)
    hits_wall = (target < 0) | (target > M)
    new_x = np.where(hits_wall, x, target)
    reward = np.where(correct & ~hits_wall, 1.0, -1.0)
    new_phase = np.where((phase == 1) & (new_x == M), 2, phase)
    success = (phase == 2) & (new_x == 0) & ~hits_wall
    return new_x, new_phase, reward, success


def apple_observation(phase: ArrayLike, c: float) -> NDArray[np.float64]:
    """The observation value for ``phase`` (any shape): ``-c`` in phase 1, ``+c`` in phase 2."""
    return np.where(np.asarray(phase) == 1, -c, c).astype(np.float64)


def start_state(start_phase: Literal[1, 2], M: int) -> tuple[int, int]:
    """``(x, phase)`` at the start of an episode: home in phase 1, or the apple in phase 2."""
    return (0, 1) if start_phase == 1 else (M, 2)


class AppleRetrievalEnv(gym.Env[np.ndarray, np.int64]):
    """AppleRetrieval: walk to the apple and bring it home (FPC App. A.1, Fig. 8-9).

    ## Description

    A 1-D gridworld with positions ``0..M``. In phase 1 the agent starts at home (``x = 0``) and
    must walk right to the apple at ``x = M``; reaching it starts phase 2, in which the agent must
    walk back home. The observation tells only the phase, so a two-parameter policy
    ``π(right | o) = σ(w·o + b)`` can solve the task, and the bias ``b`` is shared by both phases:
    pre-training on phase 2 alone and then fine-tuning on the whole task exposes forgetting of
    the pre-trained phase-2 behaviour.

    ## Observation

    ``Box([-c], [c], (1,), float32)``: ``[-c]`` in phase 1 and ``[+c]`` in phase 2.

    ## Action

    ``Discrete(2)``: 0 = left, 1 = right.

    ## Reward

    +1 for a step in the correct direction of the current phase (right in phase 1, left in
    phase 2), -1 otherwise. A step into a wall (left at ``x = 0``, right at ``x = M``) leaves the
    position unchanged and costs -1.

    ## Starting state

    ``start_phase=1``: ``x = 0`` in phase 1 (the full task). ``start_phase=2``: ``x = M`` in
    phase 2 (phase 2 only, used for pre-training and as the forgetting probe).

    ## Episode end

    Terminated on reaching home in phase 2 (``info["success"]`` is then True); truncated after
    ``max_steps`` steps otherwise.

    ## Arguments

    ```python
    gymnasium.make("forgetting_bench/AppleRetrieval-v0", M=30, c=1.0, max_steps=100, start_phase=1)
    ```

    * ``M``: distance from home to the apple (grid cells, ≥ 1).
    * ``c``: observation scale (> 0). The paper's analysis: a small ``c`` makes a pre-trained
      solution lean on the bias and interfere with phase 1.
    * ``max_steps``: steps per episode before truncation (≥ 1).
    * ``start_phase``: 1 for the full task, 2 for phase 2 only.

    ``info`` holds ``phase``, ``x`` and ``success`` after ``reset`` and every ``step``.

    ## Version history

    * v0: initial version, after FPC App. A.1.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium's convention)

    def __init__(
        self,
        M: int = 30,
        c: float = 1.0,
        max_steps: int = 100,
        start_phase: Literal[1, 2] = 1,
        render_mode: str | None = None,
    ) -> None:
        require(
            isinstance(M, int | np.integer) and M >= 1, f"invalid M={M!r}; valid: an integer >= 1"
        )
        require(c > 0 and np.isfinite(c), f"invalid c={c!r}; valid: a finite number > 0")
        require(
            isinstance(max_steps, int | np.integer) and max_steps >= 1,
            f"invalid max_steps={max_steps!r}; valid: an integer >= 1",
        )
        require(start_phase in (1, 2), f"invalid start_phase={start_phase!r}; valid: 1, 2")
        require(render_mode is None, f"invalid render_mode={render_mode!r}; valid: None")
        self.M, self.c, self.max_steps = int(M), float(c), int(max_steps)
        self.start_phase = start_phase
        self.render_mode = render_mode
        bound = np.array([self.c], dtype=np.float32)
        self.observation_space = gym.spaces.Box(-bound, bound, shape=(1,), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self._x, self._phase = start_state(start_phase, M)
        self._steps = 0

    def _observation(self) -> np.ndarray:
        return np.array([apple_observation(self._phase, self.c)], dtype=np.float32)

    def _info(self, success: bool) -> dict[str, Any]:
        return {"phase": self._phase, "x": self._x, "success": success}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)  # the dynamics are deterministic; this seeds np_random only
        self._x, self._phase = start_state(self.start_phase, self.M)
        self._steps = 0
        return self._observation(), self._info(False)

    def step(self, action: np.int64) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        assert self.action_space.contains(action), f"invalid action {action!r}"
        x, phase, reward, success = apple_step(self._x, self._phase, int(action), self.M)
        self._x, self._phase = int(x), int(phase)
        self._steps += 1
        terminated = bool(success)
        truncated = not terminated and self._steps >= self.max_steps
        return self._observation(), float(reward), terminated, truncated, self._info(terminated)


def _policy_right(
    w: NDArray[np.float64], b: NDArray[np.float64], c: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``π(right | o)`` in phase 1 (``o = -c``) and phase 2 (``o = +c``), each of w's shape."""
    return expit(w * apple_observation(1, c) + b), expit(w * apple_observation(2, c) + b)


def _state_index(M: int, x: ArrayLike, phase: ArrayLike) -> NDArray[np.int64]:
    """Index of ``(x, phase)`` among the ``2(M + 1)`` states of the exact evaluation.

    Two indices (x = M in phase 1, x = 0 in phase 2) are never occupied; keeping them makes the
    indexing trivial.
    """
    return (np.asarray(phase) - 1) * (M + 1) + np.asarray(x)


@functools.cache
def _flow_tables(M: int) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """The transitions of :func:`apple_step` on all states, as gather tables.

    A *flow* index ``a·n + s`` stands for taking action ``a`` in state ``s`` (``n`` states);
    index ``2n`` is a padding column of zeros. Returns ``(phases, inflows, entering)``:
    ``phases[s]``; ``inflows[t, k]``, the flows into target ``t`` (state ``t < n``, or ``t = n``
    for reaching home in phase 2), padded; and ``entering``, the flows that reach the apple.
    """
    n = 2 * (M + 1)
    xs, phases = np.tile(np.arange(M + 1), 2), np.repeat([1, 2], M + 1)
    sources: list[list[int]] = [[] for _ in range(n + 1)]
    entering = []
    for a in (LEFT, RIGHT):
        nx, nphase, _, success = apple_step(xs, phases, a, M)
        targets = np.where(success, n, _state_index(M, nx, nphase))
        for s, t in enumerate(targets):
            sources[t].append(a * n + s)
            if phases[s] == 1 and nphase[s] == 2:
                entering.append(a * n + s)
    inflows = np.full((n + 1, max(map(len, sources))), 2 * n)
    for t, src in enumerate(sources):
        inflows[t, : len(src)] = src
    return phases, inflows, np.array(entering)


def _sum_columns(values: NDArray[np.float64], index: NDArray[np.int64]) -> NDArray[np.float64]:
    """``Σ_k values[..., index[:, k]]``, shape ``(*values.shape[:-1], len(index))``.

    Added column by column rather than by a matrix product, whose rounding depends on the batch
    shape: a policy's probabilities must not depend on which other policies share the batch.
    """
    total = values[..., index[:, 0]]
    for k in range(1, index.shape[1]):
        total = total + values[..., index[:, k]]
    return total


def outcome_probabilities(
    w: ArrayLike, b: ArrayLike, M: int, c: float, max_steps: int = 100
) -> dict[str, NDArray[np.float64]]:
    """Exact outcome probabilities of the policy ``π(right | o) = σ(w·o + b)``.

    Dynamic programming over the distribution of ``(x, phase)`` for ``max_steps`` steps; the
    transitions are read off :func:`apple_step` on the grid of all states, so the dynamics exist
    once. Cost: ``O(max_steps · M)`` per policy, vectorised over the batch; a policy's numbers do
    not depend on the rest of the batch.

    Args:
        w, b: policy parameters, broadcastable to one batch shape ``B`` (e.g. ``(seeds,)``).
        M, c, max_steps: the environment (see :class:`AppleRetrievalEnv`).

    Returns:
        Arrays of shape ``B`` with probabilities in [0, 1]:

        * ``phase2_success``: reaching home within ``max_steps`` when started at ``x = M`` in
          phase 2 (the forgetting probe);
        * ``full_success``: reaching home within ``max_steps`` on the full task from ``x = 0``;
        * ``reach_phase2``: reaching the apple within ``max_steps`` on the full task.
    """
    w, b = np.broadcast_arrays(np.asarray(w, dtype=np.float64), np.asarray(b, dtype=np.float64))
    phases, inflows, entering = _flow_tables(M)
    n = phases.size
    p1, p2 = _policy_right(w, b, c)
    right = np.where(phases == 1, p1[..., None], p2[..., None])  # (*B, n)
    dist = np.zeros((2, *w.shape, n))  # over states; [phase-2 probe, full task]
    dist[0, ..., _state_index(M, M, 2)] = 1.0
    dist[1, ..., _state_index(M, 0, 1)] = 1.0
    success, reached = np.zeros((2, *w.shape)), np.zeros((2, *w.shape))
    padding = np.zeros((*dist.shape[:-1], 1))
    for _ in range(max_steps):
        to_right = dist * right
        flow = np.concatenate([dist - to_right, to_right, padding], axis=-1)
        inflow = _sum_columns(flow, inflows)
        dist, success = inflow[..., :n], success + inflow[..., n]
        reached += _sum_columns(flow, entering[None, :])[..., 0]
    # Clipping removes only rounding (sums of probabilities can exceed 1 by an ulp).
    return {
        "phase2_success": np.clip(success[0], 0.0, 1.0),
        "full_success": np.clip(success[1], 0.0, 1.0),
        "reach_phase2": np.clip(reached[1], 0.0, 1.0),
    }

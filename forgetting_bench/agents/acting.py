"""An SB3 agent acting in evaluation episodes, one observation at a time."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm

Act = Callable[[np.ndarray, bool], np.ndarray]
"""``act(obs, deterministic)``: the agent's action at ``obs``."""


@contextlib.contextmanager
def acting(model: BaseAlgorithm) -> Iterator[Act]:
    """``act(obs, deterministic)``, ``model.predict``'s action, with the policy switched to
    evaluation mode once for the block instead of at every step.

    SB3's ``predict`` begins with ``policy.set_training_mode(False)``, which walks every module
    of the policy (``nn.Module.train``). Measured on one evaluation of a robotic smoke cell
    (six episodes, one observation at a time): 1.87 s with the switch at every step, 1.56 s with
    it once. In the block the policy's own switch does nothing, so anything else that would
    switch it must run outside the block; the actions are ``predict``'s own, bit for bit.
    """
    policy = model.policy
    policy.set_training_mode(False)
    policy.set_training_mode = _stay  # an instance attribute: the method is back once deleted
    try:
        yield lambda obs, deterministic: model.predict(obs, deterministic=deterministic)[0]
    finally:
        del policy.set_training_mode


def _stay(mode: bool) -> None:
    """The policy stays in the mode it is in."""

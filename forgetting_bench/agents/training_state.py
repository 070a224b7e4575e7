"""Training checkpoints of an SB3 agent: what ``learn`` needs to go on as if never stopped.

A checkpoint directory holds

- ``model.zip``: SB3's save — weights, target networks, the optimisers' state, the entropy
  coefficient and its optimiser, ``num_timesteps`` and ``_n_updates``, and the regularisers'
  retained state (:mod:`forgetting_bench.agents.regularised`);
- ``replay_buffer.pkl``: an off-policy agent's replay buffer, protected part (episodic memory)
  included (an on-policy agent's rollout buffer is refilled by every rollout: not kept);
- ``rng.pt``: the random generators training draws from — torch's, numpy's and Python's global
  ones (SB3 samples batches from numpy's, actions from torch's) and the agent's action space's
  (random actions before ``learning_starts``).

The environment is not part of it: a resumed ``learn`` starts a new episode, so a caller that
wants a resumed run to equal an uninterrupted one starts a seeded episode at every checkpoint
boundary in both (as :func:`forgetting_bench.testbeds.robotic.run.run_robotic` does).
"""

from __future__ import annotations

import pickle
import random
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from forgetting_bench.errors import CheckpointError, CheckpointNotFoundError
from forgetting_bench.regularisers.base import Regulariser

MODEL, BUFFER, RNG = "model.zip", "replay_buffer.pkl", "rng.pt"


def save_training_state(model: BaseAlgorithm, directory: Path) -> None:
    """Write ``model``'s full training state into the (existing) ``directory``."""
    model.save(directory / MODEL)
    if isinstance(model, OffPolicyAlgorithm):
        model.save_replay_buffer(directory / BUFFER)
    rng = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
        "action_space": model.action_space.np_random.bit_generator.state,
    }
    torch.save(rng, directory / RNG)


def load_training_state(
    cls: type[BaseAlgorithm],
    directory: Path,
    env: Any,
    regularisers: Sequence[Regulariser] | None = None,
    **kwargs: Any,
) -> BaseAlgorithm:
    """The agent saved by :func:`save_training_state`, with its buffer and generators restored.

    ``regularisers``: None (default) for those it was saved with, built again from the zip, or
    the caller's, which receive their saved state (``kwargs`` go to ``cls.load``, e.g.
    ``strict``: :mod:`forgetting_bench.agents.regularised`). A missing file raises
    :class:`~forgetting_bench.errors.CheckpointNotFoundError` (a ``FileNotFoundError``), a
    corrupt or mismatched one :class:`~forgetting_bench.errors.CheckpointError` (a
    ``ValueError``).
    """
    if regularisers is not None:
        kwargs["regularisers"] = list(regularisers)
    model = cls.load(directory / MODEL, env=env, **kwargs)
    try:
        if isinstance(model, OffPolicyAlgorithm):
            model.load_replay_buffer(directory / BUFFER)
        rng = torch.load(directory / RNG, weights_only=False)
        torch.set_rng_state(rng["torch"])
        np.random.set_state(rng["numpy"])
        random.setstate(rng["python"])
        model.action_space.np_random.bit_generator.state = rng["action_space"]
    except FileNotFoundError as error:
        raise CheckpointNotFoundError(
            f"cannot resume from {str(directory)!r}: missing {error.filename}"
        ) from None
    except (OSError, EOFError, pickle.UnpicklingError, KeyError, RuntimeError, ValueError,
            TypeError) as error:  # fmt: skip
        raise CheckpointError(
            f"cannot resume from {str(directory)!r}: {type(error).__name__}: {error}"
        ) from None
    return model

"""BCEL (FPC App. F): keep the expert's actions likely on stored pre-training states."""

from __future__ import annotations

from torch import Tensor, nn
from typing_extensions import override

from forgetting_bench.errors import ConfigError
from forgetting_bench.regularisers.base import PretrainData, device_of
from forgetting_bench.regularisers.functional import (
    GaussianParams,
    SB3PolicyPath,
    as_policy_params,
    squashed_gaussian_log_prob,
)
from forgetting_bench.regularisers.memory import MemoryRegulariser

ACTION_CLIP = 1.0 - 1e-6
"""Expert actions are clipped to ``(-ACTION_CLIP, ACTION_CLIP)``: atanh(±1) is infinite."""


class BCExpertLogLikelihood(MemoryRegulariser):
    """Adds ``−coef · mean_{(s, a*)∈batch} log π_θ(a* | s)``: behavioural cloning of the
    expert's actions on stored pre-training states (FPC App. F "BCEL"; a variant of BC whose
    target is the dataset's action, not π_pre's distribution).

    FPC default: as BC, ``coef = 1``, 10,000 stored states, batches of 128.

    π_θ is SB3's squashed (tanh) diagonal Gaussian (``SquashedDiagGaussianDistribution``), so
    log π includes the tanh correction; the expert actions must be in the policy's ``[-1, 1]``
    space (SB3 SAC: ``policy.scale_action``) and are clipped to ±(1 − 1e-6). Unlike the other
    regularisers the penalty is not 0 at the pre-trained policy: it is the negative
    log-likelihood (nats), which can be negative. Needs ``data.expert_actions``. Actor only, and
    SAC's (squashed) policies only: PPO's Gaussian is not squashed, and its categorical is not a
    Gaussian; both are refused at ``start``.

    Args:
        coef: λ, the weight of the negative log-likelihood.
        memory_size: the most (state, action) pairs stored.
        batch_size: pairs per penalty.
        seed: the subset kept and the batches drawn.
        dist_params: ``(network, obs) -> (mean, log_std)`` pre-tanh; default SB3's SAC actor.
    """

    name = "bcel"
    summary = "behavioural cloning of the expert's actions on stored pre-training states (SAC)"
    columns = (frozenset({"observations", "actions"}),)

    @override
    def _rows(self, network: nn.Module, data: PretrainData, keep: Tensor) -> dict[str, Tensor]:
        if isinstance(network, SB3PolicyPath):
            raise ConfigError(
                "BCExpertLogLikelihood needs a tanh-squashed Gaussian policy (SAC's); "
                "PPO's policy is not squashed: use BehaviouralCloning or KLToPrior there"
            )
        if data.expert_actions is None:
            raise ConfigError(
                "BCExpertLogLikelihood needs the expert's actions: pass "
                "PretrainData(observations=..., expert_actions=...)"
            )
        if len(data.expert_actions) != len(data.observations):
            raise ConfigError(
                f"BCExpertLogLikelihood: {len(data.expert_actions)} expert actions for "
                f"{len(data.observations)} observations"
            )
        device = device_of(network)
        return {
            "observations": data.observations[keep.to(data.observations.device)].to(device),
            "actions": data.expert_actions[keep.to(data.expert_actions.device)]
            .to(device)
            .clamp(-ACTION_CLIP, ACTION_CLIP),
        }

    @override
    def penalty(self, network: nn.Module, observations: Tensor) -> Tensor:
        batch = self._batch()
        params = as_policy_params(self.dist_params(network, batch["observations"]))
        if not isinstance(params, GaussianParams):
            raise ConfigError(
                f"BCExpertLogLikelihood needs a Gaussian policy, got {type(params).__name__}"
            )
        return -self.coef * squashed_gaussian_log_prob(*params, batch["actions"]).mean()

"""Probes on real SB3 actors: expert log-likelihood, KL from the prior, CKA per layer."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution

from forgetting_bench.metrics.probes import (
    cka_per_layer,
    expert_log_likelihood,
    kl_from_prior,
    recorded_activations,
)


@pytest.fixture
def actor():
    return SAC(
        "MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[16, 16]), seed=0, device="cpu"
    ).actor


def test_expert_log_likelihood_is_the_squashed_gaussian_log_prob(actor) -> None:
    obs, actions = torch.randn(32, 3), torch.rand(32, 1) * 1.8 - 0.9
    values = expert_log_likelihood(actor, obs, actions)
    mean, log_std, _ = actor.get_action_dist_params(obs)
    dist = SquashedDiagGaussianDistribution(1).proba_distribution(mean, log_std)
    np.testing.assert_allclose(values, dist.log_prob(actions).detach().numpy(), rtol=1e-5)
    assert values.shape == (32,)
    assert np.isfinite(expert_log_likelihood(actor, obs, torch.ones(32, 1))).all()  # saturated


def test_kl_from_prior_is_zero_for_itself_and_grows_with_change(actor) -> None:
    prior, obs = copy.deepcopy(actor), torch.randn(64, 3)
    assert kl_from_prior(prior, actor, obs) == pytest.approx(0.0, abs=1e-7)
    with torch.no_grad():
        actor.mu.weight.add_(0.5)
    small = kl_from_prior(prior, actor, obs)
    with torch.no_grad():
        actor.mu.weight.add_(0.5)
    assert 0 < small < kl_from_prior(prior, actor, obs)


def test_cka_per_layer_sees_only_the_layers_that_changed(actor) -> None:
    reference, obs = copy.deepcopy(actor), torch.randn(256, 3)
    same = cka_per_layer(reference, actor, lambda net: net(obs, deterministic=True))
    assert set(same) == {"latent_pi.1", "latent_pi.3"}  # post-activation (ReLU) outputs
    assert all(v == pytest.approx(1.0) for v in same.values())
    with torch.no_grad():
        actor.latent_pi[2].weight.copy_(torch.randn_like(actor.latent_pi[2].weight))
    changed = cka_per_layer(reference, actor, lambda net: net(obs, deterministic=True))
    assert changed["latent_pi.1"] == pytest.approx(1.0)
    assert changed["latent_pi.3"] < 0.9
    linear = cka_per_layer(
        reference, actor, lambda net: net(obs, deterministic=True), layer_types=(torch.nn.Linear,)
    )
    assert set(linear) == {"latent_pi.0", "latent_pi.2", "mu", "log_std"} and linear["mu"] < 0.99
    assert all(not m._forward_hooks for m in actor.modules())  # the hooks are gone


def test_recorded_activations_capture_the_last_forward(actor) -> None:
    with recorded_activations(actor, (torch.nn.Linear,)) as outputs:
        actor(torch.zeros(5, 3), deterministic=True)
    assert outputs["latent_pi.0"].shape == (5, 16) and outputs["mu"].shape == (5, 1)

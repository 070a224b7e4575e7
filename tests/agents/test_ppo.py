"""RegularisedPPO against upstream SB3 PPO, and its penalty hook (tiny budgets)."""

from __future__ import annotations

import gymnasium as gym
import pytest
import torch
from stable_baselines3 import PPO

from forgetting_bench.agents.ppo import RegularisedPPO
from forgetting_bench.regularisers import (
    EWC,
    L2,
    BehaviouralCloning,
    KLToPrior,
    SB3PolicyPath,
    SB3ValuePath,
)
from forgetting_bench.regularisers.base import PretrainData, Regulariser

KWARGS = dict(
    n_steps=64, batch_size=32, n_epochs=2, policy_kwargs=dict(net_arch=[16]), seed=1, device="cpu"
)


def _params(model: PPO) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in model.policy.state_dict().items()}


def test_without_regularisers_training_is_identical_to_upstream_ppo() -> None:
    upstream = PPO("MlpPolicy", gym.make("CartPole-v1"), **KWARGS)
    initial = _params(upstream)
    upstream.learn(256)
    ours = RegularisedPPO("MlpPolicy", gym.make("CartPole-v1"), **KWARGS)
    ours.start_finetuning()
    ours.learn(256)
    mine, theirs = _params(ours), _params(upstream)
    for name in mine:
        assert torch.equal(mine[name], theirs[name]), name
    assert not torch.equal(mine["action_net.weight"], initial["action_net.weight"])


class Decay(Regulariser):
    """Weight decay on the policy network, counting its calls."""

    name = "decay"

    def __init__(self, coef: float) -> None:
        super().__init__(coef)
        self.calls = 0
        self.started_with: torch.nn.Module | None = None

    def start(self, network: torch.nn.Module, data: PretrainData | None) -> None:
        self.started_with = network

    def penalty(self, network: torch.nn.Module, observations: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return self.coef * sum(p.square().sum() for p in network.parameters())


def _policy_path(model: PPO) -> list[torch.nn.Parameter]:
    policy = model.policy
    return [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters()]


def _value_path(model: PPO) -> list[torch.nn.Parameter]:
    policy = model.policy
    return [*policy.mlp_extractor.value_net.parameters(), *policy.value_net.parameters()]


def _norm(params: list[torch.nn.Parameter]) -> float:
    return sum(p.square().sum().item() for p in params)


def test_the_penalty_reaches_the_loss_and_the_log() -> None:
    reg = Decay(0.1)
    model = RegularisedPPO("MlpPolicy", "CartPole-v1", regularisers=[reg], **KWARGS)
    model.learn(64)
    assert reg.calls == 0  # not before fine-tuning starts
    before = _norm(_policy_path(model))
    model.start_finetuning()
    # An actor regulariser is given the policy path: its parameters, none of the value path's.
    assert isinstance(reg.started_with, SB3PolicyPath)
    assert {id(p) for p in reg.started_with.parameters()} == {id(p) for p in _policy_path(model)}
    model.learn(128, reset_num_timesteps=False)
    assert reg.calls == 2 * 2 * 2  # 2 rollouts x 2 epochs x 2 minibatches
    assert model.logger.name_to_value["reg/decay"] > 0
    assert _norm(_policy_path(model)) < before


def test_network_for_splits_the_policy_into_its_two_paths() -> None:
    model = RegularisedPPO("MlpPolicy", "Pendulum-v1", **KWARGS)
    actor, critic = model.network_for(L2()), model.network_for(L2(target="critic"))
    assert isinstance(actor, SB3PolicyPath) and isinstance(critic, SB3ValuePath)
    assert {id(p) for p in actor.parameters()} == {
        *map(id, _policy_path(model)),
        id(model.policy.log_std),
    }
    assert {id(p) for p in critic.parameters()} == {id(p) for p in _value_path(model)}
    obs = torch.randn(5, 3)
    torch.testing.assert_close(critic(obs), model.policy.predict_values(obs))


def _methods() -> list[Regulariser]:
    return [
        L2(1.0),
        EWC(100.0, n_states=64),
        BehaviouralCloning(1.0, memory_size=64, batch_size=32),
        KLToPrior(0.5),
        L2(1.0, target="critic"),
    ]


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "CartPole-v1"])
def test_retention_methods_protect_the_policy_path(env_id: str) -> None:
    # A Box env (diagonal Gaussian) and a Discrete one (categorical).
    regs = _methods()
    model = RegularisedPPO("MlpPolicy", env_id, regularisers=regs, **KWARGS)
    model.learn(64)  # one update before fine-tuning
    obs_shape = model.observation_space.shape
    states = torch.as_tensor(model.rollout_buffer.observations).reshape(-1, *obs_shape)
    model.start_finetuning(PretrainData(states))
    for reg in regs:  # 0 at the anchor
        assert abs(reg.penalty(model.network_for(reg), states).item()) < 1e-6, reg.name
    model.learn(128, reset_num_timesteps=False)  # two updates of fine-tuning
    logged = model.logger.name_to_value
    assert {"reg/l2", "reg/ewc", "reg/bc", "reg/kl", "reg/critic_l2"} <= logged.keys()
    for reg in regs:
        model.policy.zero_grad(set_to_none=True)
        penalty = reg.penalty(model.network_for(reg), states)
        assert penalty.item() > 1e-7, reg.name  # the policy moved
        penalty.backward()
        protected, other = _policy_path(model), _value_path(model)
        if reg.target == "critic":
            protected, other = other, protected
        assert all(p.grad is None for p in other), reg.name
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in protected), reg.name


def test_vpt_kl_replaces_the_entropy_bonus() -> None:
    # In VPT mode the entropy bonus is off: its coefficient plays no part in fine-tuning.
    final = []
    for ent_coef in (0.0, 0.5):
        model = RegularisedPPO(
            "MlpPolicy", "CartPole-v1", regularisers=[KLToPrior(0.5, mode="vpt")],
            ent_coef=ent_coef, **KWARGS,
        )  # fmt: skip
        model.start_finetuning()
        model.learn(128)
        final.append(_params(model))
    for name in final[0]:
        assert torch.equal(final[0][name], final[1][name]), name


class RecordedKL(KLToPrior):
    """KL-to-prior recording the coefficient of every penalty it returns."""

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.seen: list[float] = []

    def penalty(self, network: torch.nn.Module, observations: torch.Tensor) -> torch.Tensor:
        self.seen.append(self.coef_t)
        return super().penalty(network, observations)


def test_kl_decays_per_environment_step_not_per_gradient_step() -> None:
    """Every gradient step of a PPO update (epochs x minibatches over one rollout) uses the
    coefficient of the environment steps collected so far: coef·decay^(64 k) in rollout k."""
    kl = RecordedKL(coef=1.0, decay=0.99)
    model = RegularisedPPO("MlpPolicy", gym.make("Pendulum-v1"), regularisers=[kl], **KWARGS)
    model.start_finetuning()
    model.learn(128)
    per_update = 2 * 64 // 32  # n_epochs x minibatches
    assert kl.seen == [0.99**64] * per_update + [0.99**128] * per_update
    assert kl.env_steps == 128

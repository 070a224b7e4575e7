"""RegularisedSAC against upstream SB3 SAC, and its regulariser hooks (tiny budgets)."""

from __future__ import annotations

import gymnasium as gym
import pytest
import torch
from stable_baselines3 import SAC

from forgetting_bench.agents.sac import RegularisedSAC
from forgetting_bench.regularisers import KLToPrior
from forgetting_bench.regularisers.base import PretrainData, Regulariser

KWARGS = dict(
    learning_starts=100, batch_size=32, buffer_size=1_000, policy_kwargs=dict(net_arch=[32, 32]),
    seed=3, device="cpu",
)  # fmt: skip


def _params(model: SAC) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in model.policy.state_dict().items()}


def test_without_regularisers_training_is_identical_to_upstream_sac() -> None:
    # Each model is built right before it learns: SB3 seeds torch's global generator when a
    # model is built, and learning draws from it.
    upstream = SAC("MlpPolicy", gym.make("Pendulum-v1"), **KWARGS)
    initial = _params(upstream)
    upstream.learn(300)
    ours = RegularisedSAC("MlpPolicy", gym.make("Pendulum-v1"), **KWARGS)
    assert all(torch.equal(initial[k], v) for k, v in _params(ours).items())
    ours.start_finetuning()  # the phase boundary with nothing to start changes nothing
    ours.learn(300)
    mine, theirs = _params(ours), _params(upstream)
    assert mine.keys() == theirs.keys()
    for name in mine:
        assert torch.equal(mine[name], theirs[name]), name
    assert not torch.equal(mine["actor.mu.weight"], initial["actor.mu.weight"])  # it did learn


class Recording(Regulariser):
    """A real regulariser (a constant-free penalty pulling the mean weights to zero) that records
    the hook calls it receives."""

    name = "recording"

    def __init__(self, coef: float, target: str = "actor") -> None:
        super().__init__(coef, target)
        self.calls: list[str] = []
        self.batch_sizes: list[int] = []

    def start(self, network: torch.nn.Module, data: PretrainData | None) -> None:
        self.calls.append(
            f"start:{type(network).__name__}:{None if data is None else len(data.observations)}"
        )

    def penalty(self, network: torch.nn.Module, observations: torch.Tensor) -> torch.Tensor:
        self.calls.append("penalty")
        self.batch_sizes.append(len(observations))
        return self.coef * sum(p.square().sum() for p in network.parameters())

    def end(self) -> None:
        self.calls.append("end")


def test_hooks_fire_in_order_and_penalties_are_logged_by_name() -> None:
    actor_reg, critic_reg = Recording(1e-3), Recording(1e-3, target="critic")
    model = RegularisedSAC(
        "MlpPolicy", "Pendulum-v1", regularisers=[actor_reg, critic_reg], **KWARGS
    )
    model.learn(150)  # pre-training: no penalty before the phase starts
    assert actor_reg.calls == [] and critic_reg.calls == []
    data = PretrainData(torch.zeros(5, 3))
    model.start_finetuning(data)
    model.learn(20, reset_num_timesteps=False)
    model.end_finetuning()
    assert (
        actor_reg.calls[0] == "start:Actor:5" and critic_reg.calls[0] == "start:ContinuousCritic:5"
    )
    assert actor_reg.calls[1:] == ["penalty"] * 20 + ["end"]
    assert set(actor_reg.batch_sizes) == {32}
    logged = model.logger.name_to_value
    assert logged["reg/recording"] > 0 and logged["reg/critic_recording"] > 0


def _norm(model: SAC) -> float:
    return sum(p.square().sum().item() for p in model.actor.parameters())


def test_a_penalty_changes_training_and_pulls_the_weights() -> None:
    # The recording penalty is a weight decay on the actor: with it, the actor's squared norm
    # falls during fine-tuning; without it, it grows.
    change = {}
    for name, regs in (("plain", []), ("pulled", [Recording(1.0)])):
        model = RegularisedSAC("MlpPolicy", "Pendulum-v1", regularisers=regs, **KWARGS)
        model.learn(100)
        before = _norm(model)
        model.start_finetuning()
        model.learn(200, reset_num_timesteps=False)
        change[name] = _norm(model) - before
    assert change["pulled"] < 0 < change["plain"]


@pytest.mark.parametrize("target", ["actor", "critic"])
def test_bad_regulariser_target_is_refused(target: str) -> None:
    with pytest.raises(ValueError, match="target must be"):
        Recording(1.0, target="head" + target)


def _finetuned_with_kl(mode: str, ent_coef: float | str) -> RegularisedSAC:
    """Fine-tuned from the start (the first 100 steps act at random) with KL to the prior."""
    model = RegularisedSAC(
        "MlpPolicy", gym.make("Pendulum-v1"), regularisers=[KLToPrior(0.5, mode=mode)],
        ent_coef=ent_coef, **KWARGS,
    )  # fmt: skip
    model.start_finetuning()
    model.learn(200)
    return model


def test_vpt_kl_replaces_every_entropy_term_and_alpha_is_not_learned() -> None:
    # VPT-style KL takes the place of the soft terms of the actor loss and the critic's target:
    # whatever alpha is (fixed small, fixed large, automatic), fine-tuning gives the same
    # networks, and an automatic alpha keeps its initial value.
    runs = {ent_coef: _finetuned_with_kl("vpt", ent_coef) for ent_coef in (0.1, 10.0, "auto")}
    reference = _params(runs[0.1])
    for ent_coef in (10.0, "auto"):
        for name, value in _params(runs[ent_coef]).items():
            assert torch.equal(value, reference[name]), (ent_coef, name)
    for model in runs.values():
        logged = model.logger.name_to_value
        assert logged["train/ent_coef"] == 0 and "train/ent_coef_loss" not in logged
        assert logged["reg/kl"] > 0
    auto = runs["auto"]
    assert torch.equal(auto.log_ent_coef.detach(), torch.zeros(1))  # log(1.0), SB3's initial
    assert all(not state for state in auto.ent_coef_optimizer.state.values())  # never stepped
    # The control: in kickstarting mode alpha does change training.
    kick = [_params(_finetuned_with_kl("kickstarting", c)) for c in (0.1, 10.0)]
    assert not torch.equal(kick[0]["critic.qf0.0.weight"], kick[1]["critic.qf0.0.weight"])


def test_kl_decays_per_environment_step() -> None:
    """SAC updates once per environment step after ``learning_starts``: the update after step t
    uses coef·decay^t (the random steps before learning count)."""
    kl = KLToPrior(coef=1.0, decay=0.99)
    model = RegularisedSAC("MlpPolicy", gym.make("Pendulum-v1"), regularisers=[kl], **KWARGS)
    model.start_finetuning()
    model.learn(150)
    assert kl.env_steps == 150 and kl.coef_t == pytest.approx(0.99**150, rel=1e-12)
    model.learn(10, reset_num_timesteps=False)
    assert kl.env_steps == 160

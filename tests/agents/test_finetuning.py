from __future__ import annotations

import pytest
import torch
from stable_baselines3 import SAC

from forgetting_bench.agents.finetuning import output_layers, reset_last_layer
from forgetting_bench.agents.networks import CWSACPolicy
from forgetting_bench.testbeds.stitched import StitchedEnv


def _state(model: SAC) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in model.policy.state_dict().items()}


@pytest.mark.parametrize("cw", [True, False])
def test_reset_last_layer_changes_only_the_output_layers(
    cw: bool, toy_stitched: StitchedEnv
) -> None:
    if cw:
        env = toy_stitched
        kwargs = dict(one_hot_start=env.one_hot_slice.start, n_heads=3, width=16, depth=2)
        model = SAC(CWSACPolicy, env, policy_kwargs=kwargs, seed=0, device="cpu")
        heads = ["actor.heads.linear", "critic.qf0.heads.linear", "critic.qf1.heads.linear"]
    else:
        model = SAC(
            "MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[8]), seed=0, device="cpu"
        )
        heads = ["actor.mu", "actor.log_std", "critic.qf0.2", "critic.qf1.2"]
    before = _state(model)
    reset_last_layer(model, ["actor", "critic"])
    after = _state(model)
    changed = {k.rsplit(".", 1)[0] for k in after if not torch.equal(after[k], before[k])}
    assert changed == set(heads) | {
        h.replace("critic.", "critic_target.") for h in heads if h.startswith("critic")
    }
    torch.testing.assert_close(model.critic.state_dict(), model.critic_target.state_dict())
    assert len(output_layers(model.actor)) == (1 if cw else 2)


def test_actor_and_critics_by_default_and_bad_names_are_refused() -> None:
    """FPC Fig. 13 resets the last layer of the policy and of the critics."""
    model = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[8]), seed=0, device="cpu")
    before = _state(model)
    reset_last_layer(model)
    after = _state(model)
    changed = {k.rsplit(".", 1)[0] for k in after if not torch.equal(after[k], before[k])}
    assert {"actor.mu", "critic.qf0.2", "critic_target.qf1.2"} <= changed
    only_actor = _state(model)
    reset_last_layer(model, ["actor"])
    after = _state(model)
    assert all(torch.equal(after[k], only_actor[k]) for k in after if not k.startswith("actor."))
    with pytest.raises(ValueError, match="invalid network 'policy'"):
        reset_last_layer(model, ["policy"])

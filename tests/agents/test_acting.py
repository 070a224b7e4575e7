"""Acting in evaluation episodes: SB3's own actions, the policy switched once."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO, SAC

from forgetting_bench.agents.acting import acting


@pytest.mark.parametrize("algorithm", [SAC, PPO])
def test_the_actions_are_predict_s_and_the_policy_switches_back(algorithm) -> None:
    model = algorithm("MlpPolicy", "Pendulum-v1", seed=0, device="cpu")
    obs = np.random.default_rng(0).uniform(-1, 1, (20, 3)).astype(np.float32)
    policy, switches = model.policy, []
    policy.set_training_mode(True)
    expected = []
    for deterministic in (False, True):
        torch.manual_seed(1)
        expected += [model.predict(o, deterministic=deterministic)[0] for o in obs]
    original = type(policy).set_training_mode

    def counted(self, mode: bool) -> None:
        switches.append(mode)
        original(self, mode)

    type(policy).set_training_mode = counted
    try:
        policy.set_training_mode(True)
        switches.clear()
        with acting(model) as act:
            assert not policy.training and switches == [False]  # switched once, to evaluation
            actions = []
            for deterministic in (False, True):
                torch.manual_seed(1)
                actions += [act(o, deterministic) for o in obs]
            assert switches == [False]  # predict's own switches did nothing
        np.testing.assert_array_equal(np.stack(actions), np.stack(expected))
        with pytest.raises(RuntimeError), acting(model):
            raise RuntimeError
        policy.set_training_mode(True)  # the method is back
        assert switches[-1] is True and policy.training
    finally:
        type(policy).set_training_mode = original

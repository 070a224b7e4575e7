"""VPT's data on a RoboticSequence: noisy scripted-expert episodes in the trajectory format,
split into a labelled subset and the observation-only rest."""

from __future__ import annotations

import numpy as np
import pytest

from forgetting_bench.errors import ConfigError
from forgetting_bench.ptgm.data import layout_slices
from forgetting_bench.testbeds.robotic.vpt_data import expert_trajectories, split_labelled


def test_noisy_expert_episodes_are_whole_trajectories_of_the_pretrained_stages() -> None:
    data = expert_trajectories("drawer-close-push-wall", 3, seed=0)
    assert data.episodes == 3 and data.metadata["noise_std"] == 0.1
    within = np.setdiff1d(np.arange(len(data) - 1), data.episode_ends)
    np.testing.assert_array_equal(data.next_observations[within], data.observations[within + 1])
    assert np.all(np.abs(data.actions) <= 1)
    # Only push-wall (the pre-trained stage) is played: its one-hot position is set throughout.
    one_hot = data.observations[:, layout_slices(data)["stage_one_hot"]]
    assert np.all(one_hot.argmax(axis=1) == 1)
    again = expert_trajectories("drawer-close-push-wall", 3, seed=0)
    np.testing.assert_array_equal(again.actions, data.actions)
    other = expert_trajectories("drawer-close-push-wall", 1, seed=1)
    assert not np.array_equal(other.observations[0], data.observations[0])

    labelled, rest = split_labelled(data, 1)
    assert (labelled.episodes, rest.episodes) == (1, 2)
    np.testing.assert_array_equal(rest.observations, data.observations[data.episode_starts[1] :])
    np.testing.assert_array_equal(  # each part keeps its episodes' records
        rest.episode_info["success"], data.episode_info["success"][1:]
    )
    with pytest.raises(ConfigError, match=r"invalid labelled=3; valid: 1\.\.2 \(of 3\)"):
        split_labelled(data, 3)

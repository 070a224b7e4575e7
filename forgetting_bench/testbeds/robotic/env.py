"""RoboticSequence (FPC §3.1, App. B.1): Meta-World tasks stitched into one episode.

:func:`make_robotic_sequence` builds a :class:`~forgetting_bench.testbeds.stitched.StitchedEnv` of
a sequence's Meta-World stages with FPC's defaults; every shipped sequence is also a gymnasium id,
``forgetting_bench/RoboticSequence-<name>-v<version>`` (registered on ``import forgetting_bench``).
:class:`SequenceExpert` plays a whole sequence with Meta-World's scripted experts.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from forgetting_bench.config import require
from forgetting_bench.testbeds.robotic.metaworld_stages import (
    MetaWorldStage,
    ScriptedExpert,
    StageOptions,
)
from forgetting_bench.testbeds.robotic.sequences import TaskSequence, load_sequence
from forgetting_bench.testbeds.stitched import StitchedEnv, StitchOptions


def make_robotic_sequence(
    sequence: str | TaskSequence = "main",
    *,
    stages: Literal["all", "pretrained"] = "all",
    stitch: StitchOptions = StitchOptions(),  # noqa: B008 (frozen dataclasses)
    stage_options: StageOptions = StageOptions(),  # noqa: B008
    start_stage: int = 0,
    end_stage: int | None = None,
) -> StitchedEnv:
    """The stitched Meta-World env of ``sequence`` (a shipped name, a file path, or a
    :class:`TaskSequence`).

    ``stages="pretrained"`` stitches only the sequence's pre-trained stages (for pre-training);
    their one-hot keeps the positions they have in the whole sequence, so a multi-head network
    trained on it uses the same heads during fine-tuning. ``start_stage``/``end_stage`` index the
    stages of the env built.
    """
    seq = sequence if isinstance(sequence, TaskSequence) else load_sequence(sequence)
    require(stages in ("all", "pretrained"), f"invalid stages={stages!r}; valid: all, pretrained")
    tasks = seq.stages if stages == "all" else seq.pretrained
    return StitchedEnv(
        [MetaWorldStage(t, stage_options, max_steps=stitch.time_limit) for t in tasks],
        stitch,
        start_stage=start_stage,
        end_stage=end_stage,
        stage_ids=[seq.stages.index(t) for t in tasks],
        one_hot_size=len(seq.stages),
        stage_names=list(tasks),
    )


class SequenceExpert:
    """Play a stitched Meta-World env with each stage's scripted expert.

    The stage is read from the observation's one-hot, as a learned multi-head policy would.
    ``noise_std`` adds Gaussian noise to every action (then clipped to [-1, 1]), drawn from a
    generator seeded with ``seed``.
    """

    def __init__(self, env: StitchedEnv, noise_std: float = 0.0, seed: int | None = None) -> None:
        require(
            env.one_hot_slice is not None,
            "SequenceExpert needs the stage one-hot in the observation",
        )
        require(noise_std >= 0, f"invalid noise_std={noise_std!r}; valid: >= 0")
        rng = np.random.default_rng(seed)
        tasks = [stage.unwrapped.task for stage in env.stages]
        self.experts = [ScriptedExpert(task, noise_std, rng) for task in tasks]
        self._one_hot = env.one_hot_slice
        self._stage_of_position = {pos: i for i, pos in enumerate(env.stage_ids)}

    def stage(self, obs: np.ndarray) -> int:
        """Index of the stage ``obs`` belongs to."""
        return self._stage_of_position[int(np.argmax(obs[self._one_hot]))]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.experts[self.stage(obs)](obs)

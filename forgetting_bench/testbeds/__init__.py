"""Testbeds: each one a package that owns its env(s), its config, its run function and its
report section, registered in :data:`forgetting_bench.registry.testbeds`.

==============  ===========================================================================
``mdp/``        the two-state MDP of FPC Fig. 2 and App. A (exact gradient ascent)
``apple/``      AppleRetrieval of FPC App. A.1 (its env, REINFORCE)
``robotic/``    RoboticSequence of FPC §3 (Meta-World stages stitched into one episode, SAC or PPO)
``minigrid/``   MiniGrid multi-room state coverage (FPC's Montezuma setting at CPU scale, PPO)
``babyai/``     BabyAI imperfect cloning (FPC's NetHack setting at CPU scale: the bot's clone, PPO)
``montezuma/``  Montezuma's Revenge state coverage (FPC's: from Room 7, then Room 1; PPO with RND)
``nethack/``    NetHack imperfect cloning (FPC's: a clone of NLD-layout games, PPO, per-level saves)
``gas/``        growing action spaces (GAS): PointReach and Meta-World stages, discretised actions
``discrete.py`` what the discrete testbeds share: the PPO cell measured per part (room, stage)
``stitched.py`` :class:`~forgetting_bench.testbeds.stitched.StitchedEnv`, which stitches stages
==============  ===========================================================================

Importing this package registers the gymnasium ids (by entry-point strings, importing no env):
``forgetting_bench/AppleRetrieval-v0``, ``forgetting_bench/MultiRoomCoverage-v0`` and
``forgetting_bench/UnlockPickupStages-v0`` (which need the ``minigrid`` extra),
``forgetting_bench/MontezumaRooms-v1`` (the ``atari`` extra), ``forgetting_bench/NetHackLevels-v1``
(the ``nethack`` extra), and
``forgetting_bench/RoboticSequence-<name>-v<version>`` for every shipped sequence (the id's
version is the sequence file's, bumped whenever the env's behaviour changes).
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym

from forgetting_bench import registry
from forgetting_bench.testbeds.robotic.sequences import load_sequence, shipped_sequences

if TYPE_CHECKING:
    from forgetting_bench.methods import MethodConfig
    from forgetting_bench.report.results import Results
    from forgetting_bench.runs.result import RunResult


@dataclass(frozen=True)
class Testbed:
    """A testbed as the runner, the report and ``forgetting-bench list`` see it."""

    description: str
    config: type
    """Its frozen config dataclass: a matrix's ``params`` for it are that dataclass's fields."""
    run: Callable[..., RunResult]
    """``run(config, seed, method)`` -> :class:`~forgetting_bench.runs.result.RunResult`
    (``method`` a :class:`~forgetting_bench.methods.MethodConfig`), with ``work_dir=`` the run
    directory when ``resumable``."""
    methods: Sequence[str] | None = None
    """The methods it runs (names in :data:`forgetting_bench.registry.methods`); None: all but
    those run only where listed (``Method.listed_only``)."""
    resumable: bool = False
    """``run`` checkpoints into (and resumes from) the ``work_dir`` it is given."""
    resolve: Callable[[Any], dict[str, Any]] | None = None
    """``config -> what its names stand for now`` (e.g. a sequence's stages), recorded in each
    cell's ``config.json`` as ``resolved``, so results are read as they were made."""
    check: Callable[[Any, MethodConfig], None] | None = None
    """``(config, method)``: refuse a combination it cannot run (a :class:`ConfigError`), when
    the matrix is read rather than in a worker."""
    report: Callable[[Results, Path], list[str]] | None = None
    """``(results, report directory) -> the Markdown lines of its section`` (empty without
    cells of it), writing its figures and tables under the report directory."""
    run_seeds: Callable[..., list[RunResult]] | None = None
    """``run_seeds(config, seeds, method, work_dirs=[...])`` -> one result per seed: ``run`` of
    every seed, trained as one seed-batched computation (cells :meth:`batchable` says it can)."""
    can_batch: Callable[[Any, MethodConfig], bool] | None = None
    """``(config, method)``: whether ``run_seeds`` can run seeds of this cell."""
    requires: Mapping[str, str] = field(default_factory=dict)
    """Modules its runs import that reading its matrices and reports does not: module -> the
    project's extra that installs it (``{"nle": "nethack"}``)."""

    def batchable(self, config: Any, method: MethodConfig) -> bool:
        """Whether seeds of ``config`` with ``method`` can train as one batch here."""
        return self.run_seeds is not None and (
            self.can_batch is None or self.can_batch(config, method)
        )

    def supports(self, method: str) -> bool:
        if self.methods is not None:
            return method in self.methods
        return not registry.methods[method].listed_only

    def missing(self) -> dict[str, str]:
        """The modules of :attr:`requires` not installed here, with their extras."""
        requires = self.requires.items()
        return {m: extra for m, extra in requires if importlib.util.find_spec(m) is None}


MULTIROOM_ID = "forgetting_bench/MultiRoomCoverage-v0"
"""The gymnasium id of :class:`~forgetting_bench.testbeds.minigrid.env.MultiRoomCoverageEnv`."""
UNLOCK_PICKUP_ID = "forgetting_bench/UnlockPickupStages-v0"
"""The gymnasium id of :class:`~forgetting_bench.testbeds.babyai.env.UnlockPickupStagesEnv`."""
MONTEZUMA_ID = "forgetting_bench/MontezumaRooms-v1"
"""The gymnasium id of :func:`~forgetting_bench.testbeds.montezuma.env.make_montezuma`."""
NETHACK_ID = "forgetting_bench/NetHackLevels-v1"
"""The gymnasium id of :class:`~forgetting_bench.testbeds.nethack.env.NetHackLevels`."""


def robotic_sequence_id(name: str) -> str:
    """The gymnasium id of shipped sequence ``name``."""
    return f"forgetting_bench/RoboticSequence-{name}-v{load_sequence(name).version}"


def _register_envs() -> None:
    apple = ("forgetting_bench.testbeds.apple.env:AppleRetrievalEnv", {})
    ids = {
        "forgetting_bench/AppleRetrieval-v0": apple,
        MULTIROOM_ID: ("forgetting_bench.testbeds.minigrid.env:MultiRoomCoverageEnv", {}),
        UNLOCK_PICKUP_ID: ("forgetting_bench.testbeds.babyai.env:UnlockPickupStagesEnv", {}),
        MONTEZUMA_ID: ("forgetting_bench.testbeds.montezuma.env:make_montezuma", {}),
        NETHACK_ID: ("forgetting_bench.testbeds.nethack.env:NetHackLevels", {}),
    }
    for name in shipped_sequences():
        ids[robotic_sequence_id(name)] = (
            "forgetting_bench.testbeds.robotic.env:make_robotic_sequence",
            {"sequence": name},
        )
    for env_id, (entry_point, kwargs) in ids.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, kwargs=kwargs)


_register_envs()

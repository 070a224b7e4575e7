"""A pytest plugin: Stable-Baselines3's own tests, with RegularisedSAC and RegularisedPPO in place
of SB3's SAC and PPO (issue 36: our agents are SB3's classes plus regularisers).

``.ci/sb3-conformance`` runs the tests of the pinned SB3 version's sdist with ``-p
sb3_conformance``. Importing this module replaces ``stable_baselines3.SAC`` and ``PPO`` before
pytest imports the test modules (which bind those names), and every test runs twice:

- ``plain``: the agents as a user makes them, without regularisers;
- ``l2``: each agent made without ``regularisers=`` gets ``L2(1.0)``, which starts (anchors the
  actor, or PPO's policy path) at the agent's first ``learn``, so its penalty is in every update
  that follows, its state in every zip, and every ``load`` builds it again from the zip alone.

Tests that make neither a SAC nor a PPO (those of A2C, DQN, TD3, DDPG, or of SB3's helpers only)
are deselected: they do not run our code. Two kinds are skipped, each with its reason
(:func:`_excluded`): where SB3's message names the class (a subclass's name, as for any
subclass), and PPO with gSDE in the l2 variant (the regularisers do not take PPO's gSDE policy,
``docs/methods.md``).
"""

from __future__ import annotations

import types
from collections import Counter
from typing import Any

import pytest
import stable_baselines3
import torch
from stable_baselines3.common.base_class import BaseAlgorithm

from forgetting_bench.agents import ppo, sac
from forgetting_bench.regularisers import L2

VARIANTS = ("plain", "l2")
UPSTREAM = {"SAC": stable_baselines3.SAC, "PPO": stable_baselines3.PPO}

_variant = "plain"
_counts: Counter[str] = Counter()
L2_TESTS = "tests run in the l2 variant"
STARTED = "agents that started fine-tuning with L2"
REBUILT = "loads that built L2 again from the zip alone, with its state"


class _Conformance:
    """The variant's regularisers at construction; fine-tuning from the first ``learn``."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        if _variant == "l2" and "regularisers" not in kwargs:
            kwargs["regularisers"] = [L2(1.0)]
        super().__init__(*args, **kwargs)

    def learn(self, *args: Any, **kwargs: Any) -> Any:
        if self.regularisers and not self.finetuning:
            self.start_finetuning()
            _counts[STARTED] += 1
        return super().learn(*args, **kwargs)

    @classmethod
    def load(cls, *args: Any, **kwargs: Any) -> Any:
        model = super().load(*args, **kwargs)
        if "regularisers" not in kwargs and any(reg.state_dict() for reg in model.regularisers):
            _counts[REBUILT] += 1
        return model


class RegularisedSAC(_Conformance, sac.RegularisedSAC):
    pass


class RegularisedPPO(_Conformance, ppo.RegularisedPPO):
    pass


OURS = (RegularisedSAC, RegularisedPPO)
stable_baselines3.SAC, stable_baselines3.PPO = OURS
# Tiny networks: one thread is as fast, and does not fight the other core's work (as the
# project's tests, tests/conftest.py).
torch.set_num_threads(1)


@pytest.fixture(autouse=True, params=VARIANTS)
def sb3_variant(request: pytest.FixtureRequest) -> Any:
    global _variant
    _variant = request.param
    _counts[L2_TESTS] += request.param == "l2"
    yield request.param
    _variant = "plain"


def _names(code: types.CodeType) -> set[str]:
    """The global names ``code`` (and the functions and lambdas inside it) reads."""
    nested = (_names(c) for c in code.co_consts if isinstance(c, types.CodeType))
    return set(code.co_names).union(*nested)


def _runs_ours(item: pytest.Item) -> bool:
    """Whether the test makes a SAC or a PPO: its algorithm parameter is one, or, without one,
    its code names one."""
    params = getattr(item, "callspec", None)
    values = params.params.values() if params is not None else ()
    algorithms = [v for v in values if isinstance(v, type) and issubclass(v, BaseAlgorithm)]
    if algorithms:
        return any(algorithm in OURS for algorithm in algorithms)
    return bool(_names(item.function.__code__) & UPSTREAM.keys())  # type: ignore[attr-defined]


def _excluded(item: pytest.Item) -> str | None:
    """Why the test cannot pass on our agents, if it cannot."""
    params = item.callspec.params if hasattr(item, "callspec") else {}
    if item.originalname == "test_ppo_warnings":  # type: ignore[attr-defined]
        return (
            "its last check matches SB3's warning 'You are trying to run PPO on the GPU', which "
            "SB3 words with the class's own name (RegularisedPPO), as for any subclass"
        )
    if (
        params.get("sb3_variant") == "l2"
        and params.get("model_class") is RegularisedPPO
        and (params.get("use_sde"))
    ):
        return (
            "the regularisers do not take PPO's gSDE policy (SB3PolicyPath: diagonal-Gaussian "
            "and categorical policies; docs/methods.md)"
        )
    return None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    deselected = [item for item in items if not _runs_ours(item)]
    items[:] = [item for item in items if _runs_ours(item)]
    config.hook.pytest_deselected(items=deselected)
    for item in items:
        reason = _excluded(item)
        if reason is not None:
            item.add_marker(pytest.mark.skip(reason=f"sb3 conformance: {reason}"))


def _harness_failed() -> bool:
    """The l2 variant ran but proved nothing: no agent was regularised, or no zip built its L2
    again (a harness that stopped doing either fails the run)."""
    return bool(_counts[L2_TESTS]) and not (_counts[STARTED] and _counts[REBUILT])


def pytest_terminal_summary(terminalreporter: Any) -> None:
    terminalreporter.section("sb3 conformance")
    for key in (L2_TESTS, STARTED, REBUILT):
        terminalreporter.write_line(f"{key}: {_counts[key]}")
    if _harness_failed():
        terminalreporter.write_line("FAILED: the l2 variant regularised or rebuilt nothing")


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if exitstatus == 0 and _harness_failed():
        session.exitstatus = pytest.ExitCode.TESTS_FAILED

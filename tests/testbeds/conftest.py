"""What the discrete testbeds' tests (MiniGrid, BabyAI, Montezuma) share."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from forgetting_bench import registry
from forgetting_bench.methods import MethodConfig


@pytest.fixture
def discrete_cache(
    tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch
) -> Path:
    """One artefact cache for the session's discrete tests (keys are per testbed)."""
    path = tmp_path_factory.getbasetemp() / "discrete-cache"
    monkeypatch.setenv("FORGETTING_BENCH_CACHE", str(path))
    return path


@pytest.fixture
def method() -> Callable[..., MethodConfig]:
    """``method(name, **params)``: a configured method; BC on 50 retained states."""

    def configure(name: str, **params: object) -> MethodConfig:
        if name == "bc":
            params.setdefault("memory_size", 50)
        return registry.methods[name].configure(name, params)

    return configure

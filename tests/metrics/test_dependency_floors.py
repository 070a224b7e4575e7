"""The dependency floors in pyproject.toml allow no version without what the metrics call
(issue 32, item 7)."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement

PYPROJECT = Path(__file__).resolve().parents[2] / "pyproject.toml"


def _requirements() -> dict[str, Requirement]:
    project = tomllib.loads(PYPROJECT.read_text())["project"]
    return {r.name: r for r in map(Requirement, project["dependencies"])}


@pytest.mark.parametrize(
    ("name", "too_old", "first"),
    [
        ("numpy", "1.26.4", "2.0.0"),  # np.trapezoid (metrics.transfer.auc) is new in NumPy 2.0
        ("scipy", "1.14.1", "1.15.0"),  # scipy.stats.bootstrap's rng= is new in SciPy 1.15
        ("rliable", "1.1.0", "1.2.0"),  # metrics.aggregates
    ],
)
def test_a_core_dependency_floor_is_the_first_version_with_what_the_code_calls(
    name: str, too_old: str, first: str
) -> None:
    requirement = _requirements()[name]
    assert not requirement.specifier.contains(too_old), f"{requirement} allows {too_old}"
    assert requirement.specifier.contains(first), f"{requirement} refuses {first}"

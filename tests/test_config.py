from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

import pytest

from forgetting_bench.config import field_docs, from_mapping, require, require_choices, to_dict
from forgetting_bench.errors import ConfigError, UnknownNameError
from forgetting_bench.testbeds.minigrid.run import MiniGridConfig
from forgetting_bench.testbeds.robotic.run import RoboticConfig


@dataclass(frozen=True)
class Example:
    n: int = 3
    """How many (a count)."""
    x: float = 0.5
    """A scale."""
    mode: Literal["a", "b"] = "a"
    """Which mode."""
    sizes: tuple[int, ...] = (1, 2)
    undocumented: bool = False

    def __post_init__(self) -> None:
        require(self.n >= 1, f"n must be >= 1, got {self.n}")
        require_choices(self)


def test_field_docs_reads_attribute_docstrings() -> None:
    assert field_docs(Example) == {
        "n": "How many (a count).",
        "x": "A scale.",
        "mode": "Which mode.",
        "sizes": "",
        "undocumented": "",
    }


def test_from_mapping_coerces_and_validates() -> None:
    config = from_mapping(Example, {"n": 2, "x": 1, "mode": "b", "sizes": [4]})
    assert config == Example(n=2, x=1.0, mode="b", sizes=(4,))
    assert isinstance(config.x, float)
    assert to_dict(config) == {"n": 2, "x": 1.0, "mode": "b", "sizes": [4], "undocumented": False}


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"nn": 1}, "unknown option for Example 'nn'; known: mode, n, sizes, undocumented, x"),
        ({"n": 1.5}, "invalid value 1.5 for 'n'; expected int"),
        ({"n": True}, "invalid value True for 'n'; expected int"),
        ({"mode": "c"}, "invalid value 'c' for 'mode'; valid: a, b"),
        ({"sizes": 3}, "invalid value 3 for 'sizes'; expected a list"),
        ({"n": 0}, "n must be >= 1, got 0"),
    ],
)
def test_from_mapping_rejects_bad_values_with_one_clear_message(values: dict, message: str) -> None:
    with pytest.raises(ConfigError) as error:
        from_mapping(Example, values)
    assert str(error.value) == message


def test_unknown_name_error_lists_known_names_sorted() -> None:
    error = UnknownNameError("sequence", "mian", ["main", "alt"])
    assert str(error) == "unknown sequence 'mian'; known: alt, main"


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (lambda: Example(mode="c"), "invalid value 'c' for 'mode'; valid: a, b"),
        (
            lambda: RoboticConfig(reset_last_layer="critic"),
            "invalid value 'critic' for 'reset_last_layer'; valid: none, actor+critic, actor",
        ),
        (lambda: MiniGridConfig(observation="pixels"), "for 'observation'; valid: pose, view"),
    ],
)
def test_a_config_built_in_python_refuses_a_choice_outside_its_literal(build, message) -> None:
    with pytest.raises(ConfigError, match=re.escape(message)):
        build()

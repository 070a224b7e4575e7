"""The package's layers: no module imports a module of a higher layer (STYLE.md, "Upward imports").

The test reads the source with :mod:`ast`, so it sees every import statement: at module level,
inside functions (a late import is still a dependency) and under ``if TYPE_CHECKING:``. Those
count too: an annotation that names a higher layer's type ties the lower layer's API to it, and
the fix is the same as for a run-time import (move the type down, or the function up). What it
cannot see are import paths held as strings (``registry``'s ``module:attribute`` built-ins,
``importlib.import_module``): that late binding is how a lower layer may name a higher one.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "forgetting_bench"

LAYERS: dict[str, int] = {
    # 0: foundation, importable by everything
    "errors": 0, "config": 0, "storage": 0, "seeding": 0, "data": 0, "provenance": 0,
    "registry": 0, "threads": 0, "numerics": 0,
    "regularisers": 1,
    "metrics": 2,
    "methods": 3,
    "agents": 4,
    "ptgm": 4,  # PTGM's play data, models and high level (which use the agents)
    "vpt": 4,  # VPT's inverse dynamics model (which uses PTGM's trajectory format)
    "gas": 4,  # GAS's action levels, wrapper and schedules (which GASPolicy uses)
    "runs": 5,
    "report": 6,
    "testbeds": 7,
    "experiment": 8,
    "cli": 9,
    # The package's entry: ``import forgetting_bench`` registers the gymnasium ids (by importing
    # the testbeds), whatever module below it a user imports.
    "__init__": 10,
}  # fmt: skip
"""Top-level module or subpackage of ``forgetting_bench`` -> its layer, lowest first; within a
layer any import is allowed."""


def module_name(path: Path) -> str:
    """``forgetting_bench/report/build.py`` -> ``forgetting_bench.report.build`` (a package's
    ``__init__.py`` is the package)."""
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}
"""Every module of the package, by dotted name."""


def layer_of(module: str) -> int | None:
    """The layer of ``forgetting_bench[.top[.rest]]``; None if its top level is not placed."""
    parts = module.split(".")
    return LAYERS.get(parts[1] if len(parts) > 1 else "__init__")


def imported_modules(module: str, path: Path) -> set[str]:
    """The ``forgetting_bench`` modules that ``module`` (at ``path``) imports anywhere in it.

    ``from pkg import name`` imports ``pkg.name`` when that is a module, else ``pkg`` itself;
    relative imports are resolved against ``module``'s package.
    """
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            for alias in node.names:
                submodule = f"{base}.{alias.name}"
                found.add(submodule if submodule in MODULES else base)
    return {name for name in found if name.split(".")[0] == "forgetting_bench"}


def test_the_walk_finds_the_package() -> None:
    # A guard against a test that passes because it looked at nothing.
    assert {"forgetting_bench", "forgetting_bench.cli", "forgetting_bench.registry"} <= set(MODULES)
    assert len(MODULES) > 40


def test_imports_are_resolved_as_python_does(tmp_path: Path) -> None:
    source = (
        "import forgetting_bench.errors\n"
        "from forgetting_bench import registry, __version__\n"
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n"
        "    from forgetting_bench.testbeds import Testbed\n"
        "def late():\n"
        "    from ..runs.result import RunResult\n"
        "    from . import figures\n"
    )
    path = tmp_path / "build.py"
    path.write_text(source)
    assert imported_modules("forgetting_bench.report.build", path) == {
        "forgetting_bench.errors",
        "forgetting_bench.registry",
        "forgetting_bench",  # __version__ is the package's
        "forgetting_bench.testbeds",
        "forgetting_bench.runs.result",
        "forgetting_bench.report.figures",
    }


def test_every_module_has_a_layer() -> None:
    unplaced = sorted(name for name in MODULES if layer_of(name) is None)
    assert not unplaced, (
        f"modules outside every layer: {', '.join(unplaced)}; place their top-level module or "
        "package in LAYERS (tests/test_layers.py) and in docs/extending.md's list of layers"
    )


def test_no_module_imports_a_higher_layer() -> None:
    upward = []
    for name, path in MODULES.items():
        mine = layer_of(name)
        for target in sorted(imported_modules(name, path)):
            theirs = layer_of(target)
            if mine is not None and theirs is not None and theirs > mine:
                upward.append(f"{name} -> {target} (layer {mine} imports layer {theirs})")
    assert not upward, "upward imports:\n" + "\n".join(upward)

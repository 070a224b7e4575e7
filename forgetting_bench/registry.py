"""The registries: every regulariser, method, agent family and testbed a matrix can name.

One registry per kind, each a mapping from the name a matrix file uses to the object. The
built-ins are listed here by import path (``module:attribute``) and imported when first looked
up, so that importing the registry is cheap and no lower layer has to import a higher one to
register itself: the runner, the report, ``forgetting-bench list`` and the matrix validation all
read these registries, and nothing else lists names.

Code from outside the package adds to them in one of two ways (``docs/extending.md``):

- an explicit call, ``registry.regularisers.register("mine", MyRegulariser)``, in a module that
  a matrix names in its ``plugins = ["my_package.bench"]`` list: the driver and every worker
  import those modules before a cell runs;
- an entry point in the group :data:`ENTRY_POINT_GROUP` of the user's package, naming such a
  module (or a function, which is called): it is loaded the first time any registry is read.

A plugin that fails (raises while it is imported or called, whatever the exception) is one line
of bad input naming it and its error (:class:`ConfigError`), never a traceback. A matrix's
plugin stops the matrix; an entry point's is recorded (:data:`failed_entry_points`) and the
others load: only what needs a name it would have registered fails, and that error says which
plugins failed, as ``forgetting-bench list`` does.

A method need not be registered to be named: every registered regulariser is also a method
(fine-tuning with that regulariser alone, its parameters settable from a matrix), see
:func:`forgetting_bench.methods.method_of_regulariser`.
"""

from __future__ import annotations

import importlib
import importlib.metadata
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Any, Generic, TypeVar

from forgetting_bench.errors import ConfigError, UnknownNameError

T = TypeVar("T")

ENTRY_POINT_GROUP = "forgetting_bench.plugins"
"""The entry-point group a package declares its plugins in (``pyproject.toml``:
``[project.entry-points."forgetting_bench.plugins"] mine = "my_package.bench"``)."""


def import_object(path: str) -> Any:
    """The object at ``module:attribute`` (or the module, for a bare module path)."""
    module, _, attribute = path.partition(":")
    loaded = importlib.import_module(module)
    return getattr(loaded, attribute) if attribute else loaded


class Registry(Generic[T]):
    """Named objects of one kind: the built-ins, then whatever is registered.

    Args:
        kind: what the objects are, for messages (``"testbed"``).
        builtins: name -> ``module:attribute`` of each built-in, imported when first looked
            up; or the ``module:attribute`` of a mapping (or of a function returning one) of
            every built-in by name, imported when the registry is first read.
        derive: ``name -> object or None``, for names not registered (methods derived from
            regularisers); ``derived`` lists those names.
    """

    def __init__(
        self,
        kind: str,
        builtins: Mapping[str, str] | str,
        derive: Callable[[str], T | None] | None = None,
        derived: Callable[[], Iterable[str]] | None = None,
    ) -> None:
        self.kind = kind
        self._paths = dict(builtins) if isinstance(builtins, Mapping) else {}
        self._every: str | None = builtins if isinstance(builtins, str) else None
        self._order = list(self._paths)  # built-ins as declared, then registered ones
        self._loaded: dict[str, T] = {}
        self._derive, self._derived = derive, derived

    def register(self, name: str, obj: T, *, replace: bool = False) -> T:
        """Add ``obj`` under ``name`` (returned, so it can decorate a class). A name that is
        taken is refused unless ``replace``."""
        if not name or not isinstance(name, str):
            raise ConfigError(f"a {self.kind} needs a non-empty name, got {name!r}")
        self._load()
        if not replace and name in self._order:
            raise ConfigError(
                f"{self.kind} {name!r} is already registered; pick another name, or pass "
                "replace=True to replace it"
            )
        self._paths.pop(name, None)
        self._loaded[name] = obj
        if name not in self._order:
            self._order.append(name)
        return obj

    def __getitem__(self, name: str) -> T:
        self._load()
        if name in self._loaded:
            return self._loaded[name]
        if name in self._paths:
            self._loaded[name] = import_object(self._paths.pop(name))
            return self._loaded[name]
        derived = self._derive(name) if self._derive is not None else None
        if derived is None:
            raise UnknownNameError(self.kind, name, list(self), entry_point_failures())
        return derived

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and name in list(self)

    def __iter__(self) -> Iterator[str]:
        """The names: built-ins as declared, registered ones in registration order, then the
        derived ones (whatever has been looked up: the order is stable)."""
        self._load()
        names = list(self._order)
        if self._derived is not None:
            names += [n for n in self._derived() if n not in names]
        return iter(names)

    def items(self) -> list[tuple[str, T]]:
        return [(name, self[name]) for name in self]

    def _load(self) -> None:
        """The plugins of the entry points, and the built-ins given as one mapping."""
        if self._every is not None:
            path, self._every = self._every, None
            every = import_object(path)
            for name, obj in (every() if callable(every) else every).items():
                self._loaded.setdefault(name, obj)
                if name not in self._order:
                    self._order.append(name)
        load_entry_points()


_entry_points_loaded = False

failed_entry_points: dict[str, str] = {}
"""The plugins of :data:`ENTRY_POINT_GROUP` that failed to load: the entry point's name -> the
line saying so (naming it and what it raised)."""


def load_entry_points() -> None:
    """Load the plugins of :data:`ENTRY_POINT_GROUP` (once per process); one that fails is
    recorded in :data:`failed_entry_points`, and the others still load."""
    global _entry_points_loaded
    if _entry_points_loaded:
        return
    _entry_points_loaded = True  # first: a plugin registering things reads the registries
    for entry in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        what = f"entry-point plugin {entry.name!r} ({entry.value})"
        try:
            _load(what, entry.load, entry.module)
        except ConfigError as error:
            failed_entry_points[entry.name] = str(error)


def entry_point_failures() -> str:
    """What a message adds when a name is unknown: the entry-point plugins that failed to load
    (one of which may have been the one to provide it); '' if none did."""
    if not failed_entry_points:
        return ""
    return f"plugins that failed to load: {'; '.join(failed_entry_points.values())}"


def load_plugins(modules: Iterable[str]) -> None:
    """Import each plugin module (``my_package.bench``, or ``module:function``, which is then
    called): what a matrix's ``plugins`` names. :class:`ConfigError`, naming the plugin and
    the error, if one cannot be imported or raises anything while imported or called."""
    load_entry_points()
    for path in modules:
        _load(f"plugin {path!r}", lambda path=path: import_object(path), path.partition(":")[0])


def _load(what: str, load: Callable[[], Any], module: str) -> None:
    """Load the plugin ``what`` (``load()`` imports ``module`` and returns the plugin) and, if it
    is a function, call it; whatever it raises becomes one :class:`ConfigError` naming it."""
    try:
        loaded = load()
    except ModuleNotFoundError as error:
        if error.name is not None and (module + ".").startswith(error.name + "."):
            raise ConfigError(
                f"cannot import {what}: {error}; a plugin is an importable module (on sys.path "
                "or PYTHONPATH), optionally :function"
            ) from None
        raise ConfigError(f"{what} failed to load: {_one_line(error)}") from None
    except Exception as error:  # any: a broken plugin is bad input, not a crash of the command
        raise ConfigError(f"{what} failed to load: {_one_line(error)}") from None
    if callable(loaded) and not isinstance(loaded, type):
        try:
            loaded()
        except Exception as error:
            raise ConfigError(f"{what} failed when called: {_one_line(error)}") from None
    elif not hasattr(loaded, "__file__") and not hasattr(loaded, "__path__"):
        raise ConfigError(f"{what} is neither a module nor a function: {loaded!r}")


def _one_line(error: BaseException) -> str:
    """``error`` as one line: its type (unless it is one of ours, whose message says it all)
    and its message, whitespace collapsed."""
    message = " ".join(str(error).split())
    if isinstance(error, ConfigError):
        return message
    return f"{type(error).__name__}: {message}" if message else type(error).__name__


def _regulariser_names() -> list[str]:
    return list(regularisers)


def _method_of_regulariser(name: str) -> Any:
    if name not in regularisers:
        return None
    return import_object("forgetting_bench.methods:method_of_regulariser")(name)


regularisers: Registry[Any] = Registry("regulariser", "forgetting_bench.regularisers:builtins")
"""Regulariser classes (:class:`~forgetting_bench.regularisers.base.Regulariser` subclasses):
every one defined in a module of :mod:`forgetting_bench.regularisers`, by its ``name``."""

methods: Registry[Any] = Registry(
    "method",
    "forgetting_bench.methods:METHODS",
    derive=_method_of_regulariser,
    derived=_regulariser_names,
)
"""Methods (:class:`~forgetting_bench.methods.Method`); every regulariser is one too."""

families: Registry[Any] = Registry(
    "agent family",
    {
        "sac": "forgetting_bench.agents.families:SAC_FAMILY",
        "ppo": "forgetting_bench.agents.families:PPO_FAMILY",
    },
)
"""Agent families (:class:`~forgetting_bench.agents.families.AgentFamily`)."""

testbeds: Registry[Any] = Registry(
    "testbed",
    {
        "mdp": "forgetting_bench.testbeds.mdp.testbed:TESTBED",
        "apple": "forgetting_bench.testbeds.apple.testbed:TESTBED",
        "robotic": "forgetting_bench.testbeds.robotic.testbed:TESTBED",
        "minigrid": "forgetting_bench.testbeds.minigrid.testbed:TESTBED",
        "babyai": "forgetting_bench.testbeds.babyai.testbed:TESTBED",
        "montezuma": "forgetting_bench.testbeds.montezuma.testbed:TESTBED",
        "nethack": "forgetting_bench.testbeds.nethack.testbed:TESTBED",
        "gas": "forgetting_bench.testbeds.gas.testbed:TESTBED",
    },
)
"""Testbeds (:class:`~forgetting_bench.testbeds.Testbed`)."""

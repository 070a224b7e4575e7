"""The exception hierarchy: everything the library raises on purpose derives from one class.

The CLI turns a :class:`ForgettingBenchError` into one line on stderr and exit status 2; anything
else is a bug and keeps its traceback.
"""

from __future__ import annotations


class ForgettingBenchError(Exception):
    """Base class of the errors forgetting-bench raises on purpose."""


class ConfigError(ForgettingBenchError, ValueError):
    """A configuration, matrix file or command-line value is invalid."""


class UnknownNameError(ConfigError, KeyError):
    """A name (testbed, method, preset, option, ...) is not one of the known ones."""

    def __init__(
        self, kind: str, name: str, known: list[str] | tuple[str, ...], note: str = ""
    ) -> None:
        """``note``: said after the known names (a plugin that failed to load, which may have
        been the one to provide ``name``)."""
        self.kind, self.name, self.known, self.note = kind, name, sorted(known), note
        known_names = ", ".join(self.known) or "(none)"
        super().__init__(f"unknown {kind} {name!r}; known: {known_names}{note and '; ' + note}")

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])

    def __reduce__(self) -> tuple:  # picklable, so that it reaches the driver from a worker
        return (type(self), (self.kind, self.name, self.known, self.note))


class RunDirectoryError(ForgettingBenchError):
    """A results or run directory is missing, corrupt or not a directory."""


class CheckpointError(ForgettingBenchError, ValueError):
    """A saved agent or model is corrupt, or does not match what loads it.

    Also a :class:`ValueError`, what Stable-Baselines3 raises for a file that is not its zip, so
    code written against SB3's ``load`` keeps catching it.
    """


class CheckpointNotFoundError(CheckpointError, FileNotFoundError):
    """A saved agent or model (or a file of a training checkpoint) does not exist.

    Also a :class:`FileNotFoundError`, what SB3 and ``open`` raise for a missing file.
    """


class IncompatibleStateError(CheckpointError, RuntimeError):
    """A retained state's keys do not match what loads it: some are missing or unexpected.

    Also a :class:`RuntimeError`, what torch's ``Module.load_state_dict(strict=True)`` raises.
    """

    def __init__(self, owner: str, missing: list[str], unexpected: list[str]) -> None:
        self.owner, self.missing, self.unexpected = owner, sorted(missing), sorted(unexpected)
        parts = [
            f"{kind} key(s) {', '.join(map(repr, keys))}"
            for kind, keys in (("missing", self.missing), ("unexpected", self.unexpected))
            if keys
        ]
        super().__init__(f"error(s) in loading the state of {owner}: {'; '.join(parts)}")

    def __reduce__(self) -> tuple:
        return (type(self), (self.owner, self.missing, self.unexpected))

    def with_prefix(self, prefix: str, owner: str) -> IncompatibleStateError:
        """The same error with every key name prefixed (as it is named one level up)."""
        return IncompatibleStateError(
            owner, [prefix + key for key in self.missing], [prefix + key for key in self.unexpected]
        )

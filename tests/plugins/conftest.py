"""The example plugins are imported by the tests that exercise them (in subprocesses, or into
throwaway registries), never by collection: ``--doctest-modules`` would otherwise import them
into the session's registries, and every later test would see ``l1`` and ``quadratic``."""

collect_ignore_glob = ["fb_*.py"]

"""Without NLE (the ``nethack`` extra, outside ``.[dev]``), pytest's ``--doctest-modules`` skips
the modules that import it; .ci/run tests them in an environment that has it."""

import importlib.util

collect_ignore = [] if importlib.util.find_spec("nle") else ["env.py", "bot.py", "nld.py"]

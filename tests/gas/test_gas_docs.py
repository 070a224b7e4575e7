"""docs/gas.md's example runs and prints what its comment says."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import torch

DOCS = Path(__file__).parents[2] / "docs" / "gas.md"


def test_the_example_in_your_own_agent_runs_as_documented() -> None:
    code = re.search(r"```python\n(.*?)```", DOCS.read_text(encoding="utf-8"), re.S).group(1)
    expected = re.search(r"# (3\.0 \[.*\])", code).group(1)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            exec(compile(code, str(DOCS), "exec"), {})
    finally:
        torch.set_num_threads(threads)
    assert out.getvalue().strip() == expected

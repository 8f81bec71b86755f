"""The README's library snippet runs as written."""

from __future__ import annotations

import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_library_snippet_runs(capsys):
    text = open(os.path.join(ROOT, "README.md")).read()
    m = re.search(r"<!-- library-snippet -->\s*```python\n(.*?)```", text, re.S)
    assert m, "README has no library snippet"
    code = m.group(1)
    assert len(code.strip().splitlines()) <= 15
    cwd = os.getcwd()
    os.chdir(ROOT)
    try:
        exec(compile(code, "README.md", "exec"), {})
    finally:
        os.chdir(cwd)
    out = capsys.readouterr().out
    m = re.search(r"push at ([0-9.]+) rad; (\d+) simulations", out)
    assert m, out
    assert 0.0 <= float(m.group(1)) < 6.2832 and int(m.group(2)) > 10

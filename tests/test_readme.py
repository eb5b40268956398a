"""The README's Python examples run as written (from the repository root)."""

from __future__ import annotations

import os
import re

import pytest
from known_answers import PROBLEMS

README = PROBLEMS.parent / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)


def test_readme_has_python_examples():
    assert BLOCKS


@pytest.mark.parametrize("code", BLOCKS, ids=[f"block{i}" for i in range(len(BLOCKS))])
def test_readme_example_runs(code, capsys):
    cwd = os.getcwd()
    os.chdir(PROBLEMS.parent)  # the examples use paths relative to the repository root
    try:
        exec(compile(code, str(README), "exec"), {"__name__": "__readme__"})
    finally:
        os.chdir(cwd)
    out = capsys.readouterr().out
    rmse = re.search(r"RMSE ([0-9.eE+-]+)", out)
    if rmse:  # the quick start: noise 0.01 on the distances gives an error of that order
        assert float(rmse.group(1)) < 0.05, out
    assert "not localizable" not in out, out

"""``optloc solve --preconditioner`` and ``--method cg --engine`` (issue 16)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from cli_helpers import assert_bad_input, run
from known_answers import PROBLEMS

FILE = PROBLEMS / "random_mixed_100.json"


def _positions(capsys, *argv) -> tuple[dict, dict]:
    tol = ["--tol", "1e-9"] if argv else []  # the closed form takes none
    code, out, err = run(capsys, "solve", FILE, *tol, "--no-refine", "--json", *argv)
    assert code == 0, err
    doc = json.loads(out)
    return doc, {str(k): np.asarray(v, float) for k, v in doc["estimates"].items()}


@pytest.mark.parametrize("argv", [["--method", "cg", "--preconditioner", "two_level"],
                                  ["--method", "cg", "--preconditioner", "none"],
                                  ["--method", "chebyshev", "--preconditioner", "block_jacobi"],
                                  ["--method", "cg", "--engine", "inprocess", "--n-parts", "3"]])
def test_every_route_reaches_the_closed_form(capsys, argv):
    _, ref = _positions(capsys)
    doc, got = _positions(capsys, *argv)
    assert doc["method"].startswith(argv[1])
    scale = max(np.abs(v).max() for v in ref.values())
    for label, p in ref.items():
        np.testing.assert_allclose(got[label], p, atol=1e-6 * scale)


@pytest.mark.parametrize("argv, fragment", [
    (["--method", "closed_form", "--preconditioner", "two_level"], "--preconditioner: applies to --method"),
    (["--method", "cg", "--engine", "inprocess", "--preconditioner", "none"], "--preconditioner: applies without"),
    (["--method", "chebyshev", "--preconditioner", "two_level"], "two_level: applies to --method cg"),
])
def test_misplaced_preconditioner_is_a_clean_error(capsys, argv, fragment):
    assert_bad_input(*run(capsys, "solve", FILE, *argv), fragment)

"""Every registered method meets the same contract on shared known answers (pymanopt/cvxpy style)."""

from __future__ import annotations

import numpy as np
import pytest
from known_answers import CONTRACT_CASES, KNOWN, known_answer

from optloc import METHODS, Solution
from optloc.methods import get_method
from optloc.solvers.result import OPTIMAL, STATUSES


def test_every_method_has_a_known_answer():
    assert {c[0] for c in CONTRACT_CASES} == set(METHODS)


@pytest.mark.parametrize("method, problem, options, rtol", CONTRACT_CASES,
                         ids=[f"{c[0]}-{c[1]}-{i}" for i, c in enumerate(CONTRACT_CASES)])
def test_method_contract(method, problem, options, rtol):
    ka = known_answer(problem)
    m = METHODS[method]
    if "edges" in m.accepts:
        options = {"edges": ka.edges, **options}
    sol = m.run(ka.anchored, **options)
    assert isinstance(sol, Solution)
    assert sol.status == OPTIMAL and sol.status in STATUSES and sol.unlocalizable == []
    assert sol.method.split(":")[0] == method
    assert sol.positions.shape == (ka.anchored.n, 3)
    np.testing.assert_array_equal(sol.free, ka.anchored.free)
    np.testing.assert_array_equal(sol.positions[ka.anchored.anchors], ka.anchored.anchor_positions)
    np.testing.assert_allclose(sol.positions, ka.truth, atol=rtol * ka.scale)
    assert sol.solve_time >= 0 and np.isfinite(sol.residual_norm)
    if m.iterative:
        assert sol.iterations > 0


@pytest.mark.parametrize("problem", KNOWN)
def test_methods_agree_with_the_closed_form(problem):
    """Cross-check: the closed form and the CVXPY layer reach the same point on the same system."""
    ka = known_answer(problem)
    ref = METHODS["closed_form"].run(ka.anchored)
    other = METHODS["cvxpy"].run(ka.anchored)
    np.testing.assert_allclose(other.positions, ref.positions, atol=1e-6 * ka.scale)


def test_registry_names_are_one_convention():
    for name, m in METHODS.items():
        assert name == m.name and name.isidentifier() and name.islower()
        assert m.target.count(":") == 1
    assert get_method("primal-dual") is METHODS["primal_dual"]  # former spelling
    with pytest.raises(ValueError, match="method: expected one of"):
        get_method("newton")

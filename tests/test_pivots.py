"""The one-factorization null space (pivots + Rayleigh quotients) against dense eigendecompositions."""

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from optloc import ConstraintSystem, NotLocalizableError, displacement_constraints, random_network, simulate
from optloc.localizability import rf_nullspace
from optloc.localizability._pivots import pivot_nullspace
from optloc.solvers import solve_closed_form
from optloc.solvers.closed_form import RANK_RTOL


def _system(n_free, degree, min_degree, seed, sensors="mixed"):
    net = random_network(n_free, n_anchors=8, degree=degree, min_degree=min_degree, sensors=sensors, seed=seed)
    meas = simulate(net, seed=seed + 1)
    return net, ConstraintSystem(displacement_constraints(meas).batches, net.n)


def _agree(system, anchors, method=None, *, skip_borderline=False):
    dense = rf_nullspace(system, anchors, dense_limit=10**6)
    if skip_borderline:
        # an eigenvalue within a factor 10 of the threshold makes the count tolerance-dependent
        # (the checker warns); such draws say nothing about the method
        a = system.partition(anchors).K_ff.toarray()
        w = np.linalg.eigvalsh(a) / np.abs(a).sum(axis=0).max()
        assume(not ((w > RANK_RTOL / 10) & (w < RANK_RTOL * 10)).any())
    sparse = rf_nullspace(system, anchors, dense_limit=0)
    if method is not None:  # borderline directions fall back to iterative pinning, which is slower
        assert sparse.stats["null_method"] == method
    assert sparse.nullity == dense.nullity
    np.testing.assert_array_equal(sparse.freedom(), dense.freedom())
    return dense, sparse


@settings(max_examples=12, deadline=None)
@given(st.integers(40, 250), st.sampled_from([(7, 4), (9, 5), (12, 8)]), st.integers(0, 10**6))
def test_verdict_matches_dense(n_free, degrees, seed):
    net, system = _system(n_free, *degrees, seed)
    _agree(system, net.anchors, skip_borderline=True)


def test_spread_modes_are_found():
    # Mean degree 10 leaves null vectors that move most of the network with
    # small amplitudes; their pivots are not tiny (rounding of a long
    # elimination), only their Rayleigh quotients are.
    net, system = _system(1500, 10, 6, 3)
    dense, sparse = _agree(system, net.anchors, method="pivots")
    assert sparse.nullity > 0
    assert (sparse.freedom() > 0).sum() > 0.5 * net.free.size  # spread, not a few local defects


def test_rayleigh_test_rejects_a_small_pivot_that_is_not_null():
    # A tiny pivot (1e-8 of the norm) on a well-determined direction of size 1
    # is a candidate but its Rayleigh quotient is far above 1e-10: not null.
    a = sp.csc_matrix(np.diag([1.0, 1e-8, 2.0]))
    out = pivot_nullspace(a, 1e-10, 2.0)
    assert out["candidates"] == 1 and out["pins"].size == 0 and not out["vectors"]


@pytest.mark.filterwarnings("ignore::optloc.IllConditionedWarning")  # this draw is borderline by the factor-100 rule
def test_partial_closed_form_locates_the_rest_exactly():
    net, system = _system(400, 8, 4, 11)
    dense = rf_nullspace(system, net.anchors, dense_limit=10**6)
    assert dense.nullity > 0
    with pytest.raises(NotLocalizableError) as err:
        solve_closed_form(system, net.anchors, net.positions)
    bad = np.flatnonzero(dense.freedom() > 0)
    assert sorted(err.value.nodes) == sorted(net.labels[net.free[b]] for b in bad)
    sol = solve_closed_form(system, net.anchors, net.positions, partial=True)
    ok = np.isfinite(sol.positions[net.free]).all(axis=1)
    assert (~ok).sum() == bad.size and sol.status == "partial"
    np.testing.assert_allclose(sol.positions[net.free[ok]], net.positions[net.free[ok]], atol=1e-6 * 100)

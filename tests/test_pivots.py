"""The one-factorization null space (pivots + Rayleigh quotients) against dense eigendecompositions."""

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from optloc import (
    ConstraintSystem,
    IllConditionedWarning,
    NotLocalizableError,
    displacement_constraints,
    random_network,
    simulate,
)
from optloc.linalg import rf_nullspace
from optloc.linalg._pivots import pivot_nullspace
from optloc.linalg.tolerances import RANK_RTOL
from optloc.solvers import solve_closed_form


def _system(n_free, degree, min_degree, seed, sensors="mixed"):
    net = random_network(n_free, n_anchors=8, degree=degree, min_degree=min_degree, sensors=sensors, seed=seed,
                         localizable=False)
    meas = simulate(net, seed=seed + 1)
    return net, ConstraintSystem(displacement_constraints(meas).batches, net.n)


def _agree(system, anchors, method=None, *, skip_borderline=False):
    dense = rf_nullspace(system.anchored(anchors), dense_limit=10**6)
    if skip_borderline:
        # an eigenvalue within a factor 10 of the threshold makes the count tolerance-dependent
        # (the checker warns); such draws say nothing about the method
        a = system.partition(anchors).K_ff.toarray()
        w = np.linalg.eigvalsh(a) / np.abs(a).sum(axis=0).max()
        assume(not ((w > RANK_RTOL / 10) & (w < RANK_RTOL * 10)).any())
    sparse = rf_nullspace(system.anchored(anchors), dense_limit=0)
    if method is not None:  # borderline directions fall back to iterative pinning, which is slower
        assert sparse.stats["null_method"] == method
    assert sparse.nullity == dense.nullity
    np.testing.assert_array_equal(sparse.freedom(), dense.freedom())
    return dense, sparse


@pytest.mark.slow
@settings(max_examples=12, deadline=None)
@given(st.integers(40, 250), st.sampled_from([(7, 4), (9, 5), (12, 8)]), st.integers(0, 10**6))
def test_verdict_matches_dense(n_free, degrees, seed):
    net, system = _system(n_free, *degrees, seed)
    _agree(system, net.anchors, skip_borderline=True)


@pytest.mark.slow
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
    dense = rf_nullspace(system.anchored(net.anchors), dense_limit=10**6)
    assert dense.nullity > 0
    with pytest.raises(NotLocalizableError) as err:
        solve_closed_form(system.anchored(net.anchors, net.positions))
    bad = np.flatnonzero(dense.freedom() > 0)
    assert sorted(err.value.nodes) == sorted(net.labels[net.free[b]] for b in bad)
    sol = solve_closed_form(system.anchored(net.anchors, net.positions), partial=True)
    ok = np.isfinite(sol.positions[net.free]).all(axis=1)
    assert (~ok).sum() == bad.size and sol.status == "partial"
    np.testing.assert_allclose(sol.positions[net.free[ok]], net.positions[net.free[ok]], atol=1e-6 * 100)


def test_hidden_null_direction_is_found():
    # The matrix left after pinning hides one exact null direction (eigenvalue 3e-18 of the
    # norm) behind a soft one (1.6e-10): its unpivoted factors are inaccurate (one solve has
    # a residual of 0.1 of the right-hand side) and Lanczos on them reported 1.6e-10, so a
    # null vector was missed.  The check of one solve catches it: ||A^-1 v|| is 1e16 ||v||.
    net, system = _system(806, 7, 4, 489723)
    dense, sparse = _agree(system, net.anchors)
    assert dense.nullity == 651


def _weak_chain(s):
    # p0 - 2 p1 + p2 = 0 and s (p1 - 2 p2 + p3) = 0 on points of a line: node 3 is fixed only
    # by the second row, so lambda_min(K_ff) / ||K_ff||_1 is about s^2 / 4
    from optloc.constraints import ConstraintBatch
    pos = np.outer(np.arange(4.0), [1.0, 2.0, -1.0])
    batch = ConstraintBatch([[0, 1, 2], [1, 2, 3]], weights=[[1.0, -2.0, 1.0], [s, -2 * s, s]])
    return ConstraintSystem([batch], 4), pos


def test_ill_conditioned_but_nonsingular_is_solved_with_a_warning():
    system, pos = _weak_chain(np.sqrt(4e-11))
    k = system.partition([0, 2]).K_ff.toarray()
    ratio = np.linalg.eigvalsh(k)[0] / np.abs(k).sum(axis=0).max()
    assert RANK_RTOL < ratio < 100 * RANK_RTOL
    with pytest.warns(IllConditionedWarning, match="ill-conditioned"):
        sol = solve_closed_form(system.anchored([0, 2], pos))
    np.testing.assert_allclose(sol.positions, pos, atol=1e-4)
    assert sol.unlocalizable == []
    # the earlier threshold, 1e-10, called this direction null and refused node 3
    with pytest.raises(NotLocalizableError) as err, pytest.warns(IllConditionedWarning):
        solve_closed_form(system.anchored([0, 2], pos), rank_tolerance=1e-10)
    assert err.value.nodes == [3]
    # without the weak row node 3 is not localizable at any threshold
    from optloc.constraints import ConstraintBatch
    only = ConstraintSystem([ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])], 4)
    with pytest.raises(NotLocalizableError) as err:
        solve_closed_form(only.anchored([0, 2], pos))
    assert err.value.nodes == [3]


def _pair_with_soft_tail(n0=600, lam_u=1e-15, lam_s=1e-9, theta=1e-3, seed=1):
    """Base nodes plus a pendant pair (a, b): every row is orthogonal to u = (e_a - e_b)/sqrt(2) and to
    a spread direction s, except two weak rows that make K on span{u, s} equal to
    ``lam_s q_s q_s^T + lam_u q_u q_u^T`` (relative to ||K||_1), ``q_u = cos(theta) u + sin(theta) s``."""
    import scipy.linalg as la
    from scipy.spatial import cKDTree

    from optloc.constraints import ConstraintBatch
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, n0 ** (1 / 3), (n0, 3))
    anchors = list(range(8))
    a, b, n = n0, n0 + 1, n0 + 2
    s = np.zeros(n)
    s[:n0] = np.sin(pts[:, 0]) + np.cos(1.3 * pts[:, 1]) + 0.3 * rng.standard_normal(n0)
    s[anchors] = 0
    s /= np.linalg.norm(s)
    u = np.zeros(n)
    u[a], u[b] = 1 / np.sqrt(2), -1 / np.sqrt(2)
    v = np.c_[u, s]
    rows: dict = {}

    def add(r, w):
        rows.setdefault(len(r), ([], []))
        rows[len(r)][0].append(list(r))
        rows[len(r)][1].append(list(w))

    def ortho(r):
        ns = la.null_space(np.vstack([np.ones(len(r)), v[r].T]))
        return ns @ rng.standard_normal(ns.shape[1])

    _, nb = cKDTree(pts).query(pts, 12)
    for i in range(n0):
        for _ in range(2):
            add(nb[i], ortho(nb[i]))
    for _ in range(3):
        r = np.r_[a, b, rng.choice(np.arange(8, n0), 2, replace=False)]
        add(r, ortho(r))

    def build():
        return ConstraintSystem([ConstraintBatch(np.array(x), weights=np.array(y)) for x, y in rows.values()], n)

    n1 = abs(build().partition(anchors).K_ff).sum(axis=0).max()
    qu, qs = np.array([np.cos(theta), np.sin(theta)]), np.array([-np.sin(theta), np.cos(theta)])
    for g in (np.sqrt(lam_s * n1) * qs, np.sqrt(lam_u * n1) * qu):
        r = np.r_[a, b, rng.choice(np.arange(8, n0), 3, replace=False)]
        add(r, np.linalg.lstsq(np.vstack([np.ones(r.size), u[r], s[r]]), np.r_[0, g], rcond=None)[0])
    return build(), anchors


def test_local_null_vector_keeps_its_far_tail():
    # The null direction (eigenvalue 1e-15 of the norm, not rounding) is the pair's local vector
    # plus 1e-3 of a soft mode (1e-9, far above the threshold) over the whole network, so the
    # dense null basis moves every base node by about 3e-5 > NODE_TOL.  A dense eigendecomposition
    # of the pair's block alone, or a refinement that held a second candidate's pin (a copy of
    # the same direction, dropped later) fixed, returned the bare pair: 2 nodes instead of all.
    # Found by an adversarial review (helper), with the reproducer this test is cut from.
    system, anchors = _pair_with_soft_tail()
    dense, sparse = _agree(system, anchors)
    assert dense.nullity == 3 and (dense.freedom() > 0).sum() > 500

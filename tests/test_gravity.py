"""Gravity-projected relative-position constraints (wu-gravity-relative-position)."""

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from known_answers import load_bundled

from optloc import (
    DegenerateNeighbourhoodError,
    InputError,
    MeasurementError,
    Measurements,
    Network,
    NotLocalizableError,
)
from optloc.constraints.gravity import gravity_alignment, gravity_constraints, xy_weights, z_weights
from optloc.measurements import simulate
from optloc.solvers.closed_form import solve_closed_form
from optloc.system import ConstraintSystem


def directed_network(n_free, *, n_anchors=3, extra=2, seed=None, positions=None):
    """Every free node has two in-neighbours among earlier nodes (so it is 2-reachable from the
    anchors), plus ``extra`` random in-neighbours anywhere (cycles)."""
    rng = np.random.default_rng(seed)
    n = n_anchors + n_free
    if positions is None:
        p = rng.uniform(0, 10, (n, 3))
        p[:n_anchors, 2] = np.linspace(1, 9, n_anchors) + rng.uniform(-0.5, 0.5, n_anchors)  # heights apart
    else:
        p = positions
    edges = []
    for t in range(n_anchors, n):
        edges += [(int(j), t) for j in rng.choice(t, 2, replace=False)]
        edges += [(int(j), t) for j in rng.choice(n, extra, replace=False) if j != t]
    return Network(p, edges, anchors=np.arange(n) < n_anchors,
                   sensors=[None] * n_anchors + ["relative_position"] * n_free,
                   knows_gravity=np.arange(n) >= n_anchors, directed=True, seed=rng)


def solve(net, batches):
    return solve_closed_form(ConstraintSystem(batches, net.n).anchored(net.anchors, net.positions)).positions


# ---------------------------------------------------------------- section 4.2
def test_alignment_is_the_corrected_printed_rotation():
    rng = np.random.default_rng(0)
    g = rng.standard_normal((20, 3)) * 3
    ours = gravity_alignment(g)
    np.testing.assert_allclose(ours @ (-g / np.linalg.norm(g, axis=1)[:, None])[..., None],
                               np.tile([[0.0], [0], [1]], (20, 1, 1)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(ours), 1.0)
    for gi, r in zip(g, ours):
        xg, yg, zg = gi
        if zg > 0.5 * np.linalg.norm(gi):
            continue  # nearly upside down: ours first turns half about x (any heading is as good)
        n = np.array([yg, -xg, 0.0])  # z x g_inv, as printed
        alpha = np.arccos(-zg / np.linalg.norm(gi))  # printed value; the printed n . g_inv would be 0
        v = alpha * n / np.hypot(xg, yg)  # printed: sqrt(y_g^2 + z_g^2), a slip
        big_r = scipy.linalg.expm(np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]))
        np.testing.assert_allclose(r, big_r.T, atol=1e-12)  # q' = R^{-1} q
        bad_v = alpha * n / np.hypot(yg, zg)
        bad_r = scipy.linalg.expm(np.array([[0, -bad_v[2], bad_v[1]], [bad_v[2], 0, -bad_v[0]],
                                            [-bad_v[1], bad_v[0], 0]]))
        assert abs((bad_r.T @ (-gi / np.linalg.norm(gi)))[2] - 1) > 1e-6  # does not align with gravity
    up = gravity_alignment([[0, 0, 5.0], [1e-17, 0, 1.0]])  # upside down: the printed n vanishes
    np.testing.assert_allclose(up @ np.array([0, 0, -1.0]), [[0, 0, 1.0]] * 2, atol=1e-12)


def test_simulated_gravity_follows_the_frame_convention():
    net = directed_network(5, seed=3)
    t = simulate(net, seed=0).tables["gravity"]
    # frame Q_i is local-to-global, so the global down (0, 0, -1) reads Q_i^T (0, 0, -1) locally
    np.testing.assert_allclose(t.value, np.einsum("nji,j->ni", net.frames[t.at], [0, 0, -1.0]))


# ----------------------------------------------------------- weights (3.3, 4.4)
def test_printed_two_neighbour_weights_do_not_sum_to_zero():
    rng = np.random.default_rng(1)
    r = rng.standard_normal((50, 2)) + 1j * rng.standard_normal((50, 2))
    rho, theta = np.abs(r), np.angle(r)
    printed = np.stack([np.exp(-1j * theta[:, 0]) / rho[:, 0], -np.exp(1j * theta[:, 1]) / rho[:, 1]], 1)
    sums = (printed * r).sum(axis=1)
    np.testing.assert_allclose(sums, 1 - np.exp(2j * theta[:, 1]))  # the slip: conjugate on w_ik
    assert np.abs(sums).min() > 1e-3
    w, own = xy_weights(r, mode="paper")
    np.testing.assert_array_equal(own, np.arange(50))
    np.testing.assert_allclose(w, np.stack([1 / r[:, 0], -1 / r[:, 1]], 1))  # e^{-i theta} / rho on both
    np.testing.assert_allclose((w * r).sum(axis=1), 0, atol=1e-12)


@pytest.mark.parametrize("mode", ["paper", "nullspace"])
def test_weights_sum_to_zero(mode):
    rng = np.random.default_rng(2)
    for d in (2, 3, 5):
        r = rng.standard_normal((30, d)) + 1j * rng.standard_normal((30, d))
        w, own = xy_weights(r, mode=mode)
        assert w.shape[0] == 30 * (1 if mode == "paper" else d - 1)
        np.testing.assert_allclose((w * r[own]).sum(axis=1), 0, atol=1e-12)
        z = rng.standard_normal((30, d))
        wz, ownz = z_weights(z, mode=mode)
        np.testing.assert_allclose((wz * z[ownz]).sum(axis=1), 0, atol=1e-12)
        if mode == "paper" and d > 2:  # all but the largest set to 1
            assert ((np.abs(w - 1) < 1e-15).sum(axis=1) == d - 1).all()
        if mode == "nullspace":
            for k in range(30):
                np.testing.assert_allclose(w[own == k] @ w[own == k].conj().T, np.eye(d - 1), atol=1e-12)


# ------------------------------------------------------------ exact recovery
@settings(max_examples=10, deadline=None)
@given(n_free=st.integers(2, 60), n_anchors=st.integers(2, 4), extra=st.integers(1, 3),
       seed=st.integers(0, 10_000))
def test_exact_recovery_on_2_reachable_networks(n_free, n_anchors, extra, seed):
    net = directed_network(n_free, n_anchors=n_anchors, extra=extra, seed=seed)
    batches = gravity_constraints(simulate(net, seed=seed))
    assert {b.source for b in batches} == {"gravity_xy", "gravity_z"}
    assert {b.r for b in batches if b.source == "gravity_xy"} == {2}
    np.testing.assert_allclose(solve(net, batches), net.positions, atol=1e-8)


@pytest.mark.parametrize("seed", range(6))
def test_exact_recovery_with_the_papers_weights(seed):
    # One constraint per node and part makes H square and, on larger random networks, often badly
    # conditioned (hypothesis found 54-node networks where M_ff is numerically singular); small ones here.
    net = directed_network(15, n_anchors=3, extra=2, seed=seed)
    batches = gravity_constraints(simulate(net, seed=seed), weights="paper")
    assert sum(b.m for b in batches) == 2 * 15
    np.testing.assert_allclose(solve(net, batches), net.positions, atol=1e-8)


@pytest.mark.parametrize("seed", range(8))
def test_exact_recovery_with_exactly_two_in_neighbours(seed):
    # Each node is then an affine (complex, and real in z) combination of two earlier ones; long
    # chains of such extrapolations grow ill-conditioned, so these networks are small.
    net = directed_network(8, n_anchors=2, extra=0, seed=seed)
    assert (net.degree()[net.free] == 2).all()
    for mode in ("nullspace", "paper"):
        np.testing.assert_allclose(solve(net, gravity_constraints(simulate(net, seed=seed), weights=mode)),
                                   net.positions, atol=1e-8)


@pytest.mark.parametrize("mode", ["nullspace", "paper"])
def test_in_neighbours_at_the_same_height(mode):
    p = np.array([[0, 0, 0], [5, 1, 2], [2, 3, 0.0], [4, 4, 2], [1, 6, 2]])  # node 2 at anchor 0's height,
    net = Network(p, [(0, 2), (1, 2), (2, 3), (1, 3), (3, 4), (2, 4)], anchors=[0, 1],  # 3, 4 at 1's height
                  sensors="relative_position", knows_gravity=True, directed=True, seed=4)
    meas = simulate(net, seed=0)
    t = meas.tables["relative_position"]
    g = meas.tables["gravity"]
    zloc = (t.value[t.at == 2] @ gravity_alignment(g.value[g.at == 2])[0].T)[:, 2]
    assert np.isclose(zloc, 0).any()  # the printed weight 1 / z'_20 would be infinite
    np.testing.assert_allclose(solve(net, gravity_constraints(meas, weights=mode)), p, atol=1e-9)


def test_anchors_at_one_height_do_not_fix_z():
    net = directed_network(10, n_anchors=3, seed=5)
    p = net.positions.copy()
    p[:3, 2] = 4.0
    net = directed_network(10, n_anchors=3, seed=5, positions=p)
    with pytest.raises(NotLocalizableError, match="cannot be located"):
        solve(net, gravity_constraints(simulate(net, seed=0)))


def test_noise_nullspace_weights_beat_the_papers():
    errs = {"nullspace": [], "paper": []}
    for seed in range(6):
        net = directed_network(40, seed=seed)
        meas = simulate(net, {"relative_position": 0.01, "gravity": 1e-3}, seed=seed)
        for mode in errs:
            est = solve(net, gravity_constraints(meas, weights=mode))
            errs[mode].append(np.sqrt(np.mean((est - net.positions)[net.free] ** 2)))
    assert max(errs["nullspace"]) < 0.05  # bounded, of the order of the noise
    assert np.mean(errs["nullspace"]) < 0.5 * np.mean(errs["paper"])


# ------------------------------------------------- weighted least squares (3.4)
def complex_system(net, meas, sigma):
    """H, B (complex, one row per x-y constraint) and the row variances, from the builder's weights."""
    xy = [b for b in gravity_constraints(meas) if b.source == "gravity_xy"]
    free, anc = net.free, net.anchor_indices
    col = np.full(net.n, -1)
    col[free] = np.arange(free.size)
    acol = np.full(net.n, -1)
    acol[anc] = np.arange(anc.size)
    rows_h, rows_b, var = [], [], []
    for b in xy:
        for nodes, blk, own in zip(b.nodes, b.blocks, b.owner):
            h, bb = np.zeros(free.size, complex), np.zeros(anc.size, complex)
            for v, w in zip(nodes, blk[:, 0, 0] + 1j * blk[:, 1, 0]):
                (h.__setitem__(col[v], w) if col[v] >= 0 else bb.__setitem__(acol[v], w))
            rows_h.append(h), rows_b.append(bb), var.append(sigma[own])
    return np.array(rows_h), np.array(rows_b), np.array(var)


def test_weighted_least_squares_is_phi_inverse_theta():
    net = directed_network(15, seed=7)
    meas = simulate(net, {"relative_position": 0.02}, seed=7)
    sigma = np.random.default_rng(7).uniform(0.2, 5.0, net.n)
    est = solve(net, gravity_constraints(meas, variances=sigma, variances_z=sigma))
    h, b, var = complex_system(net, meas, sigma)
    pa = net.positions[net.anchors, 0] + 1j * net.positions[net.anchors, 1]
    si = np.diag(1 / var)
    phi = h.conj().T @ si @ h
    theta = -h.conj().T @ si @ b @ pa
    p_xy = np.linalg.solve(phi, theta)
    np.testing.assert_allclose(est[net.free, 0] + 1j * est[net.free, 1], p_xy, atol=1e-10)
    # The printed H^T (no conjugate) is not the least-squares solution of the complex system.
    phi_t = h.T @ si @ h
    p_t = np.linalg.solve(phi_t, -h.T @ si @ b @ pa)
    assert np.abs(p_t - p_xy).max() > 1e-4
    cost = lambda p: np.sum(np.abs(h @ p + b @ pa) ** 2 / var)  # noqa: E731
    assert cost(p_xy) < cost(p_t)
    unweighted = solve(net, gravity_constraints(meas))
    assert np.abs(unweighted - est).max() > 1e-5  # the variances matter


# ---------------------------------------------------------------- bad input
def small_net(**kw):
    p = [[0, 0, 0], [4, 0, 1], [1, 3, 2], [2, 2, 5]]
    return Network(p, [(0, 2), (1, 2), (2, 3)], anchors=[0, 1], sensors="relative_position",
                   knows_gravity=True, directed=True, seed=0, **kw)


def test_fewer_than_two_in_neighbours():
    net = small_net()
    with pytest.raises(DegenerateNeighbourhoodError,
                       match="node 3 knows gravity but measures 1 in-neighbour.*at least 2"):
        gravity_constraints(simulate(net, seed=0))


def test_bad_gravity_records_and_options():
    net = directed_network(3, seed=1)
    recs = simulate(net, seed=0).to_records()
    k = next(i for i, r in enumerate(recs) if r["kind"] == "gravity")
    bad = [dict(r) for r in recs]
    bad[k]["value"] = [0.0, 0.0, 0.0]
    with pytest.raises(MeasurementError, match=r"gravity at \d+: zero gravity vector"):
        Measurements.from_records(net, bad)
    bad[k]["value"] = [0.0, float("nan"), 1.0]
    with pytest.raises(MeasurementError, match=rf"measurements\[{k}\]\.value(\[\d\])?: NaN"):
        Measurements.from_records(net, bad)
    bad[k]["value"] = [0.0, 1.0]
    with pytest.raises(MeasurementError, match=rf"measurements\[{k}\].value: expected a list of 3 numbers"):
        Measurements.from_records(net, bad)
    with pytest.raises(MeasurementError, match="node 0 does not have knows_gravity"):
        Measurements.from_records(net, recs + [{"kind": "gravity", "at": 0, "value": [0, 0, -1]}])
    meas = Measurements.from_records(net, recs)
    with pytest.raises(InputError, match=r"weights: expected one of \['nullspace', 'paper'\]"):
        gravity_constraints(meas, weights="ones")
    with pytest.raises(InputError, match="variances: expected positive finite variances"):
        gravity_constraints(meas, variances=np.r_[np.ones(net.n - 1), -1.0])
    with pytest.raises(InputError, match="zero gravity vector"):
        gravity_alignment([[0.0, 0, 0]])


def test_bundled_gravity_problem():

    from optloc import localize

    prob = load_bundled("wu_gravity_20")
    assert prob.network.directed and prob.network.knows_gravity.sum() == 20
    loc = localize(prob)
    assert {b.source for b in loc.system.batches} >= {"gravity_xy", "gravity_z"}
    np.testing.assert_allclose(loc.solution.positions, prob.network.positions, atol=1e-9)
    only = localize(prob, kinds=["gravity"], gravity={"weights": "paper"})
    assert {b.source for b in only.system.batches} == {"gravity_xy", "gravity_z"}
    np.testing.assert_allclose(only.solution.positions, prob.network.positions, atol=1e-9)

"""Noise-free exact recovery, invariances, and verdicts cross-checked by dense SVD."""

import numpy as np
import pytest
import scipy.linalg as la
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from optloc import (
    ConstraintSystem,
    NotLocalizableError,
    displacement_constraints,
    random_network,
    simulate,
    solve_closed_form,
)
from optloc.network import SENSOR_KINDS


def solve(net, mode="nullspace", noise=None, seed=0):
    meas = simulate(net, noise, seed=seed)
    res = displacement_constraints(meas, mode=mode)
    system = ConstraintSystem(res.batches, net.n, labels=net.labels)
    return system, solve_closed_form(system.anchored(net.anchors, net.positions[net.anchors]))


def free_nullspace_nodes(system, net):
    """Independent verdict: dense SVD of R_f (small systems only)."""
    rf = system.R[:, (3 * net.free[:, None] + np.arange(3)).ravel()].toarray()
    s = la.svdvals(rf)
    null = la.null_space(rf, rcond=1e-9)
    w = np.sqrt((null.reshape(net.free.size, 3, -1) ** 2).sum(axis=(1, 2)))
    return set(net.free[w > 1e-6].tolist()), s


@pytest.mark.parametrize("kind", ["mixed", *SENSOR_KINDS])
def test_exact_recovery_each_kind(kind):
    net = random_network(40, n_anchors=6, degree=18, sensors=kind, seed=5, localizable=False)
    system, sol = solve(net)
    scale = np.ptp(net.positions)
    assert_allclose(sol.positions, net.positions, atol=1e-8 * scale)


@pytest.mark.slow
def test_combinations_mode_agrees():
    net = random_network(24, n_anchors=6, degree=14, sensors="mixed", seed=2, localizable=False)  # C(d, 4) grows fast
    s1, sol1 = solve(net, "nullspace")
    s2, sol2 = solve(net, "combinations")
    assert s2.n_constraints > 3 * s1.n_constraints  # the default is far smaller
    assert_allclose(sol1.positions, sol2.positions, atol=1e-8 * np.ptp(net.positions))


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 10_000), kind=st.sampled_from(["mixed", *SENSOR_KINDS]))
def test_verdict_or_exact_recovery(seed, kind):
    net = random_network(25, n_anchors=5, degree=12, sensors=kind, seed=seed, localizable=False)
    try:
        system, sol = solve(net)
    except NotLocalizableError as exc:
        meas = simulate(net, seed=0)
        system = ConstraintSystem(displacement_constraints(meas).batches, net.n)
        bad, _ = free_nullspace_nodes(system, net)
        assert set(exc.nodes) == bad and bad
        return
    bad, _ = free_nullspace_nodes(system, net)
    assert not bad
    assert_allclose(sol.positions, net.positions, atol=1e-7 * np.ptp(net.positions))


def test_constraints_invariant_under_similarity_and_affine():
    net = random_network(30, n_anchors=6, degree=18, seed=4, localizable=False)
    meas = simulate(net, seed=0)
    system = ConstraintSystem(displacement_constraints(meas).batches, net.n)
    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    a = rng.normal(size=(3, 3))  # any affine map keeps scalar-weight constraints
    for m in (2.5 * q, a):
        moved = net.positions @ m.T + rng.normal(size=3)
        assert np.abs(system.residuals(moved)).max() < 1e-9 * np.abs(moved).max()
    # measurements of a rotated, translated, scaled network give the same constraints
    moved_net = net.transformed(2.0 * q, [5.0, -3.0, 1.0])
    sys2 = ConstraintSystem(displacement_constraints(simulate(moved_net, seed=0)).batches, net.n)
    assert_allclose(abs(sys2.K.toarray()), abs(system.K.toarray()), atol=1e-8)
    sol = solve_closed_form(sys2.anchored(moved_net.anchors, moved_net.positions[moved_net.anchors]))
    assert_allclose(sol.positions, moved_net.positions, atol=1e-8 * np.ptp(moved_net.positions))


def test_coplanar_anchors_leave_network_unlocalizable():
    net = random_network(20, n_anchors=6, degree=18, sensors="relative_position", seed=1, localizable=False)
    anchors = np.zeros(net.n, bool)
    anchors[np.argsort(net.positions[:, 2])[:3]] = True  # three anchors: affine freedom remains
    meas = simulate(net, seed=0)
    system = ConstraintSystem(displacement_constraints(meas).batches, net.n)
    with pytest.raises(NotLocalizableError) as exc:
        solve_closed_form(system.anchored(anchors, net.positions[anchors]))
    assert exc.value.nullity >= 3


def test_isolated_free_node_named():
    net = random_network(20, n_anchors=6, degree=18, sensors="relative_position", seed=1, localizable=False)
    meas = simulate(net, seed=0)
    batches = displacement_constraints(meas).batches
    system = ConstraintSystem(batches, net.n + 1, labels=net.labels + ["lonely"])
    anchors = np.append(net.anchors, False)
    pos = np.vstack([net.positions, [[1e3, 1e3, 1e3]]])
    with pytest.raises(NotLocalizableError, match="lonely") as exc:
        solve_closed_form(system.anchored(anchors, pos[anchors]))
    assert exc.value.nodes == ["lonely"]


def test_noise_gives_bounded_error():
    net = random_network(40, n_anchors=6, degree=18, sensors="relative_position", seed=5, localizable=False)
    _, sol = solve(net, noise={"relative_position": 0.01}, seed=3)
    assert 0 < sol.rmse(net.positions) < 1.0


def test_eq70_noisy_constraint_of_node5():
    # fang2020 (69)-(70): node 5 with Q_5 = I and the printed noise.
    p = {1: [-200, -200, 0], 2: [200, -200, 0], 5: [0, -200, 0], 6: [0, -200, 100], 7: [0, 0, 100]}
    e = {j: np.array(p[j], float) - np.array(p[5], float) for j in (1, 2, 6, 7)}
    e[1] -= [5, 5, 5]
    e[2] += [6, 7, 8]
    e[6] -= [3, 4, 4]
    e[7] += [10, 8, 9]
    mu = la.null_space(np.column_stack([e[1], e[2], e[6], e[7]]))[:, 0]
    mu = -mu / mu[3]
    # the printed coefficients 6201/61, 38449/380, -1103/551 agree to about 1e-3
    assert_allclose(mu[:3], [6201 / 61, 38449 / 380, -1103 / 551], rtol=2e-3)


def test_partial_solve_locates_the_rest():
    net = random_network(20, n_anchors=6, degree=18, sensors="relative_position", seed=1, localizable=False)
    meas = simulate(net, seed=0)
    system = ConstraintSystem(displacement_constraints(meas).batches, net.n + 1, labels=net.labels + ["lonely"])
    anchors = np.append(net.anchors, False)
    pos = np.vstack([net.positions, [[1e3, 1e3, 1e3]]])
    sol = solve_closed_form(system.anchored(anchors, pos[anchors]), partial=True)
    assert sol.status == "partial" and sol.unlocalizable == ["lonely"]
    assert np.isnan(sol.positions[-1]).all()
    assert_allclose(sol.positions[:-1], net.positions, atol=1e-8 * np.ptp(net.positions))

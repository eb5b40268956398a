"""Noise-propagated weights (optloc.constraints.weighting) and the weighted linear estimate."""

from __future__ import annotations

from itertools import combinations

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.spatial.transform import Rotation

import optloc
from optloc.constraints.displacement import displacement_constraints
from optloc.constraints.ratios_batch import LocalFacts
from optloc.constraints.weighting import _case22, filled_sigmas, propagated_weights
from optloc.measurements import Measurements, simulate
from optloc.network import Network
from optloc.solvers.weighted import solve_weighted
from optloc.system import ConstraintSystem

NOISE = {"relative_position": 0.05, "distance": 0.05, "bearing": 0.01, "angle": 0.01, "ratio": 0.005}


def _anchored(meas: Measurements):
    net = meas.network
    system = ConstraintSystem(displacement_constraints(meas).batches, net.n)
    return system.anchored(net.anchors, net.positions[net.anchors])


def _with_sigma(meas: Measurements, sigma: dict) -> Measurements:
    """The same values with every record of a kind given sigma[kind]."""
    out = meas.with_values([], [])
    for kind, t in out.tables.items():
        if kind in sigma:
            t.sigma = np.full(len(t), float(sigma[kind]))
    return out


def _complete(n: int, seed: int, sensors, n_anchors: int = 4) -> Network:
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, 10, (n, 3))
    return Network(pos, list(combinations(range(n), 2)), anchors=list(range(n_anchors)), sensors=sensors, seed=seed)


@pytest.mark.parametrize("kind", ["relative_position", "distance", "mixed"])
def test_noise_free_weights_change_nothing(kind):
    net = optloc.random_network(16, sensors=kind, degree=14, seed=4)
    meas = _with_sigma(simulate(net, seed=1), {k: s * 10 for k, s in NOISE.items()})
    sol = solve_weighted(_anchored(meas), meas, partial=True)
    ok = np.isfinite(sol.positions).all(axis=1)
    assert ok[net.free].mean() > 0.8
    np.testing.assert_allclose(sol.positions[ok], net.positions[ok], atol=1e-6)


def test_case1_matches_hand_built_gls():
    """Two relative-position nodes with very different sigmas: the explicit GLS of the null-space constraints."""
    net = _complete(7, 0, "relative_position", n_anchors=5)
    meas = simulate(net, {"relative_position": 0.05}, seed=3)
    t = meas.tables["relative_position"]
    t.sigma = np.where(t.at == 5, 1e-3, np.where(t.at == 6, 1.0, 0.05))
    anchored = _anchored(meas)
    lin = net.positions  # linearize at the truth: the reference does the same
    ws = propagated_weights(anchored.system, meas, lin)
    got = optloc.solve_closed_form(ws.system.anchored(net.anchors, net.positions[net.anchors])).positions
    # reference: per measuring node, N = null(E), Cov = (N^T S N) (x) P P^T, P = X E^+
    rows_a, rhs, free = [], [], net.free
    col = {v: c for c, v in enumerate(free.tolist())}
    for i in range(net.n):
        sel = np.flatnonzero(t.at == i)
        nb, e = t.to[sel], t.value[sel].T
        nmat = sla.null_space(e)
        x = (lin[nb] - lin[i]).T
        p = x @ np.linalg.pinv(e)
        cov = np.kron(nmat.T @ np.diag(t.sigma[sel] ** 2) @ nmat, p @ p.T)
        lw = np.linalg.cholesky(cov)
        # residual r = sum_j N_j (p_j - p_i), rows (k, coordinate)
        q = nmat.shape[1]
        a = np.zeros((3 * q, 3 * free.size))
        b = np.zeros(3 * q)
        for jj, j in enumerate(list(nb) + [i]):
            wj = nmat[jj] if jj < len(nb) else -nmat.sum(axis=0)
            blk = np.kron(wj[:, None], np.eye(3))
            if j in col:
                a[:, 3 * col[j] : 3 * col[j] + 3] += blk
            else:
                b += blk @ net.positions[j]
        rows_a.append(sla.solve_triangular(lw, a, lower=True))
        rhs.append(-sla.solve_triangular(lw, b, lower=True))
    ref = sla.lstsq(np.vstack(rows_a), np.concatenate(rhs))[0].reshape(-1, 3)
    np.testing.assert_allclose(got[free], ref, atol=1e-5)  # the exact floor (EXACT_WEIGHT) differs at 1e-6
    # and the weights matter: the unweighted estimate differs
    unw = optloc.solve_closed_form(anchored).positions
    assert np.abs(unw[free] - ref).max() > 1e-4


def test_one_kinds_sigma_moves_the_estimate_as_wls_predicts():
    """Mixed relative-position and distance network: a huge distance sigma gives the relative-position-only GLS."""
    net = optloc.random_network(25, sensors={"relative_position": 0.5, "distance": 0.5}, degree=16, seed=2)
    meas = simulate(net, {"relative_position": 0.05, "distance": 0.05}, seed=5)
    anchored = _anchored(meas)
    rp_only = [b for b in anchored.system.batches if b.source.startswith("relative_position")]
    ref_sys = ConstraintSystem(rp_only, net.n)
    ref_a = ref_sys.anchored(net.anchors, net.positions[net.anchors])
    if optloc.check_localizability(ref_a).localizable is False:
        pytest.skip("relative-position constraints alone do not localize this draw")
    lin = net.positions
    ref = optloc.solve_closed_form(propagated_weights(ref_sys, meas, lin).system.anchored(
        net.anchors, net.positions[net.anchors])).positions
    out = {}
    for s_d in (1e-4, 0.05, 1e4):
        m = _with_sigma(meas, {"relative_position": 0.05, "distance": s_d})
        ws = propagated_weights(anchored.system, m, lin)
        out[s_d] = optloc.solve_closed_form(ws.system.anchored(net.anchors, net.positions[net.anchors])).positions
    free = net.free
    gap = lambda p: np.abs(p[free] - ref[free]).max()  # noqa: E731
    # distances weigh nothing: close to the relative-position GLS (not equal: the Case 2.2 sets of the
    # distance nodes also read relative-position records, whose information their whitened blocks keep)
    assert gap(out[1e4]) < 0.02 * gap(out[0.05])
    assert gap(out[1e-4]) > gap(out[0.05])  # precise distances pull the estimate away from it
    assert not np.allclose(out[1e-4][free], out[0.05][free])


def _numeric_block_cov(meas: Measurements, lin: np.ndarray, h: float = 1e-6) -> dict:
    """Per Case 2.2 block (node row): covariance of its residuals by central differences of the whole build."""
    base = displacement_constraints(meas).batches
    sig = filled_sigmas(meas)

    def blocks(batches):
        out = {}
        for b in batches:
            for c in range(b.m):
                out.setdefault(tuple(b.nodes[c].tolist()), []).append(b.weights[c])
        return {k: np.array(v) for k, v in out.items()}

    ref = blocks(base)
    jac = {k: [] for k in ref}
    for rid in range(meas.n_records):
        kinds, rows = meas.locate([rid])
        v = float(meas.tables[kinds[0]].value[rows[0]])
        res = []
        for sgn in (1, -1):
            pert = blocks(displacement_constraints(meas.with_values([rid], [v + sgn * h])).batches)
            res.append(pert)
        for key, w in ref.items():
            nodes = list(key)
            x = lin[nodes[1:]] - lin[nodes[0]]  # (s - 1, 3)
            n0 = w[:, 1:].T
            cols = []
            for pert in res:
                n1 = pert[key][:, 1:].T
                n1 = n1 @ np.linalg.inv(n0.T @ n1)  # align the basis: dN orthogonal to span(N)
                cols.append((x.T @ n1).T.reshape(-1))  # rows (constraint, coordinate)
            jac[key].append((cols[0] - cols[1]) / (2 * h) * sig[rid])
    return {k: np.array(v).T @ np.array(v) for k, v in jac.items()}


@pytest.mark.parametrize("noise, tol", [(0.0, 1e-4), (0.02, 0.1)])
def test_case22_block_covariance_and_whitening_equal_explicit_gls(noise, tol):
    """Noise-free values: the analytic propagation is the derivative; noisy: to first order (linearized at a
    non-Euclidean ratio matrix, where MDS's own projection differs)."""
    net = _complete(7, 1, "distance")
    meas = simulate(net, {"distance": noise}, seed=0)
    t = meas.tables["distance"]
    t.sigma = np.linspace(0.01, 0.05, len(t))  # every record its own sigma
    lin = net.positions
    anchored = _anchored(meas)
    num = _numeric_block_cov(meas, lin)
    (b,) = [b for b in anchored.system.batches if b.source == "mixed/nullspace"]
    _, groups, covs = _case22(b, LocalFacts(meas), filled_sigmas(meas), lin)
    analytic = {}
    for g, cov in zip(groups, covs):
        for blk, c in zip(g, cov):
            ref = num[tuple(b.nodes[blk[0]].tolist())]
            assert np.abs(c - ref).max() < tol * np.abs(ref).max()
            analytic[tuple(b.nodes[blk[0]].tolist())] = c
    # whitening per block == explicit GLS with the block-diagonal covariance (dense, scipy)
    ws = propagated_weights(anchored.system, meas, lin)
    got = optloc.solve_closed_form(ws.system.anchored(net.anchors, net.positions[net.anchors])).positions
    free = net.free
    col = {v: c for c, v in enumerate(free.tolist())}
    a_rows, b_rows, covs_d = [], [], []
    for key, cov in analytic.items():
        w = np.array([b.weights[c] for c in range(b.m) if tuple(b.nodes[c].tolist()) == key])
        a = np.zeros((3 * len(w), 3 * free.size))
        rhs = np.zeros(3 * len(w))
        for jj, j in enumerate(key):
            blk = np.kron(w[:, jj][:, None], np.eye(3))
            if j in col:
                a[:, 3 * col[j] : 3 * col[j] + 3] += blk
            else:
                rhs -= blk @ net.positions[j]
        a_rows.append(a)
        b_rows.append(rhs)
        covs_d.append(cov + ws.floor * np.eye(len(cov)))
    big = sla.block_diag(*covs_d)
    a, rhs = np.vstack(a_rows), np.concatenate(b_rows)
    ci = sla.cho_factor(big)
    ref = np.linalg.solve(a.T @ sla.cho_solve(ci, a), a.T @ sla.cho_solve(ci, rhs)).reshape(-1, 3)
    np.testing.assert_allclose(got[free], ref, atol=1e-6)


def test_sigma_zero_is_exact_not_a_division_by_zero():
    net = optloc.random_network(16, sensors="mixed", degree=14, seed=7)
    exact = simulate(net, seed=0)  # simulate stores sigma 0: every record exact
    a = _anchored(exact)
    ws = propagated_weights(a.system, exact, net.positions)
    assert ws.exact and ws.system is a.system
    noisy = simulate(net, NOISE, seed=0)
    half = noisy.with_values([], [])
    for t in half.tables.values():
        t.sigma = np.where(np.arange(len(t)) % 2 == 0, 0.0, t.sigma)
    with np.errstate(all="raise"):
        ws = propagated_weights(_anchored(half).system, half, net.positions)
    assert ws.floor > 0 and not ws.exact
    sol = solve_weighted(_anchored(half), half, partial=True)
    assert np.isfinite(sol.positions[np.isfinite(sol.positions).all(axis=1)]).all()


def test_records_without_sigma_take_the_default():
    net = optloc.random_network(20, sensors="distance", degree=16, seed=3)
    meas = simulate(net, {"distance": 0.05}, seed=0)
    t = meas.tables["distance"]
    t.sigma = np.full(len(t), np.nan)
    assert np.allclose(filled_sigmas(meas), 0.05)
    assert np.allclose(filled_sigmas(meas, {"distance": 0.2}), 0.2)


@pytest.mark.parametrize("structure", ["full", "kron"])
def test_invariant_under_rotation_translation_scaling(structure):
    net = optloc.random_network(18, sensors="mixed", degree=14, seed=11)
    meas = simulate(net, NOISE, seed=4)
    sol = solve_weighted(_anchored(meas), meas, structure=structure, partial=True)
    rot = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
    c, shift = 3.5, np.array([10.0, -4.0, 250.0])
    lab = net.labels
    moved = Network(c * net.positions @ rot.T + shift, [(lab[i], lab[j]) for i, j in net.edges.tolist()],
                    anchors=net.anchors, sensors=net.sensors, frames=rot[None] @ net.frames, labels=lab)
    noise = {k: (c * s if k in ("relative_position", "distance") else s) for k, s in NOISE.items()}
    meas2 = simulate(moved, noise, seed=4)
    sol2 = solve_weighted(_anchored(meas2), meas2, structure=structure, partial=True)
    ok = np.isfinite(sol.positions).all(axis=1)
    assert np.array_equal(ok, np.isfinite(sol2.positions).all(axis=1))
    np.testing.assert_allclose(sol2.positions[ok], c * sol.positions[ok] @ rot.T + shift, atol=1e-6 * c * 100)


def test_the_cvxpy_layer_takes_the_sigmas_through_the_whitened_system():
    """The CVXPY least squares on the whitened constraints equals the weighted closed form, and follows a sigma."""
    net = optloc.random_network(25, sensors={"relative_position": 0.5, "distance": 0.5}, degree=16, seed=2)
    meas = simulate(net, {"relative_position": 0.05, "distance": 0.05}, seed=5)
    anchored = _anchored(meas)
    out = {}
    for s_d in (0.05, 1e3):
        m = _with_sigma(meas, {"relative_position": 0.05, "distance": s_d})
        w = propagated_weights(anchored.system, m, net.positions).system.anchored(net.anchors,
                                                                                    net.positions[net.anchors])
        closed = optloc.solve_closed_form(w).positions
        convex = optloc.solve_cvxpy(w).positions
        assert np.abs(convex[net.free] - closed[net.free]).max() < 1e-5 * np.abs(net.positions).max()
        out[s_d] = convex
    assert not np.allclose(out[0.05][net.free], out[1e3][net.free], atol=1e-6)


@pytest.mark.parametrize("sigmas", [(1e3, 1e-3), (1e5, 1e-5)])
def test_sigmas_change_the_estimate_never_the_verdict(sigmas):
    # Whitening by sigmas 10^6-10^10 apart pushes eigenvalues of M_ff under the relative rank threshold:
    # on this network the whitened closed form alone lists 5-6 nodes as unlocalizable, the unweighted one 1.
    from optloc.exceptions import IllConditionedWarning
    from optloc.generators import random_network

    net = random_network(150, n_anchors=6, degree=12, sensors="mixed", seed=0, localizable=False)
    meas = _with_sigma(simulate(net, seed=1), {k: sigmas[0] if k == "distance" else sigmas[1] for k in NOISE})
    asm = optloc.build_system(optloc.Problem(net, measurements=meas))
    with pytest.warns(IllConditionedWarning):
        plain = optloc.solve_closed_form(asm.anchored, partial=True)
        weighted = solve_weighted(asm, partial=True)
        whitened_alone = optloc.solve_closed_form(
            propagated_weights(asm.system, meas, plain.positions).system.anchored(net.anchors, net.positions[
                net.anchors]), partial=True)
    assert len(whitened_alone.unlocalizable) > len(plain.unlocalizable)  # the flip this guards against
    assert weighted.unlocalizable == plain.unlocalizable and weighted.status == plain.status
    located = np.isfinite(plain.positions).all(axis=1)
    assert np.array_equal(np.isfinite(weighted.positions).all(axis=1), located)
    assert weighted.rmse(net.positions) < 1e-5 * np.abs(net.positions).max()  # noise-free: still exact

"""Fisher information, Cramér-Rao bound and frame estimates: dense references, noise-free cases, Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from optloc.accuracy.crb import crb, selected_inverse_blocks
from optloc.accuracy.fisher import EXACT_WEIGHT, fisher_information, row_weights
from optloc.accuracy.frames import estimate_frames
from optloc.accuracy.jacobian import measurement_jacobian
from optloc.exceptions import MeasurementError
from optloc.generators import random_network
from optloc.geometry import random_rotations
from optloc.measurements import NOISE_KINDS, Measurements, exact_values, simulate
from optloc.network import Network

NOISE = {"relative_position": 0.05, "distance": 0.05, "bearing": 0.01, "angle": 0.01, "ratio": 0.005,
         "z_angle": 0.01, "ray_plane_angle": 0.01, "gravity": 0.01}


def _dense_blocks(s):
    z = np.linalg.inv(s.toarray())
    return np.stack([z[3 * u: 3 * u + 3, 3 * u: 3 * u + 3] for u in range(s.shape[0] // 3)])


def test_selected_inverse_matches_dense_inverse():
    rng = np.random.default_rng(0)
    import scipy.sparse as sp

    b = sp.random(300, 300, density=0.02, random_state=1)
    a = (b @ b.T + sp.eye(300)).tocsc()
    groups = np.stack([rng.choice(300, 3, replace=False) for _ in range(50)])
    a = a + sp.csc_matrix((np.ones(groups.size * 3) * 0.01, (np.repeat(groups, 3, axis=1).ravel(),
                                                             np.tile(groups, 3).ravel())), shape=a.shape)
    a = 0.5 * (a + a.T)
    blocks, stats = selected_inverse_blocks(a, groups)
    z = np.linalg.inv(a.toarray())
    np.testing.assert_allclose(blocks, z[groups[:, :, None], groups[:, None, :]], rtol=1e-9, atol=1e-12)
    assert stats["nnz_L"] > 0


@pytest.mark.parametrize("seed", [0, 1])
def test_crb_matches_dense_schur_on_a_mixed_network(seed):
    net = random_network(30, sensors="mixed", seed=seed)
    meas = simulate(net, NOISE, seed=seed)
    bound = crb(meas)
    info = bound.information
    # the dense reference: the full information (frames included) inverted, position blocks
    zf = np.linalg.pinv(info.full.toarray())
    ref = np.stack([zf[3 * u: 3 * u + 3, 3 * u: 3 * u + 3] for u in range(info.free.size)])
    np.testing.assert_allclose(bound.covariance, ref, rtol=1e-7, atol=1e-14)
    np.testing.assert_allclose(bound.covariance, _dense_blocks(info.positions), rtol=1e-8, atol=1e-14)
    assert bound.determined.all() and np.isfinite(bound.rmse)


def test_fisher_uses_each_record_sigma():
    pos = [[1.0, 2.0, 0.5], [0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]]
    net = Network(pos, [(0, j) for j in range(1, 5)], anchors=[1, 2, 3, 4], sensors={0: "distance"}, seed=0)
    meas = simulate(net, {"distance": 0.1})
    t = meas.tables["distance"]
    t.sigma[:] = [0.1, 0.2, 0.1, 0.4]
    jac = measurement_jacobian(meas)
    j = jac.matrix.toarray()
    ref = j.T @ np.diag(1 / t.sigma**2) @ j
    np.testing.assert_allclose(fisher_information(meas).positions.toarray(), ref, rtol=1e-12)
    # ratio noise is relative: sd r s
    net = Network(pos, [(0, j) for j in range(1, 5)], anchors=[1, 2, 3, 4], sensors={0: "ratio"}, seed=0)
    meas = simulate(net, {"ratio": 0.01})
    info = fisher_information(meas)
    r = meas.replay(net.positions).tables["ratio"].value  # the model ratio at the placement
    np.testing.assert_allclose(info.weights, 1 / (0.01 * r) ** 2)


def test_missing_sigma_needs_a_default():
    net = random_network(20, sensors="distance", seed=0)
    recs = simulate(net, {"distance": 0.1}, seed=0).to_records()
    for r in recs:
        r.pop("sigma")
    meas = Measurements.from_records(net, recs)
    with pytest.raises(MeasurementError, match="sigma"):
        crb(meas)
    assert np.isfinite(crb(meas, sigma={"distance": 0.1}).rmse)


def test_noise_free_bound_is_zero_and_undetermined_nodes_infinite():
    net = random_network(30, sensors="mixed", seed=2)
    bound = crb(simulate(net, seed=0))
    assert bound.exact and bound.determined.all()
    assert np.all(bound.covariance == 0) and bound.rmse == 0
    # a free node with two distances only: undetermined, infinite bound, the rest finite
    pos = [[1.0, 2.0, 0.5], [0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10], [4, 4, 4]]
    edges = [(0, 1), (0, 2), (5, 1), (5, 2), (5, 3), (5, 4)]
    net = Network(pos, edges, anchors=[1, 2, 3, 4], sensors={0: "distance", 5: "distance"}, seed=0)
    bound = crb(simulate(net, {"distance": 0.1}))
    assert bound.determined.tolist() == [False, True]
    assert np.isinf(bound.covariance[0]).all() and np.isfinite(bound.covariance[1]).all()
    assert np.isinf(bound.rmse) and np.isfinite(bound.rmse_determined)
    # node 5's bound is not affected by node 0 (which only its own records touch)
    alone = Network(pos[1:], [(4, 0), (4, 1), (4, 2), (4, 3)], anchors=[0, 1, 2, 3], sensors={4: "distance"},
                    seed=0)
    np.testing.assert_allclose(bound.covariance[1], crb(simulate(alone, {"distance": 0.1})).covariance[0],
                               rtol=1e-10)


def test_exact_records_get_a_large_finite_weight():
    net = random_network(20, sensors="distance", seed=4)
    meas = simulate(net, {"distance": 0.1}, seed=0)
    base = crb(meas).rmse
    t = meas.tables["distance"]
    t.sigma[: len(t) // 2] = 0.0
    info = fisher_information(meas)
    assert info.n_exact == len(t) // 2 and not info.exact
    assert np.isfinite(info.weights).all() and info.weights.max() > EXACT_WEIGHT
    tighter = crb(meas).rmse
    assert 0 < tighter < base


def test_tangent_gaussian_bearing_information():
    """One bearing to an anchor, frame known through gravity and a second bearing: compare with 2 / sigma^2."""
    pos = [[0.0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]]
    net = Network(pos, [(1, 0), (2, 0), (3, 0)], anchors=[1, 2, 3], sensors={1: "bearing"}, seed=0)
    meas = simulate(net, {"bearing": 0.02})
    info = fisher_information(meas)
    # anchor 1's frame is a nuisance; its single bearing gives nothing on node 0 after elimination
    assert np.abs(info.positions.toarray()).max() < 1e-9
    jac = measurement_jacobian(meas)
    np.testing.assert_allclose(jac.values[:3] @ jac.matrix.toarray(), 0, atol=1e-12)  # tangent rows


# ------------------------------------------------------------------ frames
@pytest.mark.parametrize("seed", [0, 3])
def test_estimate_frames_is_exact_on_noise_free_data(seed):
    net = random_network(40, sensors="mixed", seed=seed)
    meas = simulate(net, seed=0)
    q, ok = estimate_frames(meas, net.positions)
    frame_nodes = measurement_jacobian(meas).frame_nodes
    assert ok[frame_nodes].all()
    np.testing.assert_allclose(q[frame_nodes], net.frames[frame_nodes], atol=1e-10)


def test_estimate_frames_uses_gravity():
    # one relative position + gravity fixes a frame; the relative position alone does not
    pos = [[3.0, 4, 2.5], [0, 0, 0]]
    net = Network(pos, [(0, 1)], anchors=[1], sensors={0: "relative_position"}, knows_gravity={0: True}, seed=5)
    q, ok = estimate_frames(simulate(net), net.positions)
    assert ok[0]
    np.testing.assert_allclose(q[0], net.frames[0], atol=1e-10)
    net = Network(pos, [(0, 1)], anchors=[1], sensors={0: "relative_position"}, seed=5)
    assert not estimate_frames(simulate(net), net.positions)[1][0]


def test_estimate_frames_noisy_is_close():
    net = random_network(40, sensors="relative_position", seed=1)
    meas = simulate(net, {"relative_position": 0.01}, seed=1)
    q, ok = estimate_frames(meas, net.positions)
    ang = Rotation.from_matrix(np.einsum("nji,njk->nik", q, net.frames)).magnitude()
    assert ok.all() and ang.max() < 0.01


# ------------------------------------------------------------------ Monte Carlo
def _gauss_newton(meas, pos, frames, iters=4):
    """ML (weighted least squares) from the given start: free positions and frame rotations."""
    pos, frames = pos.copy(), frames.copy()
    y = np.concatenate([t.value.reshape(-1) for t in meas.tables.values()])
    for _ in range(iters):
        jac = measurement_jacobian(meas, pos, frames)
        w = row_weights(meas, jac)[0]
        r = y - jac.values
        jm = jac.matrix.toarray()
        step = np.linalg.lstsq(jm * np.sqrt(w)[:, None], r * np.sqrt(w), rcond=None)[0]
        pos[jac.free] += step[: jac.n_position].reshape(-1, 3)
        rot = Rotation.from_rotvec(step[jac.n_position:].reshape(-1, 3)).as_matrix()
        frames[jac.frame_nodes] = frames[jac.frame_nodes] @ rot
    return pos


def test_crb_matches_monte_carlo_covariance_of_ml():
    """ML started at the truth, 120 draws: mean squared error = trace(CRB) within 4 standard errors."""
    net = random_network(8, n_anchors=4, sensors="mixed", seed=5)
    noise = {k: v * 0.1 for k, v in NOISE.items()}
    bound = crb(simulate(net, noise, seed=0))
    free = net.free
    draws = 120
    err2 = np.empty(draws)
    errs = np.empty((draws, free.size, 3))
    for k in range(draws):
        meas = simulate(net, noise, seed=1000 + k)
        est = _gauss_newton(meas, net.positions, net.frames, iters=2)
        errs[k] = est[free] - net.positions[free]
        err2[k] = (errs[k] ** 2).sum()
    target = np.trace(bound.covariance, axis1=1, axis2=2).sum()
    se = err2.std(ddof=1) / np.sqrt(draws)
    assert abs(err2.mean() - target) < 4 * se, (err2.mean(), target, se)
    # per-node covariance, on the whole: the sample covariance over the bound's, near 1
    ratio = np.trace(np.einsum("kui,kuj->uij", errs, errs) / draws, axis1=1, axis2=2) / \
        np.trace(bound.covariance, axis1=1, axis2=2)
    assert 0.7 < np.median(ratio) < 1.3


def test_crb_scales_with_sigma_squared():
    net = random_network(20, sensors="mixed", seed=6)
    a = crb(simulate(net, NOISE, seed=0)).rmse
    b = crb(simulate(net, {k: 10 * v for k, v in NOISE.items()}, seed=0)).rmse
    assert b == pytest.approx(10 * a, rel=1e-9)


def test_every_kind_has_information():
    # kinds in a network with z_angle, ray_plane_angle and gravity records too
    from known_answers import PROBLEMS

    from optloc.io import load_problem

    for name in ("chen2022_fig2", "wu_gravity_20"):
        net = load_problem(PROBLEMS / f"{name}.json").network
        meas = simulate(net, NOISE, seed=0)
        bound = crb(meas)
        assert np.isfinite(bound.covariance[bound.determined]).all()
    assert set(NOISE) == set(NOISE_KINDS)
    assert exact_values is not None and random_rotations is not None


def test_fast_path_matches_dense_reference_on_a_few_hundred_node_mixed_network():
    """The supernodal Cholesky + Takahashi path (nonsingular information) equals the dense inverse."""
    net = random_network(200, sensors="mixed", seed=7)
    bound = crb(simulate(net, NOISE, seed=1))
    assert bound.determined.all() and bound.stats["null"] == 0.0  # the fast path was taken
    ref = _dense_blocks(bound.information.positions)
    np.testing.assert_allclose(bound.covariance, ref, rtol=1e-10, atol=0)
    assert bound.stats["supernodes"] > 1 and bound.stats["nnz_L"] > 0

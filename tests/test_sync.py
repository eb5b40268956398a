"""The frames-first start of bearing and angle networks (optloc.accuracy.sync)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from optloc.accuracy.refine import refine
from optloc.accuracy.sync import frame_start, local_directions, relative_frames, synchronize_frames
from optloc.exceptions import InputError
from optloc.generators import random_network
from optloc.measurements import simulate
from optloc.network import Network


def _net(kind, n=120, seed=3, n_anchors=8):
    return random_network(n, n_anchors=n_anchors, degree=12, sensors=kind, seed=seed, localizable=False)


def _rmse(p, net, nodes=None):
    nodes = net.free if nodes is None else nodes
    e = np.linalg.norm(p[nodes] - net.positions[nodes], axis=1)
    return float(np.sqrt(np.nanmean(e**2)))


def _with(net, positions=None, frames=None, anchors=None):
    return Network(net.positions if positions is None else positions, net.edges,
                   anchors=net.anchors if anchors is None else anchors,
                   frames=net.frames if frames is None else frames, sensors=net.sensors)


# ------------------------------------------------------------------ noise-free
@pytest.mark.parametrize("kind", ["bearing", "angle", "relative_position", {"bearing": 0.5, "angle": 0.5}])
def test_noise_free_start_is_exact(kind):
    net = _net(kind)
    p = frame_start(simulate(net, seed=0))
    ok = np.isfinite(p).all(axis=1)
    assert ok[net.free].mean() >= 0.95
    assert np.abs(p[ok] - net.positions[ok]).max() <= 1e-7 * np.abs(net.positions).max()
    assert np.array_equal(p[net.anchor_indices], net.positions[net.anchor_indices])


def test_relative_frames_and_synchronized_frames_are_the_true_ones():
    net = _net("bearing", n=80)
    meas = simulate(net, seed=0)
    at, to, b, var, proper = local_directions(meas)
    assert proper.all()
    i, j, r, w = relative_frames(at, to, b, var, proper, net.n)
    assert i.size > net.n and (w > 0).all()
    q = net.frames
    assert np.abs(r - q[i].transpose(0, 2, 1) @ q[j]).max() < 1e-10
    f, comp = synchronize_frames(net.n, i, j, r, w, proper=True)
    assert (comp == 0).all()
    g = f @ q.transpose(0, 2, 1)  # one global rotation for every node
    assert np.abs(g - g[0]).max() < 1e-10 and np.isclose(np.linalg.det(g[0]), 1.0)


def test_angle_frames_may_be_reflected_but_are_consistent():
    # each angle node's frame is its Gram embedding's, a reflection or not; the relative transforms pick it
    net = _net("angle", n=80, seed=1)
    at, to, b, var, proper = local_directions(simulate(net, seed=0))
    assert not proper.any()
    i, j, r, w = relative_frames(at, to, b, var, proper, net.n)
    f, comp = synchronize_frames(net.n, i, j, r, w, proper=False)
    on = comp >= 0
    assert on.mean() > 0.95
    # global directions from the synchronized frames: one orthogonal map of the true ones
    e = net.positions[to] - net.positions[at]
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    sel = on[at]
    g = np.einsum("mij,mj->mi", f[at[sel]], b[sel])
    u, _, vt = np.linalg.svd(e[sel].T @ g)
    assert np.abs(g @ (u @ vt).T - e[sel]).max() < 1e-8
    dets = np.linalg.det(f[on])
    assert (dets < 0).any() and (dets > 0).any()  # reflected and proper frames both occur, and are reconciled


def test_parts_without_anchors_are_left_unplaced_or_posed_by_the_reference():
    net = _net("bearing", n=100, seed=5)
    anchors = np.zeros(net.n, bool)
    anchors[net.anchor_indices[:2]] = True  # two anchors: the global rotation about their line is free
    meas = simulate(_with(net, anchors=anchors), {"bearing": 0.01}, seed=0)
    p = frame_start(meas)
    assert np.isfinite(p).all(axis=1).sum() == 2
    ref = net.positions + np.random.default_rng(0).normal(0.0, 5.0, net.positions.shape)
    p = frame_start(meas, reference=ref)
    ok = np.isfinite(p).all(axis=1)
    assert ok.mean() > 0.95 and _rmse(p, net, np.flatnonzero(ok)) < 2.0


def test_a_part_the_directions_do_not_fix_is_not_placed():
    # a bearing node among distance nodes: what only distance nodes tie is not parallel rigid
    net = _net({"bearing": 0.4, "distance": 0.6}, seed=5)
    p = frame_start(simulate(net, seed=0))
    ok = np.isfinite(p).all(axis=1)
    assert 0.5 < ok[net.free].mean() < 1.0
    assert np.abs(p[ok] - net.positions[ok]).max() <= 1e-7 * np.abs(net.positions).max()


# ------------------------------------------------------------------ equivariance
@pytest.mark.parametrize("kind", ["bearing", "angle"])
def test_rigid_motion_of_the_network_moves_the_estimate_with_it(kind):
    net = _net(kind, n=80, seed=5)
    rot = Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).as_matrix()
    shift = np.array([5.0, -20.0, 7.0])
    # frames turned with the network: every record is the same
    moved = _with(net, positions=net.positions @ rot.T + shift, frames=rot @ net.frames)
    m0, m1 = simulate(net, {kind: 0.01}, seed=1), simulate(moved, {kind: 0.01}, seed=1)
    assert np.allclose(m0.tables[kind].value, m1.tables[kind].value)
    p0, p1 = frame_start(m0), frame_start(m1)
    assert np.isfinite(p0).all() and np.isfinite(p1).all()
    assert np.abs(p1 - (p0 @ rot.T + shift)).max() < 1e-6
    s0 = refine(m0, p0, compute_std=False, tolerance=1e-12)
    s1 = refine(m1, p1, compute_std=False, tolerance=1e-12)
    assert np.abs(s1.positions - (s0.positions @ rot.T + shift)).max() < 1e-6


# ------------------------------------------------------------------ noisy
@pytest.mark.parametrize("kind,seed", [("bearing", 3), ("bearing", 4), ("angle", 3), ("angle", 4)])
def test_noisy_start_lets_the_refinement_reach_maximum_likelihood(kind, seed):
    net = _net(kind, n=150, seed=seed)
    meas = simulate(net, {kind: 0.01}, seed=seed)
    p = frame_start(meas)
    ok = np.isfinite(p).all(axis=1)
    assert ok[net.free].mean() >= 0.95
    assert _rmse(p, net) < 1.0
    sol = refine(meas, p, compute_std=False)
    ml = refine(meas, net.positions, frames=net.frames, loss="linear", compute_std=False, locate_undetermined=False)
    assert _rmse(sol.positions, net) <= 1.2 * _rmse(ml.positions, net)


# ------------------------------------------------------------------ input
def test_no_direction_records_is_an_input_error():
    net = _net("distance", n=30)
    with pytest.raises(InputError, match="bearing"):
        frame_start(simulate(net, seed=0))


def test_no_wrong_reflection_is_kept_on_a_noisy_angle_network():
    # at 1,000 nodes, a few edges whose triangles are nearly coplanar let noise make the wrong reflection look
    # four times worse than the right one; the calibrated chi-square test rejects them (one was kept without it,
    # and its node ended 4 units off)
    net = random_network(1000, n_anchors=8, degree=12, sensors="angle", seed=4, localizable=False)
    at, to, b, var, proper = local_directions(simulate(net, {"angle": 0.01}, seed=4))
    e = net.positions[to] - net.positions[at]
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    ptr = np.searchsorted(at, np.arange(net.n + 1))
    f = np.full((net.n, 3, 3), np.nan)  # each node's embedding frame: F_i b_ij ~ e_ij
    for i in np.flatnonzero(np.diff(ptr)).tolist():
        s = slice(ptr[i], ptr[i + 1])
        u, _, vt = np.linalg.svd(e[s].T @ b[s])
        f[i] = u @ vt
    i, j, r, _ = relative_frames(at, to, b, var, proper, net.n)
    err = np.linalg.norm(r - f[i].transpose(0, 2, 1) @ f[j], axis=(1, 2))
    assert i.size > 5 * net.n
    assert err.max() < 0.2


def test_reference_of_the_wrong_shape_is_an_input_error():
    net = _net("bearing", n=30)
    with pytest.raises(InputError, match="reference"):
        frame_start(simulate(net, seed=0), reference=np.zeros((3, 3)))

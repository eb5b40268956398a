"""The stitched start of range networks (optloc.accuracy.stitch) and the refinement's repair of misplaced nodes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from optloc.accuracy.crb import crb
from optloc.accuracy.refine import refine, refinement_start
from optloc.accuracy.stitch import (
    _trilaterate,
    place_by_ranges,
    range_patches,
    stitched_start,
)
from optloc.exceptions import InputError
from optloc.generators import random_network
from optloc.measurements import simulate
from optloc.network import Network


def _net(kind, n=120, seed=3):
    return random_network(n, n_anchors=8, degree=12, sensors=kind, seed=seed, localizable=False)


def _rmse(p, net, nodes=None):
    nodes = net.free if nodes is None else nodes
    e = np.linalg.norm(p[nodes] - net.positions[nodes], axis=1)
    return float(np.sqrt(np.nanmean(e**2)))


# ------------------------------------------------------------------ noise-free
@pytest.mark.parametrize("kind", ["distance", "ratio"])
def test_noise_free_stitched_start_is_exact(kind):
    net = _net(kind)
    p = stitched_start(simulate(net, seed=0))
    ok = np.isfinite(p).all(axis=1)
    assert ok[net.free].mean() >= 0.95
    assert np.abs(p[ok] - net.positions[ok]).max() <= 1e-7 * np.abs(net.positions).max()


def test_patches_are_rigid_copies_of_the_truth():
    net = _net("distance", n=60)
    patches = range_patches(simulate(net, seed=0))
    assert len(patches) > 0
    for k in range(len(patches)):
        nodes, x = patches.members(k)
        t = net.positions[nodes] - net.positions[nodes].mean(axis=0)
        # the pairwise distances of a patch are the true ones (a rigid motion, perhaps a reflection)
        dx = np.linalg.norm(x[:, None] - x[None], axis=2)
        dt = np.linalg.norm(t[:, None] - t[None], axis=2)
        assert np.abs(dx - dt).max() < 1e-7 * dt.max()
        assert patches.center[k] in nodes


def test_rigid_motion_of_the_network_moves_the_estimate_with_it():
    # the start itself makes discrete choices (patches kept, alignments) that roundoff can tip; the refined
    # estimate from it is the unique maximum-likelihood one and moves exactly with the network
    net = _net("distance", n=80, seed=5)
    rot = Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).as_matrix()
    shift = np.array([5.0, -20.0, 7.0])
    moved = Network(net.positions @ rot.T + shift, net.edges, anchors=net.anchors, frames=net.frames,
                    sensors=net.sensors)
    m0, m1 = simulate(net, {"distance": 0.02}, seed=1), simulate(moved, {"distance": 0.02}, seed=1)
    assert np.allclose(m0.tables["distance"].value, m1.tables["distance"].value)  # the same records
    p0, p1 = stitched_start(m0), stitched_start(m1)
    assert _rmse(p0, net) < 0.2 and _rmse(p1 @ rot - shift @ rot, net) < 0.2
    s0 = refine(m0, p0, compute_std=False, tolerance=1e-12)
    s1 = refine(m1, p1, compute_std=False, tolerance=1e-12)
    assert np.abs(s1.positions - (s0.positions @ rot.T + shift)).max() < 1e-6


def test_ratio_start_takes_its_scale_from_the_anchors():
    net = _net("ratio", n=80, seed=2)
    scaled = Network(3.0 * net.positions, net.edges, anchors=net.anchors, frames=net.frames, sensors=net.sensors)
    p = stitched_start(simulate(scaled, seed=0))
    ok = np.isfinite(p).all(axis=1)
    assert ok[net.free].mean() > 0.85
    assert np.abs(p[ok] - scaled.positions[ok]).max() < 1e-6 * np.abs(scaled.positions).max()


# ------------------------------------------------------------------ noisy
@pytest.mark.parametrize("kind,sigma", [("distance", 0.05), ("ratio", 0.005), ("distance", 0.005)])
def test_refined_from_the_stitched_start_reaches_the_bound(kind, sigma):
    # the linear start of these networks is tens of units off and the refinement sticks there
    net = _net(kind, n=150, seed=4)
    meas = simulate(net, {kind: sigma}, seed=14)
    start = stitched_start(meas)
    assert np.isfinite(start[net.free]).all(axis=1).mean() > 0.85
    assert _rmse(start, net) < 20 * sigma * (100 if kind == "ratio" else 1)
    sol = refine(meas, start, compute_std=False)
    truth = refine(meas, net.positions, loss="linear", compute_std=False, locate_undetermined=False)
    bound = crb(meas).rmse_determined
    assert sol.status == "optimal" and sol.unlocalizable == []
    # one draw: the maximum-likelihood estimate from the truth is the yardstick (the CRB is its mean)
    assert sol.rmse(net.positions) <= 1.2 * max(truth.rmse(net.positions), bound)
    assert sol.info["chi2"]["p_value"] > 1e-3


def test_a_gross_range_error_does_not_spoil_the_start():
    net = _net("distance", n=150, seed=4)
    meas = simulate(net, {"distance": 0.05}, seed=14)
    t = meas.tables["distance"]
    bad = meas.offsets["distance"] + 17
    meas = meas.with_values([bad], [3.0 * t.value[17]])
    start = stitched_start(meas)
    assert _rmse(start, net) < 1.0
    sol = refine(meas, start, compute_std=False)
    assert [o["record"] for o in sol.info["outliers"]][:1] == [bad]
    assert sol.rmse(net.positions) < 0.2


def test_records_without_sigma_use_a_default():
    net = _net("distance", n=80, seed=1)
    meas = simulate(net, {"distance": 0.05}, seed=3)
    meas.tables["distance"].sigma[:] = np.nan
    p = stitched_start(meas)
    assert np.isfinite(p[net.free]).all(axis=1).mean() > 0.75 and _rmse(p, net) < 1.0


def test_refinement_start_picks_by_coverage_and_fit():
    rp = _net("relative_position", n=60, seed=1)
    assert refinement_start(simulate(rp, seed=0), rp.positions)[1] == "linear"  # no ranges
    dn = _net("distance", n=60, seed=1)
    meas = simulate(dn, {"distance": 0.05}, seed=0)
    soft = dn.positions + 5.0 * np.sin(dn.positions[:, [1, 2, 0]] / 20.0)  # a linear estimate's smooth error
    soft[dn.anchors] = dn.positions[dn.anchors]
    assert refinement_start(meas, soft)[1] == "stitched"
    few = np.full_like(soft, np.nan)
    few[dn.anchors] = dn.positions[dn.anchors]
    assert refinement_start(meas, few)[1] == "stitched"  # it locates nothing: coverage decides


def test_no_range_records_is_refused():
    net = _net("bearing", n=30)
    with pytest.raises(InputError, match="no distance or ratio records"):
        stitched_start(simulate(net, seed=0))


def test_trilaterate_gives_both_mirror_points():
    rng = np.random.default_rng(0)
    c = rng.standard_normal((3, 3))
    x = rng.standard_normal(3) + np.array([0.0, 0.0, 3.0])
    r = np.linalg.norm(x - c, axis=1)
    two = _trilaterate(c, r)
    assert np.allclose(np.linalg.norm(two[:, None] - c[None], axis=2), r[None])
    assert min(np.linalg.norm(two - x, axis=1)) < 1e-9
    assert _trilaterate(np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]), np.ones(3)) is None


# ------------------------------------------------------------------ unlocated nodes in the refinement
@pytest.mark.parametrize("kind,sigma", [("distance", 0.05), ("ratio", 0.005)])
def test_unlocated_low_degree_nodes_are_placed_from_the_fitted_ones(kind, sigma):
    # a start off by a smooth deformation (as a linear or stitched start is) with the low-degree nodes left
    # out: the located ones are fitted first, the others placed from ranges to them, none ends far off
    net = random_network(200, n_anchors=8, degree=12, sensors=kind, seed=3, localizable=False)
    meas = simulate(net, {kind: sigma}, seed=4)
    deg = np.asarray((net.adjacency != 0).sum(axis=1)).ravel()
    start = net.positions + 0.5 * np.sin(net.positions[:, [1, 2, 0]] / 15.0)
    low = net.free[deg[net.free] <= 7]
    start[low] = np.nan
    sol = refine(meas, start, compute_std=False)
    assert sol.info["prefit_iterations"] > 0
    assert set(sol.info["initialized"]) == {net.labels[i] for i in low}
    truth = refine(meas, net.positions, loss="linear", compute_std=False)
    assert (sol.errors(net.positions) > 1).sum() == 0
    assert sol.rmse(net.positions) <= 1.05 * truth.rmse(net.positions)


def test_place_by_ranges_leaves_what_the_ranges_do_not_fix():
    net = _net("distance", n=60, seed=2)
    meas = simulate(net, seed=0)
    p = net.positions.copy()
    p[net.free] = np.nan  # only the anchors: too few ranges to most nodes
    out = place_by_ranges(meas, p)
    ok = np.isfinite(out).all(axis=1)
    assert np.allclose(out[ok], net.positions[ok], atol=1e-6)


def test_refine_repairs_a_node_left_in_a_local_minimum(monkeypatch):
    # from the linear estimate of an angle network (RMSE 24) one node ends 8.7 off with most of its records
    # failing; re-placed from its fitted neighbours it joins the rest
    import optloc
    import optloc.accuracy.refine as refine_module

    net = random_network(200, n_anchors=8, degree=12, sensors="angle", seed=5, localizable=False)
    asm = optloc.build_system(optloc.Problem(net, noise={"angle": 0.01}, seed=6))
    with np.errstate(invalid="ignore", divide="ignore"):
        lin = optloc.solve_closed_form(asm.anchored, partial=True)
        sol = refine(asm.measurements, lin.positions, compute_std=False)
        assert sol.info["repaired"] and (sol.errors(net.positions) > 1).sum() == 0
        monkeypatch.setattr(refine_module, "REPAIR_ROUNDS", 0)
        plain = refine(asm.measurements, lin.positions, compute_std=False)
    assert (plain.errors(net.positions) > 1).sum() == 1 and plain.info["repaired"] == []

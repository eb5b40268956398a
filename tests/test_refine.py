"""Maximum-likelihood refinement: exactness, Monte Carlo against the Cramér-Rao bound, outliers, sigmas, invariance."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

import optloc
from optloc.accuracy.crb import crb
from optloc.accuracy.refine import initial_guesses, refine
from optloc.exceptions import InputError
from optloc.generators import random_network
from optloc.measurements import Measurements, simulate
from optloc.network import Network

NOISE = {"relative_position": 0.05, "distance": 0.05, "bearing": 0.01, "angle": 0.01, "ratio": 0.005}


def _perturbed(net, scale, seed):
    p = net.positions + scale * np.random.default_rng(seed).standard_normal(net.positions.shape)
    p[net.anchors] = net.positions[net.anchors]
    return p


# ------------------------------------------------------------------ noise-free
@pytest.mark.parametrize("kind", ["mixed", "distance", "bearing"])
def test_noise_free_truth_is_a_fixed_point(kind):
    net = random_network(40, sensors=kind, seed=1)
    meas = simulate(net, seed=0)
    sol = refine(meas, net.positions, frames=net.frames)
    assert sol.status == "optimal" and sol.unlocalizable == []
    scale = np.abs(net.positions).max()
    assert np.abs(sol.positions - net.positions).max() <= 1e-9 * scale
    assert sol.info["outliers"] == []


@pytest.mark.parametrize("kind", ["mixed", "relative_position", "angle", "ratio"])
def test_noise_free_converges_back_from_a_perturbed_truth(kind):
    net = random_network(40, sensors=kind, seed=2)
    meas = simulate(net, seed=0)
    sol = refine(meas, _perturbed(net, 1.0, 3))  # frames estimated from the perturbed start
    assert sol.status == "optimal"
    assert sol.rmse(net.positions) < 1e-8 * np.abs(net.positions).max()


@pytest.mark.parametrize("kind", ["distance", "bearing", "mixed"])
def test_unlocated_nodes_are_placed_from_their_neighbours(kind):
    net = random_network(60, sensors=kind, seed=3)
    meas = simulate(net, seed=0)
    start = net.positions.copy()
    missing = np.random.default_rng(0).choice(net.free, 15, replace=False)
    start[missing] = np.nan
    sol = refine(meas, start)
    assert sol.status == "optimal" and sol.unlocalizable == []
    assert sorted(sol.info["initialized"]) == sorted(net.labels[i] for i in missing)
    assert sol.rmse(net.positions) < 1e-8


def test_undetermined_node_stays_nan_and_is_listed():
    # node 0 has two distances only (a circle of solutions); node 5 has four
    pos = [[1.0, 2.0, 0.5], [0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10], [4, 4, 4]]
    edges = [(0, 1), (0, 2), (5, 1), (5, 2), (5, 3), (5, 4)]
    net = Network(pos, edges, anchors=[1, 2, 3, 4], sensors={0: "distance", 5: "distance"}, seed=0)
    meas = simulate(net, {"distance": 0.01}, seed=1)
    start = np.array(pos)
    start[[0, 5]] = np.nan
    sol = refine(meas, start)
    assert sol.status == "partial" and sol.unlocalizable == [0]
    assert np.isnan(sol.positions[0]).all() and np.linalg.norm(sol.positions[5] - pos[5]) < 0.1
    assert np.isnan(sol.info["std"][0]) and np.isfinite(sol.info["std"][1])


def test_initial_guesses_rules():
    net = random_network(30, sensors="bearing", seed=4)
    meas = simulate(net, seed=0)
    p = net.positions.copy()
    target = net.free[:3]
    p[target] = np.nan
    g = initial_guesses(meas, p, net.frames, target)  # rays of located neighbours intersect at the node
    np.testing.assert_allclose(g[target], net.positions[target], atol=1e-8)


# ------------------------------------------------------------------ Monte Carlo against the bound
def test_refined_rmse_is_within_1_2_of_the_crb_from_the_closed_form_start():
    """30 draws of the noise on one mixed network, refined from the closed form's estimate.

    Per draw, ``e_k`` = mean squared error over the free nodes; the bound on
    ``E[e_k]`` is ``crb.rmse^2``.  The test: ``mean(e) <= 1.2^2 crb^2 + 2 se``
    with ``se = std(e) / sqrt(draws)`` (about 6 % of the mean here; measured: refined RMSE 1.008x the
    bound 0.0497, closed form 0.59), and the
    refined error is not below the bound by more than the noise allows.
    """
    net = random_network(30, sensors="mixed", seed=11)
    draws = 30
    e_lin, e_ref = np.empty(draws), np.empty(draws)
    bound = None
    for k in range(draws):
        asm = optloc.build_system(optloc.Problem(net, noise=NOISE, seed=100 + k))
        lin = optloc.solve_closed_form(asm.anchored, partial=True)
        sol = refine(asm.measurements, lin.positions, compute_std=False)
        assert sol.status == "optimal"
        if bound is None:
            bound = crb(asm.measurements).rmse
        e_lin[k] = np.nanmean(lin.errors(net.positions) ** 2)
        e_ref[k] = np.mean(sol.errors(net.positions) ** 2)
    se = e_ref.std(ddof=1) / np.sqrt(draws)
    assert e_ref.mean() <= 1.2**2 * bound**2 + 2 * se, (np.sqrt(e_ref.mean()), bound, se)
    assert e_ref.mean() >= 0.8 * bound**2 - 2 * se, (np.sqrt(e_ref.mean()), bound, se)
    assert e_lin.mean() > e_ref.mean()


# ------------------------------------------------------------------ outliers
def test_one_gross_outlier_is_named_and_barely_moves_the_estimate():
    net = random_network(30, sensors="mixed", seed=5)
    meas = simulate(net, NOISE, seed=6)
    assert 300 < meas.n_records
    start = _perturbed(net, 0.3, 7)
    clean = refine(meas, start)
    ids = meas.record_ids("distance")
    bad = int(ids[len(ids) // 2])
    value = float(meas.records_of([bad])[0]["value"])
    dirty = refine(meas.with_values([bad], [3 * value]), start)
    named = [o["record"] for o in dirty.info["outliers"]]
    assert named[:1] == [bad]
    assert dirty.info["outliers"][0]["kind"] == "distance"
    assert dirty.rmse(net.positions) < 2 * clean.rmse(net.positions)
    assert clean.info["outliers"] == [] and clean.info["chi2"]["p_value"] > 1e-3
    assert dirty.info["chi2"]["p_value"] < 1e-6
    # without a robust loss the record is still named (least squares spreads it over its neighbours)
    plain = refine(meas.with_values([bad], [3 * value]), start, loss="linear")
    assert bad in [o["record"] for o in plain.info["outliers"]]


def test_outlier_report_uses_file_record_positions_and_labels():
    net = Network([[0.0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10], [3, 3, 3]],
                  [("x", "a"), ("x", "b"), ("x", "c"), ("x", "d")], anchors=list("abcd"), sensors={"x": "distance"},
                  labels=["a", "b", "c", "d", "x"], seed=0)
    recs = simulate(net, {"distance": 0.01}, seed=0).to_records()
    extra = Network([[0.0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10], [3, 3, 3], [1, 9, 1]],
                    [(u, v) for u in "xy" for v in "abcd"], anchors=list("abcd"),
                    sensors={"x": "distance", "y": "distance"}, labels=["a", "b", "c", "d", "x", "y"], seed=0)
    recs2 = simulate(extra, {"distance": 0.01}, seed=1).to_records()[4:]
    allrecs = recs2 + recs  # the file lists y's records first
    allrecs[5]["value"] *= 3
    meas = Measurements.from_records(extra, allrecs)
    sol = refine(meas, extra.positions)
    out = sol.info["outliers"][0]
    assert out["source_index"] == 5 and out["at"] == "x" and out["to"] == [allrecs[5]["to"]]


# ------------------------------------------------------------------ sigmas
def _tiny():
    pos = [[0.0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10], [3.0, 4.0, 2.0], [6.0, 3.0, 5.0]]
    edges = [(4, 0), (4, 1), (4, 2), (4, 3), (5, 1), (5, 2), (5, 3), (4, 5), (5, 0)]
    return Network(pos, edges, anchors=[0, 1, 2, 3], sensors={4: "distance", 5: "bearing"}, seed=3)


def _reference(meas, s_dist, s_bear):
    """Hand-built weighted least squares: x = (p4, p5, w5) with Q5 = Q5_true exp(w5), scipy's trf."""
    net = meas.network
    td, tb = meas.tables["distance"], meas.tables["bearing"]
    q5 = net.frames[5]

    def res(x):
        p = net.positions.copy()
        p[4], p[5] = x[:3], x[3:6]
        q = q5 @ Rotation.from_rotvec(x[6:]).as_matrix()
        d = np.linalg.norm(p[td.to] - p[td.at], axis=1)
        e = (p[tb.to] - p[tb.at]) @ q  # rows: Q^T e
        b = e / np.linalg.norm(e, axis=1, keepdims=True)
        return np.concatenate([(d - td.value) / s_dist, (np.sqrt(2) / s_bear) * (b - tb.value).ravel()])

    x0 = np.concatenate([net.positions[4], net.positions[5], np.zeros(3)])
    return least_squares(res, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15).x


def test_changing_one_kinds_sigma_changes_the_estimate_as_weighted_least_squares_predicts():
    net = _tiny()
    meas = simulate(net, {"distance": 0.05, "bearing": 0.02}, seed=4)
    est = {}
    for s_dist in (0.05, 0.5):
        meas.tables["distance"].sigma[:] = s_dist
        sol = refine(meas, net.positions, loss="linear", tolerance=1e-12)
        ref = _reference(meas, s_dist, 0.02)
        np.testing.assert_allclose(sol.positions[4], ref[:3], atol=1e-8)
        np.testing.assert_allclose(sol.positions[5], ref[3:6], atol=1e-8)
        est[s_dist] = sol.positions[[4, 5]]
    assert np.abs(est[0.05] - est[0.5]).max() > 1e-4  # the weights matter


def test_missing_and_zero_sigmas():
    net = random_network(20, sensors="distance", seed=8)
    recs = simulate(net, {"distance": 0.05}, seed=1).to_records()
    for r in recs:
        r.pop("sigma")
    meas = Measurements.from_records(net, recs)
    sol = refine(meas, _perturbed(net, 0.2, 0))
    assert set(sol.info["sigma_defaults"]) == {"distance"} and sol.status == "optimal"
    sol2 = refine(meas, _perturbed(net, 0.2, 0), sigma={"distance": 0.05})
    assert sol2.info["sigma_defaults"] == {"distance": 0.05}
    # exact records: a large finite weight; the fit honours them
    meas = simulate(net, {"distance": 0.05}, seed=1)
    t = meas.tables["distance"]
    exact = simulate(net).tables["distance"].value
    t.sigma[:10], t.value[:10] = 0.0, exact[:10]
    sol = refine(meas, _perturbed(net, 0.2, 0))
    p = sol.positions
    d = np.linalg.norm(p[t.to[:10]] - p[t.at[:10]], axis=1)
    np.testing.assert_allclose(d, exact[:10], atol=1e-5)
    assert np.isfinite(sol.info["std"]).all()


# ------------------------------------------------------------------ invariance
def test_refined_estimate_is_invariant_under_a_rigid_motion_of_the_whole_problem():
    net = random_network(30, sensors="mixed", seed=9)
    meas = simulate(net, NOISE, seed=2)
    rot = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
    shift = np.array([100.0, -40.0, 7.0])
    moved_net = Network(net.positions @ rot.T + shift, net.edges, anchors=net.anchors, sensors=net.sensors,
                        frames=np.einsum("ij,njk->nik", rot, net.frames), seed=0)
    moved = Measurements.from_records(moved_net, meas.to_records())  # local-frame values are unchanged
    start = _perturbed(net, 0.5, 1)
    a = refine(meas, start)
    b = refine(moved, start @ rot.T + shift)
    np.testing.assert_allclose(a.positions @ rot.T + shift, b.positions, atol=1e-7)
    np.testing.assert_allclose(a.info["std"], b.info["std"], rtol=1e-6)


# ------------------------------------------------------------------ options
def test_scipy_engine_agrees_with_lm():
    net = random_network(25, sensors="mixed", seed=10)
    meas = simulate(net, NOISE, seed=3)
    start = _perturbed(net, 0.3, 2)
    a = refine(meas, start, loss="linear")
    b = refine(meas, start, loss="linear", engine="scipy")
    np.testing.assert_allclose(a.positions, b.positions, atol=1e-4)  # 0.2 % of sigma
    assert a.info["engine"] == "lm" and b.info["engine"] == "scipy"


@pytest.mark.parametrize("kind", ["mixed", "distance"])
def test_cg_steps_with_a_lagged_preconditioner_reach_the_factored_optimum(kind, monkeypatch):
    # Large systems take CG steps preconditioned by a lagged factor of the frames-fixed block; forced
    # here on a small one, the fit must end where factoring every step ends, with fewer factorizations.
    import optloc.accuracy.refine as refine_module

    net = random_network(60, sensors=kind, seed=4)
    meas = simulate(net, NOISE, seed=5)
    start = _perturbed(net, 0.5, 6)
    direct = refine(meas, start, loss="linear", compute_std=False)
    monkeypatch.setattr(refine_module, "ITERATIVE_MIN", 0)
    cg = refine(meas, start, loss="linear", compute_std=False)
    assert direct.status == cg.status == "optimal"
    assert direct.info["cg_iterations"] == 0 and direct.info["factorizations"] == direct.iterations
    assert cg.info["cg_iterations"] > 0 and cg.info["factorizations"] < cg.iterations
    np.testing.assert_allclose(cg.positions, direct.positions, atol=1e-6 * NOISE["distance"])
    assert cg.info["cost"] == pytest.approx(direct.info["cost"], rel=1e-9)


def test_bad_options_and_budget():
    net = random_network(20, sensors="distance", seed=0)
    meas = simulate(net, {"distance": 0.05}, seed=1)
    with pytest.raises(InputError, match="loss"):
        refine(meas, net.positions, loss="l1")
    with pytest.raises(InputError, match="engine"):
        refine(meas, net.positions, engine="ceres")
    with pytest.raises(InputError, match="initial_positions"):
        refine(meas, net.positions[:3])
    sol = refine(meas, _perturbed(net, 2.0, 0), max_iterations=1)
    assert sol.status == "max_iterations" and sol.iterations == 1
    for key in ("chi2", "outliers", "std", "covariance", "normalized_residuals", "cost", "timings"):
        assert key in sol.info


def test_callback_sees_every_accepted_step_of_the_joint_fit():
    net = random_network(30, sensors="mixed", seed=6)
    meas = simulate(net, NOISE, seed=7)
    seen = []
    sol = refine(meas, _perturbed(net, 0.5, 8), callback=lambda it, p, step: seen.append((it, p.shape, step)))
    assert sol.status == "optimal" and seen
    assert [s[1] for s in seen] == [(net.n, 3)] * len(seen)
    assert len(seen) <= sol.iterations and seen[-1][2] < 1e-4 < seen[0][2]  # from large steps to the converged one
    assert all(a[0] < b[0] for a, b in zip(seen, seen[1:]))  # increasing iteration numbers

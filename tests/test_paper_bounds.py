"""The papers' noise results checked on random perturbations (optloc.accuracy.paper_bounds).

fang2020-mixed-measurements Lemma 3, (58), (59); chen2022-angle-tetrahedra Remark 3.
Lemma 3 holds; (58)-(59) as printed fail (the counterexamples below); the
corrected (58')-(59') and (C0) hold on every draw; Remark 3 fails at the
boundary of its condition, and its remark about the gain k_c is wrong for the limit.
"""

import numpy as np
import pytest

from optloc.accuracy.paper_bounds import (
    exact_flow,
    fermat_weber,
    fermat_weber_cvxpy,
    lemma3_condition,
    paper_measurements,
    perturb_constraints,
    perturbation_terms,
    remark3_boundary_counterexample,
    remark3_condition,
    soft_mode_perturbation,
)
from optloc.constraints.tetrahedral import tetrahedral_constraints
from optloc.exceptions import InputError
from optloc.generators import random_network
from optloc.io import Problem
from optloc.measurements import simulate
from optloc.network import Network
from optloc.pipeline import build_system
from optloc.system import ConstraintSystem

ALL_KINDS = ["relative_position", "distance", "bearing", "angle", "ratio", "z_angle", "ray_plane_angle", "gravity"]
SLACK = 1 + 1e-9  # relative round-off allowance on "bound >= bound" comparisons


def below(error, bound, t):
    """``error <= bound`` up to the round-off of the closed-form solve (about kappa * eps * |p|)."""
    atol = 1e-14 * (t.lam_max / t.lam_min) * np.linalg.norm(np.concatenate([t.p_f, t.p_a]))
    return error <= bound * SLACK + atol


def network_terms(net, sigma, seed):
    exact, noisy = paper_measurements(net, {k: sigma for k in ALL_KINDS}, seed)
    ex = build_system(Problem(net, measurements=exact)).anchored
    no = build_system(Problem(net, measurements=noisy)).anchored
    return perturbation_terms(ex, no, net.positions)


def chain_network(length, seed):
    """chen2022 Theorem 3 chains: n_a = 2, tetrahedra on consecutive nodes, the newest node knows Z."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-5, 5, (length, 3))
    tets = [[i + 3, i, i + 1, i + 2] for i in range(length - 3)]
    return Network(p, [], anchors=[0, 1], sensors=[None, None] + ["angle"] * (length - 2),
                   knows_z=[False] * 3 + [True] * (length - 3), tetrahedra=tets, seed=rng)


def chain_terms(length, net_seed, sigma, seed):
    net = chain_network(length, net_seed)
    noise = {"angle": sigma, "z_angle": sigma, "ray_plane_angle": sigma}
    ex = ConstraintSystem([tetrahedral_constraints(simulate(net))], net.n).anchored(net.anchors)
    no = ConstraintSystem([tetrahedral_constraints(simulate(net, noise, seed=seed))], net.n).anchored(net.anchors)
    return perturbation_terms(ex, no, net.positions)


def assert_corrected_hold(t):
    """Every corrected bound is above the error, and the chain (C0) <= (58') line 1 <= line 2 holds."""
    u, p_o = t.corrected_59()
    c0 = t.corrected_c0()
    for origin in (p_o, t.p_f.mean(0), t.p_a[0], np.zeros(3)):
        l1, l2 = t.corrected_58(origin, line=1), t.corrected_58(origin, line=2)
        assert c0 <= l1 * SLACK and l1 <= l2 * SLACK
        assert below(t.error, t.a_posteriori_58(origin, line=1), t)
        assert t.a_posteriori_58(origin, line=1) <= l1 * SLACK
    assert below(t.error, c0, t)
    assert u <= t.corrected_58(t.p_f.mean(0)) * SLACK  # (59') is the minimum of (58') line 2


# ---------------------------------------------------------------- Fermat-Weber (59)
def test_weiszfeld_matches_cvxpy_on_random_problems():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-10, 10, (12, 25, 3))
    w = rng.uniform(0.0, 3.0, (12, 25))
    batch = fermat_weber(pts, w)
    assert batch.converged and batch.x.shape == (12, 3)
    for b in range(12):
        ref = fermat_weber_cvxpy(pts[b], w[b])
        assert ref.converged
        assert batch.value[b] == pytest.approx(ref.value, rel=1e-9)
        assert batch.value[b] <= ref.value * (1 + 1e-12)  # Weiszfeld is at least as good as the SOCP
        np.testing.assert_allclose(batch.x[b], ref.x, atol=1e-4)  # flat minimum: x is known less well


def test_weiszfeld_stationarity_and_data_point_optimum():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(50, 3))
    w = rng.uniform(0.5, 1.5, 50)
    r = fermat_weber(pts, w, tol=1e-13)
    u = (r.x - pts) / np.linalg.norm(r.x - pts, axis=1)[:, None]
    assert np.linalg.norm((w[:, None] * u).sum(0)) < 1e-8 * w.sum()  # the gradient vanishes
    # a dominant weight: the optimum is that data point, reached exactly (no division by zero)
    w2 = w.copy()
    w2[7] = w.sum()
    r2 = fermat_weber(pts, w2)
    np.testing.assert_array_equal(r2.x, pts[7])
    assert r2.converged and np.isfinite(r2.value)
    with pytest.raises(InputError):
        fermat_weber(pts, -w)


def test_weiszfeld_on_the_papers_weights_matches_cvxpy():
    t = network_terms(random_network(12, degree=8, sensors="relative_position", seed=5), 0.01, 0)
    pts = np.concatenate([t.p_a, t.p_f])
    w = np.r_[np.full(len(t.p_a), t.norm_dM_fa), np.full(len(t.p_f), t.norm_dM_ff)]
    u, p_o = t.printed_59()
    ref = fermat_weber_cvxpy(pts, w)
    assert u * t.printed_denominator == pytest.approx(ref.value, rel=1e-7)
    np.testing.assert_allclose(p_o, ref.x, atol=1e-3)


# ---------------------------------------------------------------- fang2020 Lemma 3 (53): holds
def test_lemma3_holds_on_random_symmetric_perturbations():
    ex = build_system(Problem(random_network(10, degree=8, sensors="distance", seed=2))).anchored
    M = ex.partition.M_ff.toarray()
    lam = np.linalg.eigvalsh(M)[0]
    rng = np.random.default_rng(3)
    for _ in range(300):
        d = rng.normal(size=M.shape)
        d = (d + d.T) * (rng.uniform(0, 1) * lam / np.linalg.norm(d + d.T, 2))
        assert lemma3_condition(M, M + d)
        # Weyl: lambda_min(M_bar) >= lambda_min(M) - ||Delta M|| > 0, so M_bar is nonsingular
        assert np.linalg.eigvalsh(M + d)[0] >= lam - np.linalg.norm(d, 2) - 1e-12 * lam > 0


def test_lemma3_holds_on_measurement_noise():
    n_checked = 0
    for kind, sigma in [("relative_position", 0.01), ("distance", 1e-4), ("ratio", 1e-4)]:
        net = random_network(15, degree=8, sensors=kind, seed=3)
        for seed in range(8):
            t = network_terms(net, sigma, seed)
            if t.lemma3_condition:
                n_checked += 1
                assert t.lam_min_noisy >= t.lam_min - t.norm_dM_ff - 1e-12 * t.lam_max > 0  # M_bar_ff PD
    assert n_checked >= 20


# ---------------------------------------------------------------- fang2020 (58)-(59) as printed: fail
def test_printed_59_fails_ratio_network_counterexample():
    # The paper is wrong: (58) divides by ||I + M_ff^{-1} Delta M_ff|| ||M_ff||, i.e. it uses
    # ||(M_ff (I + M_ff^{-1} Delta M_ff))^{-1}|| <= 1 / (||I + M_ff^{-1} Delta M_ff|| ||M_ff||), but
    # ||A^{-1}|| >= 1/||A|| for every A: the true factor is up to 1 / (lambda_min(M_ff) - ||Delta M_ff||),
    # kappa(M_ff) = 388 times larger here.  A ratio-only network, sigma 1e-4, one noise draw:
    t = network_terms(random_network(15, degree=8, sensors="ratio", seed=3), 1e-4, 2)
    assert t.lemma3_condition  # the hypothesis of the bound holds
    u, _ = t.printed_59()
    assert t.lam_max / t.lam_min == pytest.approx(388, rel=0.01)
    # lambda_min = 0.215 > ||Delta M_ff|| = 0.0047; the printed denominator is 83.7, the corrected one 0.210
    assert t.printed_denominator == pytest.approx(83.67, rel=1e-3)
    assert t.corrected_denominator == pytest.approx(0.2103, rel=1e-3)
    assert t.error == pytest.approx(0.0498, rel=1e-3)
    assert u == pytest.approx(0.0432, rel=1e-3)
    assert t.error > 1.15 * u  # the printed bound u is exceeded by 15 %
    assert t.corrected_c0() == pytest.approx(0.801, rel=1e-3)  # (C0) holds, 16x above the error
    assert t.error <= t.corrected_59()[0]  # (59') holds: 17.2, 345x above the error


def test_printed_59_fails_tetrahedral_chain_counterexample():
    # The same slip on chen2022's tetrahedral angle constraints (L_ff in place of M_ff):
    # a 10-node chain, angle noise 1e-3 rad, lambda_min(L_ff) = 0.0190 > ||Delta L_ff|| = 0.0115,
    # kappa = 340: error 0.156, printed u = 0.069 (2.25x too small); (C0) = 10.5, (59') = 67.
    t = chain_terms(10, 10, 1e-3, 1)
    assert t.lemma3_condition
    u, _ = t.printed_59()
    assert t.error == pytest.approx(0.1558, rel=1e-3)
    assert t.error / u == pytest.approx(2.25, rel=0.01)
    assert_corrected_hold(t)


def test_printed_58_first_line_fails_on_relative_position_noise():
    # (58) first line is claimed for every p_o; at the Fermat-Weber point of (59) it fails
    # on every one of these relative-position noise draws (kappa(M_ff) = 69 only).
    net = random_network(15, degree=8, sensors="relative_position", seed=3)
    ratios = []
    for seed in range(6):
        t = network_terms(net, 0.01, seed)
        assert t.lemma3_condition
        ratios.append(t.error / t.printed_58(t.printed_59()[1], line=1))
        assert_corrected_hold(t)
    assert min(ratios) > 1.0


def test_printed_bounds_fail_often_on_random_perturbations():
    # Seeded random coefficient perturbations (translation invariance kept) on a distance network.
    ex = build_system(Problem(net := random_network(15, degree=8, sensors="distance", seed=3))).anchored
    fails, n = 0, 0
    rng = np.random.default_rng(4)
    for seed in range(40):
        pert = perturb_constraints(ex.system, 10 ** rng.uniform(-6, -2), seed=seed).anchored(ex.anchors)
        t = perturbation_terms(ex, pert, net.positions)
        if not t.lemma3_condition:
            continue
        n += 1
        fails += t.error > t.printed_59()[0]
        assert_corrected_hold(t)
    assert n >= 30 and fails >= 3


def test_printed_bounds_fail_by_large_factors_on_the_soft_mode_and_c0_is_sharp():
    # The worst perturbation to first order: the error along the softest mode of M_ff.
    # Distance network, kappa(M_ff) = 388: the printed (59) is 3.0x too small, the printed (58)
    # first line (at the Fermat-Weber p_o) 10x; the corrected (C0) is attained (ratio -> 1).
    net = random_network(15, degree=8, sensors="distance", seed=3)
    ex = build_system(Problem(net)).anchored
    for size, tol in ((1e-6, 1e-4), (1e-4, 1e-3)):
        t = perturbation_terms(ex, soft_mode_perturbation(ex, net.positions, size).anchored(ex.anchors),
                               net.positions)
        assert t.lemma3_condition
        u, p_o = t.printed_59()
        assert t.error / u == pytest.approx(3.01, rel=0.01)
        assert t.error / t.printed_58(p_o, line=1) == pytest.approx(10.07, rel=0.01)
        assert t.error / t.corrected_c0() == pytest.approx(1.0, abs=tol)
        assert_corrected_hold(t)


# ---------------------------------------------------------------- corrected (58')-(59'): hold
@pytest.mark.parametrize("kind,sigma", [("relative_position", 0.01), ("relative_position", 0.1),
                                        ("distance", 1e-4), ("ratio", 1e-4)])
def test_corrected_bounds_hold_on_measurement_noise(kind, sigma):
    checked = 0
    for net_seed in range(2):
        net = random_network(12, degree=8, sensors=kind, seed=10 + net_seed)
        for seed in range(6):
            t = network_terms(net, sigma, seed)
            if t.lemma3_condition:
                checked += 1
                assert_corrected_hold(t)
            elif np.isfinite(t.lam_min_noisy) and t.lam_min_noisy > 0:
                assert below(t.error, t.a_posteriori_58(t.p_f.mean(0), line=1), t)
    assert checked >= 6


def test_corrected_bounds_hold_on_weight_perturbations():
    net = random_network(10, degree=8, sensors="mixed", seed=6)
    ex = build_system(Problem(net)).anchored
    rng = np.random.default_rng(7)
    checked = 0
    for seed in range(40):
        pert = perturb_constraints(ex.system, 10 ** rng.uniform(-7, -1), seed=seed).anchored(ex.anchors)
        t = perturbation_terms(ex, pert, net.positions)
        if t.lemma3_condition:
            checked += 1
            assert_corrected_hold(t)
        else:
            with pytest.raises(InputError, match="need"):
                t.corrected_c0()
            if t.lam_min_noisy > 1e-10 * t.lam_max:
                assert below(t.error, t.a_posteriori_58(t.p_a[0], line=2), t)
    assert checked >= 10


def test_noise_free_bounds_are_zero_and_estimate_is_the_closed_form():
    net = random_network(10, degree=8, sensors="relative_position", seed=8)
    ex = build_system(Problem(net)).anchored
    t = perturbation_terms(ex, ex, net.positions)
    assert t.norm_dM_ff == 0 and t.printed_59()[0] == 0
    assert t.error < 1e-9 and t.corrected_c0() < 1e-10  # the corrected bounds keep the round-off residual
    t = network_terms(net, 0.01, 0)
    M_ff = t.dM_ff + ex.partition.M_ff.toarray()
    M_fa = t.dM_fa + ex.partition.M_fa.toarray()
    dense = -np.linalg.solve(M_ff, M_fa @ t.p_a.reshape(-1))
    np.testing.assert_allclose(t.estimate_f.reshape(-1), dense, atol=1e-9 * np.abs(dense).max())


def test_translation_leaves_error_and_u_unchanged():
    # fang2020 after (57) and (59): error and u do not depend on the origin (true)
    net = random_network(10, degree=8, sensors="relative_position", seed=9)
    shifted = Network(net.positions + [1e3, -2e3, 5e2], net.edges, anchors=net.anchors, sensors=net.sensors,
                      frames=net.frames)
    a, b = network_terms(net, 0.01, 1), network_terms(shifted, 0.01, 1)
    assert a.error == pytest.approx(b.error, rel=1e-6)
    assert a.corrected_59()[0] == pytest.approx(b.corrected_59()[0], rel=1e-6)
    assert a.corrected_c0() == pytest.approx(b.corrected_c0(), rel=1e-6)


# ---------------------------------------------------------------- chen2022 Remark 3
def test_remark3_boundary_counterexample_is_singular():
    # The paper is wrong at the boundary: Remark 3 asks only ||L_ff - L_hat_ff|| <= lambda_min(L_ff);
    # L_hat_ff = L_ff - lambda_min v v^T is PSD, meets it with equality, and L_hat_ff v = 0.
    # The strict inequality of fang2020 (53) excludes it.
    ex = ConstraintSystem([tetrahedral_constraints(simulate(chain_network(8, 0)))], 8).anchored([0, 1])
    L = ex.partition.M_ff.toarray()
    Lh = remark3_boundary_counterexample(L)
    lam = np.linalg.eigvalsh(L)[0]
    assert remark3_condition(L, Lh)
    assert np.linalg.norm(L - Lh, 2) == pytest.approx(lam, rel=1e-10)
    assert abs(np.linalg.eigvalsh(Lh)[0]) < 1e-10 * np.linalg.norm(L, 2)  # singular
    assert np.linalg.eigvalsh(Lh)[0] > -1e-10 * np.linalg.norm(L, 2)  # and PSD, like every R_hat^T R_hat
    assert not lemma3_condition(L, Lh)


def test_remark3_corrected_distance_bound_on_noisy_angles():
    checked = 0
    for length in (6, 10, 14):
        for seed in range(5):
            t = chain_terms(length, length, 1e-3, seed)
            if t.lemma3_condition:
                checked += 1
                assert_corrected_hold(t)
    assert checked >= 8


def test_remark3_gain_does_not_change_the_limit():
    # Remark 3 says a larger k_c in (34) "may" enlarge ||p_hat_f - p_f|| under noise; the limit
    # -(k_c L_hat_ff)^{-1} k_c L_hat_fa p_a does not depend on k_c (k_c only rescales time).
    net = chain_network(8, 1)
    noise = {"angle": 1e-2, "z_angle": 1e-2, "ray_plane_angle": 1e-2}
    part = ConstraintSystem([tetrahedral_constraints(simulate(net, noise, seed=0))], 8).anchored([0, 1]).partition
    L, La = part.M_ff.toarray(), part.M_fa.toarray()
    pa, pf = net.positions[[0, 1]].reshape(-1), net.positions[2:].reshape(-1)
    lam = np.linalg.eigvalsh(L)[0]
    start = np.zeros_like(pf)
    ends = [exact_flow(L, La, pa, start, [60 / (k * lam)], k_c=k)[-1] for k in (1.0, 10.0, 100.0)]
    errs = [np.linalg.norm(e - pf) for e in ends]
    assert errs[0] > 0
    np.testing.assert_allclose(errs, errs[0], rtol=1e-8)
    # and at equal times the larger gain is never farther from the limit
    star = -np.linalg.solve(L, La @ pa)
    ts = np.linspace(0, 5 / lam, 7)
    d1 = np.linalg.norm(exact_flow(L, La, pa, start, ts, 1.0) - star, axis=1)
    d10 = np.linalg.norm(exact_flow(L, La, pa, start, ts, 10.0) - star, axis=1)
    assert (d10 <= d1 + 1e-9).all()

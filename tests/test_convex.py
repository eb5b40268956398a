"""CVXPY formulation: agreement with the closed form, robust losses, user constraints, errors."""

import numpy as np
import pytest
import scipy.linalg as la
import scipy.sparse as sp
from numpy.testing import assert_allclose

from optloc import (
    AnchoredSystem,
    ConstraintSystem,
    InputError,
    NotLocalizableError,
    SolverError,
    build_system,
    displacement_constraints,
    load_problem,
    random_network,
    simulate,
    solve_closed_form,
)
from optloc.exceptions import ConvergenceError
from optloc.generators import corrupt_constraints
from optloc.solvers.convex import SOLVERS, formulate, solve_cvxpy

from .conftest import PROBLEMS

NOISE = {"relative_position": 0.01, "distance": 0.01, "bearing": 1e-4, "angle": 1e-4, "ratio": 1e-4}
AGREE = 1e-6  # relative agreement with the closed form (max abs difference / max |position|)


def _bundled():
    for path in sorted(PROBLEMS.glob("*.json")):
        problem = load_problem(path)
        system = build_system(problem).system
        yield pytest.param(system, problem.network, id=path.stem)


def _random(seed, n=40, noise=None):
    net = random_network(n, n_anchors=6, degree=14, seed=seed)
    meas = simulate(net, noise, seed=seed)
    return ConstraintSystem(displacement_constraints(meas).batches, net.n, labels=net.labels), net


CASES = list(_bundled()) + [pytest.param(*_random(s), id=f"random{s}") for s in (0, 1)] \
    + [pytest.param(*_random(7, noise=NOISE), id="random7-noisy")]


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize(("system", "net"), CASES)
def test_agrees_with_closed_form(system, net, solver):
    a, pa = net.anchors, net.positions[net.anchors]
    try:
        ref = solve_closed_form(system.anchored(a, pa))
    except NotLocalizableError as exc:
        with pytest.raises(NotLocalizableError) as got:
            formulate(system.anchored(a, pa))
        assert got.value.nodes == exc.nodes
        return
    sol = solve_cvxpy(system.anchored(a, pa), solver=solver)
    assert sol.method == f"cvxpy:{solver}" and sol.status == "optimal"
    scale = np.abs(ref.positions).max()
    assert np.abs(sol.positions - ref.positions).max() <= AGREE * scale
    assert sol.residual_norm == pytest.approx(ref.residual_norm, rel=1e-3, abs=AGREE * scale)
    assert sol.info["formulation_time"] > 0 and sol.solve_time > 0


def test_both_forms_have_the_same_objective():
    system, net = _random(3, noise=NOISE)
    f = formulate(system.anchored(net.anchors, net.positions[net.anchors]))
    quad, resid = f.problem_for("clarabel"), f.problem_for("osqp")
    assert quad is f.problem and quad is not resid
    s1, s2 = f.solve("clarabel"), f.solve("osqp")
    assert s1.info["form"] == "quad" and s2.info["form"] == "residual"
    assert s1.info["objective"] == pytest.approx(s2.info["objective"], rel=1e-6)
    assert s1.info["objective"] == pytest.approx(s1.residual_norm**2, rel=1e-6)


# ---------------------------------------------------------------- robust losses
@pytest.mark.parametrize("seed", [0, 1])
def test_robust_losses_resist_gross_errors(seed):
    net = random_network(60, n_anchors=6, degree=14, seed=seed)
    clean = ConstraintSystem(displacement_constraints(simulate(net, NOISE, seed=seed)).batches, net.n)
    bad = corrupt_constraints(clean, 0.05, seed=seed)
    a, pa, truth = net.anchors, net.positions[net.anchors], net.positions
    rmse = {"clean LS": solve_closed_form(clean.anchored(a, pa)).rmse(truth),
            "corrupted LS": solve_cvxpy(bad.anchored(a, pa)).rmse(truth),
            # threshold from the noise level: residual noise is about 0.01 here
            "corrupted Huber": solve_cvxpy(bad.anchored(a, pa), loss="huber", huber_threshold=0.05).rmse(truth),
            "corrupted L1": solve_cvxpy(bad.anchored(a, pa), loss="l1").rmse(truth)}
    # figures of benchmarks/RESULTS.md ("CVXPY formulation", robust losses)
    assert rmse["corrupted LS"] > 100 * rmse["clean LS"]
    assert rmse["corrupted Huber"] < 0.05 * rmse["corrupted LS"]
    assert rmse["corrupted L1"] < 0.01 * rmse["corrupted LS"]
    assert rmse["corrupted L1"] < 3 * rmse["clean LS"]


def test_huber_with_a_large_threshold_is_least_squares():
    system, net = _random(4, noise=NOISE)
    a, pa = net.anchors, net.positions[net.anchors]
    ls = solve_closed_form(system.anchored(a, pa))
    big = float(np.abs(system.R @ ls.positions.reshape(-1)).max()) * 2  # every residual inside the quadratic part
    hub = solve_cvxpy(system.anchored(a, pa), loss="huber", huber_threshold=big)
    assert np.abs(hub.positions - ls.positions).max() <= 1e-6 * np.abs(ls.positions).max()
    small = solve_cvxpy(system.anchored(a, pa), loss="huber", huber_threshold=1e-4)
    assert np.abs(small.positions - ls.positions).max() > 1e-4  # the loss matters when it bites


def test_auto_huber_threshold_is_a_robust_residual_scale():
    system, net = _random(4, noise=NOISE)
    f = formulate(system.anchored(net.anchors, net.positions[net.anchors]), loss="huber")
    r = np.abs(system.R @ f.reference.positions.reshape(-1))
    assert f.huber_threshold == pytest.approx(1.345 * 1.4826 * np.median(r))
    exact, net0 = _random(0)
    assert formulate(exact.anchored(net0.anchors, net0.positions[net0.anchors]), loss="huber").huber_threshold == 1.0


# ---------------------------------------------------------------- user constraints
@pytest.fixture(scope="module")
def exact():
    system, net = _random(0)
    return system, net, net.anchors, net.positions[net.anchors]


def test_box_cutting_the_truth_puts_the_node_on_the_face(exact):
    system, net, a, pa = exact
    i = int(net.free[0])
    upper = np.full((net.n, 3), np.inf)
    cut = net.positions[i, 0] - 5.0
    upper[i, 0] = cut
    free_of_box = net.free[net.free != i]
    for solver in SOLVERS:
        sol = solve_cvxpy(system.anchored(a, pa), solver=solver, bounds=(-np.inf, upper))
        assert sol.positions[i, 0] == pytest.approx(cut, abs=1e-6)
        assert sol.positions[i, 0] <= cut + 1e-7
        assert sol.residual_norm > 1e-3  # the truth is cut off, so the fit is no longer exact
        assert np.abs(sol.positions[free_of_box] - net.positions[free_of_box]).max() > 1e-3  # neighbours follow
    # a box containing the truth changes nothing
    inside = solve_cvxpy(system.anchored(a, pa), bounds=(net.positions.min(0) - 1, net.positions.max(0) + 1))
    assert_allclose(inside.positions, net.positions, atol=1e-6 * 100)


def test_known_altitude_is_met_exactly(exact):
    system, net, a, pa = exact
    i, h = int(net.free[3]), 42.0
    for solver in SOLVERS:
        f = formulate(system.anchored(a, pa), known={i: (None, None, h)})
        sol = f.solve(solver)
        assert sol.positions[i, 2] == pytest.approx(h, abs=1e-7)
        assert abs(sol.positions[i, 2] - net.positions[i, 2]) > 1.0  # it did move
    known = np.full((net.n, 3), np.nan)
    known[i, 2] = net.positions[i, 2]
    sol = solve_cvxpy(system.anchored(a, pa), known=known)  # a true altitude leaves the exact answer
    assert_allclose(sol.positions, net.positions, atol=1e-6 * 100)


def test_plane_holds_every_listed_node(exact):
    system, net, a, pa = exact
    nodes, normal = net.free[:3], np.array([0.0, 0.6, 0.8])
    sol = solve_cvxpy(system.anchored(a, pa), planes=[(nodes, normal, 30.0)])
    assert_allclose(sol.positions[nodes] @ normal, 30.0, atol=1e-7)


@pytest.mark.parametrize("solver", ["clarabel", "scs"])
def test_range_limit_is_active(exact, solver):
    system, net, a, pa = exact
    i, j = int(net.free[1]), int(net.free[2])
    d = np.linalg.norm(net.positions[i] - net.positions[j])
    sol = solve_cvxpy(system.anchored(a, pa), solver=solver, range_limits=[(i, j, 0.5 * d)])
    assert np.linalg.norm(sol.positions[i] - sol.positions[j]) == pytest.approx(0.5 * d, rel=1e-6)
    loose = solve_cvxpy(system.anchored(a, pa), solver=solver, range_limits=[(i, j, 2 * d)])
    assert_allclose(loose.positions, net.positions, atol=1e-6 * 100)


def test_constraint_hook_and_add_constraints(exact):
    system, net, a, pa = exact
    i = int(net.free[5])
    f = formulate(system.anchored(a, pa), constraints=lambda p: [p[i, 1] >= net.positions[i, 1] + 3])
    assert f.solve().positions[i, 1] == pytest.approx(net.positions[i, 1] + 3, abs=1e-6)
    f.add_constraints(f.positions[i, 0] <= net.positions[i, 0] - 2)
    sol = f.solve("osqp")
    assert sol.positions[i, 0] == pytest.approx(net.positions[i, 0] - 2, abs=1e-6)
    assert sol.positions[i, 1] == pytest.approx(net.positions[i, 1] + 3, abs=1e-6)
    with pytest.raises(TypeError, match="cvxpy constraints"):
        f.add_constraints("x <= 1")


def test_warm_start_gives_the_same_answer():
    system, net = _random(5, noise=NOISE)
    f = formulate(system.anchored(net.anchors, net.positions[net.anchors]))
    for solver in ("osqp", "scs", "clarabel"):
        first = f.solve(solver)
        again = f.solve(solver, warm_start=True)
        assert np.abs(again.positions - first.positions).max() <= 1e-6 * np.abs(first.positions).max()


def test_soft_anchors_approach_hard_anchors():
    system, net = _random(10, noise=NOISE)
    a, pa = net.anchors, net.positions[net.anchors]
    hard = solve_cvxpy(system.anchored(a, pa))
    gaps = []
    for sigma in (1.0, 1e-2, 1e-4):
        f = formulate(system.anchored(a, pa), soft_anchors=sigma)
        assert f.soft_anchors.size == a.sum() and f.hard_anchors.size == 0
        gaps.append(np.abs(f.solve().positions - hard.positions).max())
    assert gaps[0] > 10 * gaps[1] > 100 * gaps[2]  # the gap shrinks like sigma^2
    assert gaps[2] < 1e-6 * np.abs(hard.positions).max()
    # one anchor soft (dict form), the rest hard
    anc = np.flatnonzero(a)
    f = formulate(system.anchored(a, pa), soft_anchors={int(anc[0]): 0.5})
    assert f.soft_anchors.tolist() == [anc[0]] and f.hard_anchors.size == anc.size - 1
    sol = f.solve()
    assert_allclose(sol.positions[anc[1:]], net.positions[anc[1:]], atol=0)
    assert np.abs(sol.positions[anc[0]] - net.positions[anc[0]]).max() > 0


# ---------------------------------------------------------------- weights (wu section 3.4)
def _weighted_ls(system, net, w):
    """Hand-built WLS: argmin ||W^(1/2) (R_f x + R_a a)|| by dense least squares (small system)."""
    from optloc.solvers._convex_options import row_constraint_index

    free, anc = net.free, np.flatnonzero(net.anchors)
    fc = (3 * free[:, None] + np.arange(3)).ravel()
    ac = (3 * anc[:, None] + np.arange(3)).ravel()
    r = (sp.diags(np.sqrt(w[row_constraint_index(system)])) @ system.R).toarray()
    x = la.lstsq(r[:, fc], -r[:, ac] @ net.positions[anc].ravel())[0]
    return x.reshape(-1, 3)


def test_weights_give_weighted_least_squares():
    system, net = _random(8, noise=NOISE)
    a, pa = net.anchors, net.positions[net.anchors]
    sigma = np.random.default_rng(8).uniform(0.1, 3.0, system.n_constraints)
    want = _weighted_ls(system, net, 1 / sigma**2)
    for solver in SOLVERS:
        got = solve_cvxpy(system.anchored(a, pa), solver=solver, weights=1 / sigma**2).positions[net.free]
        assert np.abs(got - want).max() <= 1e-6 * np.abs(want).max()
    unweighted = solve_closed_form(system.anchored(a, pa)).positions[net.free]
    assert np.abs(unweighted - want).max() > 1e-4  # weights do change the answer


def test_wu_section_3_4_whitening_exponent_slip():
    """wu-gravity section 3.4 prints H_hat = Sigma^(1/2) H for the distributed WLS.

    Its own estimate is Phi = H^T Sigma^-1 H, theta = -H^T Sigma^-1 B p_a,
    i.e. whitening by Sigma^(-1/2).  With the printed exponent the iteration
    converges to the Sigma-weighted (not Sigma^-1-weighted) estimate: a
    different point.  weights = 1 / sigma^2 reproduces Phi^-1 theta.
    """
    system, net = _random(9, noise=NOISE)
    a, pa = net.anchors, net.positions[net.anchors]
    sigma2 = np.random.default_rng(9).uniform(0.05, 5.0, system.n_constraints)
    from optloc.solvers._convex_options import row_constraint_index

    s_rows = sigma2[row_constraint_index(system)]
    free, anc = net.free, np.flatnonzero(net.anchors)
    r = system.R.toarray()
    h = r[:, (3 * free[:, None] + np.arange(3)).ravel()]
    b = r[:, (3 * anc[:, None] + np.arange(3)).ravel()]
    phi = h.T @ (h / s_rows[:, None])
    theta = -h.T @ ((b @ net.positions[anc].ravel()) / s_rows)
    paper_estimate = la.solve(phi, theta).reshape(-1, 3)
    ours = solve_cvxpy(system.anchored(a, pa), weights=1 / sigma2).positions[free]
    assert np.abs(ours - paper_estimate).max() <= 1e-6 * np.abs(paper_estimate).max()
    printed = solve_cvxpy(system.anchored(a, pa), weights=sigma2).positions[free]  # Sigma^(1/2) whitening
    assert np.abs(printed - paper_estimate).max() > 1e-3


# ---------------------------------------------------------------- localizability
def test_not_localizable_is_reported_not_solved():
    system, net = _random(0)
    grown = ConstraintSystem(system.batches, net.n + 1, labels=[*net.labels, "lonely"])
    anchors = np.r_[net.anchors, False]
    pa = net.positions[net.anchors]
    with pytest.raises(NotLocalizableError, match="lonely") as exc:
        formulate(grown.anchored(anchors, pa))
    assert exc.value.nodes == ["lonely"]
    # pinned by known coordinates: solvable on request
    f = formulate(grown.anchored(anchors, pa), known={net.n: (1.0, 2.0, 3.0)}, check_localizable=False)
    sol = f.solve()
    assert_allclose(sol.positions[net.n], [1.0, 2.0, 3.0], atol=1e-7)
    assert_allclose(sol.positions[:net.n], net.positions, atol=1e-6 * 100)
    with pytest.raises(InputError, match="huber_threshold"):
        formulate(grown.anchored(anchors, pa), loss="huber", check_localizable=False)


# ---------------------------------------------------------------- errors
def test_errors(exact):
    system, net, a, pa = exact
    with pytest.raises(InputError, match=r"solver: expected one of \['clarabel', 'osqp', 'scs'\], got 'gurobi'"):
        solve_cvxpy(system.anchored(a, pa), solver="gurobi")
    with pytest.raises(InputError, match=r"loss: expected one of \['huber', 'l1', 'squares'\]"):
        formulate(system.anchored(a, pa), loss="cauchy")
    i, j = int(net.free[0]), int(net.free[1])
    with pytest.raises(InputError, match=r"osqp.*only quadratic programs.*\['clarabel', 'scs'\]"):
        solve_cvxpy(system.anchored(a, pa), solver="osqp", range_limits=[(i, j, 5.0)])
    with pytest.raises(InputError, match="solver option 'eps_abs': expected a finite number, got nan"):
        solve_cvxpy(system.anchored(a, pa), solver="osqp", solver_options={"eps_abs": float("nan")})
    with pytest.raises(InputError, match=r"anchor_positions: expected 6 rows"):
        formulate(system.anchored(a, pa[:3]))
    with pytest.raises(InputError, match=r"anchor_positions: expected shape \(\*, 3\)"):
        formulate(system.anchored(a, pa[:, :2]))
    with pytest.raises(InputError, match=f"weights: expected one weight per constraint \\({system.n_constraints}\\)"):
        formulate(system.anchored(a, pa), weights=np.ones(3))
    with pytest.raises(InputError, match="weights: expected finite positive values, got 0.0 for constraint 2"):
        formulate(system.anchored(a, pa), weights=np.r_[1.0, 1.0, 0.0, np.ones(system.n_constraints - 3)])
    with pytest.raises(InputError, match=r"bounds lower: expected a scalar, shape \(3,\) or"):
        formulate(system.anchored(a, pa), bounds=(np.zeros(2), np.inf))
    with pytest.raises(InputError, match="bounds: lower > upper at node 0, coordinate y"):
        formulate(system.anchored(a, pa), bounds=([0, 5, 0], [1, 1, 1]))
    with pytest.raises(InputError, match=r"range_limits\[0\]: expected two distinct nodes and r > 0"):
        formulate(system.anchored(a, pa), range_limits=[(i, i, 1.0)])
    with pytest.raises(InputError, match="soft_anchors: node 7 is not an anchor"):
        formulate(system.anchored(a, pa), soft_anchors={7: 1.0} if not a[7] else {int(net.free[0]): 1.0})
    with pytest.raises(InputError, match="huber_threshold: expected a finite number > 0"):
        formulate(system.anchored(a, pa), loss="huber", huber_threshold=-1.0)
    with pytest.raises(InputError, match="known: expected node indices"):
        formulate(system.anchored(a, pa), known={net.n + 5: (1, 2, 3)})
    with pytest.raises(TypeError, match="anchored: expected an AnchoredSystem"):
        formulate(system)
    with pytest.raises(TypeError, match="system: expected a ConstraintSystem"):
        AnchoredSystem(system.R, a, pa)


def test_infeasible_and_inaccurate_become_errors(exact):
    system, net, a, pa = exact
    i = int(net.free[0])
    contradictory = dict(known={i: (None, None, 5.0)}, bounds=(-np.inf, [np.inf, np.inf, 4.0]))
    for solver in SOLVERS:
        with pytest.raises(SolverError, match=f"{solver}: .*infeasible"):
            solve_cvxpy(system.anchored(a, pa), solver=solver, **contradictory)
    with pytest.raises(SolverError, match="scs: optimal_inaccurate: .*accept_inaccurate=True"):
        solve_cvxpy(system.anchored(a, pa), solver="scs", solver_options={"max_iters": 2})
    sol = solve_cvxpy(system.anchored(a, pa), solver="scs", accept_inaccurate=True, solver_options={"max_iters": 2})
    assert sol.status == "inaccurate" and sol.iterations == 2
    with pytest.raises(ConvergenceError, match="osqp: iteration or time limit reached"):
        solve_cvxpy(system.anchored(a, pa), solver="osqp", solver_options={"max_iter": 2, "polishing": False})

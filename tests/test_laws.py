"""Gradient laws, their schedule checks and the papers' slips (chen2022 Lemma 5 / Theorem 6, wu)."""


import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from known_answers import FIG2_LINKS, PROBLEMS

from optloc import Problem, build_system, load_problem, random_network, solve_closed_form
from optloc.constraints import ConstraintBatch
from optloc.distributed import LocalGradient, cycle_contraction, pattern_from_instants
from optloc.distributed.laws import aperiodic_sampling, gradient_descent, gradient_flow, partial_communication
from optloc.distributed.spectral import SpectralBounds, spectral_bounds
from optloc.exceptions import ConvergenceError, IllConditionedWarning, InputError, NotLocalizableError, OptlocWarning
from optloc.system import ConstraintSystem

FIG2_INITIAL = [[3.2, 3.3, -4.5], [1.4, -1.5, -2.1], [-1.8, 0.3, 7.9], [-1.1, -3.2, 3.9]]  # chen2022 section VI


def _load(name):
    if name == "random30":  # kappa about 500: the sampled law converges in a few thousand steps
        problem = Problem(random_network(30, seed=0, degree=12))
    else:
        problem = load_problem(PROBLEMS / f"{name}.json")
    system = build_system(problem).system
    return problem.network, system


@pytest.fixture(scope="module")
def fig2():
    net, system = _load("chen2022_fig2")
    initial = net.positions.copy()
    initial[~net.anchors] = FIG2_INITIAL
    return net, system, initial


def _chain():
    b = ConstraintBatch([[0, 1, 2], [1, 2, 3]], weights=[[1.0, -2.0, 1.0], [1.0, -2.0, 1.0]])
    return ConstraintSystem([b], 4), [0, 3], np.array([[0.0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]])


def _one_free(weight=1.0):
    """A single free node tied to an anchor: M_ff = weight^2 I_3 (lambda_min = lambda_max = ||M||_inf)."""
    b = ConstraintBatch([[0, 1]], weights=[[weight, -weight]])
    return ConstraintSystem([b], 2), [0], np.array([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]])


def _steps_to(sol, fraction):
    e = np.asarray(sol.info["errors"])
    hit = np.flatnonzero(e <= fraction * e[0])
    return int(hit[0]) if hit.size else None


# ------------------------------------------------------------------ node-by-node gradient
@pytest.mark.parametrize("name", ["fang2020_fig5", "chen2022_fig2"])
def test_local_gradient_is_the_sparse_product(name):
    net, system = _load(name)
    part = system.partition(net.anchors)
    pa = net.positions[part.anchors]
    x = np.random.default_rng(0).normal(size=(part.free.size, 3))
    g = LocalGradient(system.anchored(net.anchors, pa))(x)
    want = part.M_ff @ x.ravel() + part.M_fa @ pa.ravel()
    np.testing.assert_allclose(g.ravel(), want, rtol=1e-10, atol=1e-10 * np.abs(want).max())


# ------------------------------------------------------------------ sampled law
def _assert_within_gradient_bound(sol, ref, part, tol):
    """``||x - x*|| <= ||M_ff^-1|| ||g|| <= kappa tol ||x_0 - x*||`` for a relative-gradient stop at ``tol``."""
    kappa = sol.info["lambda_max"] / sol.info["lambda_min"]
    e0 = np.linalg.norm(ref.positions[part.free])  # the runs start from zeros
    assert np.linalg.norm(sol.positions - ref.positions) <= 1.01 * kappa * tol * e0


@pytest.mark.parametrize("name", ["fang2020_fig4", "chen2022_fig2", "random30"])
def test_gradient_descent_reaches_the_closed_form(name):
    net, system = _load(name)
    ref = solve_closed_form(system.anchored(net.anchors, net.positions[net.anchors]))
    sol = gradient_descent(system.anchored(net.anchors, net.positions), tolerance=1e-11, max_iterations=100_000,
                           truth=net.positions)
    assert sol.status == "optimal"
    _assert_within_gradient_bound(sol, ref, system.partition(net.anchors), 1e-11)
    np.testing.assert_allclose(sol.positions, ref.positions, atol=1e-6 * np.abs(ref.positions).max())
    assert sol.info["messages"] > 0 and sol.info["rounds"] == 1 + sol.iterations * sol.info["rounds_per_step"]
    # the error per step follows the predicted contraction (kappa - 1) / (kappa + 1)
    e = np.asarray(sol.info["errors"])
    assert e[-1] <= e[0] * 1e-6 * 10 and np.all(e[1:] <= e[:-1] * (1 + 1e-9))


def test_step_above_the_bound_is_refused_or_diverges_loudly():
    system, anchors, pos = _one_free(2.0)  # lambda_max = 4, bound 0.5
    with pytest.raises(InputError, match=r"at or above the stability bound 2 / lambda_max = 0\.5"):
        gradient_descent(system.anchored(anchors, pos), step=0.6)
    with pytest.warns(OptlocWarning, match="stability bound"), pytest.raises(ConvergenceError, match="diverged"):
        gradient_descent(system.anchored(anchors, pos), step=0.6, force=True, initial=np.zeros((2, 3)))
    with pytest.warns(OptlocWarning):
        sol = gradient_descent(system.anchored(anchors, pos), step=0.6, force=True, on_divergence="return",
                               initial=np.zeros((2, 3)))
    assert sol.status == "diverged"


def test_step_near_the_bound_warns():
    system, anchors, pos = _chain()
    b = spectral_bounds(system.partition(anchors).M_ff)
    with pytest.warns(IllConditionedWarning, match="barely contracts"):
        gradient_descent(system.anchored(anchors, pos), step=1.995 / b.lam_max, max_iterations=50)


def test_unlocalizable_system_is_an_error():
    b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])  # node 3 is in no constraint
    system = ConstraintSystem([b], 4)
    with pytest.raises(NotLocalizableError, match="3"):
        gradient_descent(system.anchored([0, 2], np.zeros((4, 3))))
    with pytest.raises(NotLocalizableError, match="free nodes 3"):
        gradient_descent(system.anchored([0, 2], np.zeros((4, 3))), check=True)
    with pytest.raises(NotLocalizableError):
        aperiodic_sampling(system.anchored([0, 2], np.zeros((4, 3))), intervals=[0.1])


# ------------------------------------------------------------------ continuous law
def test_gradient_flow_tau_gives_ten_percent_on_the_slowest_mode():
    net, system = _load("fang2020_fig4")
    part = system.partition(net.anchors)
    w, v = np.linalg.eigh(part.M_ff.toarray())
    initial = net.positions.copy()
    initial[part.free] += v[:, 0].reshape(-1, 3) * 5.0  # error along the slowest eigenvector
    tau = 2.0
    sol = gradient_flow(system.anchored(net.anchors, net.positions), tau=tau, t_final=tau, initial=initial,
                        truth=net.positions)
    e = sol.info["errors"]
    assert sol.info["gain"] == pytest.approx(np.log(10) / (tau * w[0]))
    assert e[-1] == pytest.approx(0.1 * e[0], rel=1e-6)  # chen2022 (34): exactly 10 % for this mode
    assert sol.info["messages"] == np.inf and sol.info["nfev"] > 0


@pytest.mark.parametrize("method", ["RK45", "BDF"])
def test_gradient_flow_reaches_the_closed_form(method):
    net, system = _load("fang2020_fig4")
    ref = solve_closed_form(system.anchored(net.anchors, net.positions[net.anchors]))
    sol = gradient_flow(system.anchored(net.anchors, net.positions), integrator=method, gain=1.0)
    assert sol.status == "optimal"
    _assert_within_gradient_bound(sol, ref, system.partition(net.anchors), 1e-8)
    assert len(sol.history) == len(sol.info["times"])


def test_gradient_flow_rejects_gain_and_tau():
    system, anchors, pos = _chain()
    with pytest.raises(InputError, match="at most one"):
        gradient_flow(system.anchored(anchors, pos), gain=1.0, tau=1.0)


# ------------------------------------------------------------------ schedule verification
@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.01, 3.0), min_size=1, max_size=5), st.floats(0.05, 1.0), st.floats(1.1, 8.0))
def test_cycle_contraction_bounds_the_interval(steps, lo, ratio):
    steps = np.array(steps)
    b = SpectralBounds(lo, lo * ratio, lo * ratio)
    got = cycle_contraction(steps, b)
    grid = np.linspace(lo, lo * ratio, 4001)
    g = np.prod(np.abs(1 - np.outer(grid, steps)), axis=1)
    assert got >= g.max() * (1 - 1e-9)            # an upper bound on the whole interval
    assert got <= g.max() * (1 + 1e-3) + 1e-12    # and attained (grid resolution)


def test_exact_spectrum_is_used_when_small():
    system, anchors, _ = _chain()
    b = spectral_bounds(system.partition(anchors).M_ff)
    steps = np.array([0.3, 0.2])
    want = max(np.prod(np.abs(1 - steps * lam)) for lam in b.eigenvalues)
    assert cycle_contraction(steps, b) == pytest.approx(want)


def test_pattern_of_chen2022_instants():
    np.testing.assert_allclose(pattern_from_instants([0.0, 0.2], 0.3), [0.2, 0.1])
    with pytest.raises(InputError, match="within one period"):
        pattern_from_instants([0.0, 0.4], 0.3)


def test_lemma5_counterexample():
    """chen2022 Lemma 5 is not sufficient.

    One free node with M_ff = I: Delta_0 = 1.9 gives rho(I - Delta_0 M_ff) = 0.9 < 1
    and Delta~ = 1 gives ||Delta~ M_ff||_inf = 1 <= 1, so the lemma promises
    convergence; but Delta = 2.9 multiplies the error by |1 - 2.9| = 1.9 each step.
    """
    system, anchors, pos = _one_free()
    with pytest.raises(InputError, match="although Lemma 5's conditions hold"):
        aperiodic_sampling(system.anchored(anchors, pos), intervals=[2.9], delta0=1.9)
    with pytest.warns(OptlocWarning, match="diverge"):
        sol = aperiodic_sampling(system.anchored(anchors, pos), intervals=[2.9], delta0=1.9, force=True,
                                 on_divergence="return", initial=np.zeros((2, 3)), max_iterations=100)
    assert sol.info["lemma5"] == {"delta0": 1.9, "rho_delta0": pytest.approx(0.9), "norm_inf": pytest.approx(1.0),
                                  "holds": True}
    assert sol.info["rho_cycle"] == pytest.approx(1.9) and sol.status == "diverged"


def test_theorem6_counterexample():
    """chen2022 Theorem 6 is not sufficient either (weakly coupled free nodes, stale block != 0)."""
    c = 0.05
    b = ConstraintBatch([[0, 1], [3, 2], [1, 2]], weights=[[1.0, -1.0], [1.0, -1.0], [c, -c]])
    system = ConstraintSystem([b], 4)
    lam = 1.0 + 2 * c * c  # lambda_max = ||M_ff||_inf
    d0 = 1.9 / lam
    with pytest.raises(InputError, match="although Theorem 6's conditions hold") as exc:
        partial_communication(system.anchored([0, 3], np.zeros((4, 3))), intervals=[d0 + 0.98 / lam] * 2,
                              links=[[(1, 2)], []], delta0=d0)
    assert "3.51" in str(exc.value)


# ------------------------------------------------------------------ chen2022 Fig. 2 (section VI)
def test_fig2_behaviour(fig2):
    """Qualitatively what section VI / Table I report (our normalization: orthonormal rows of [B C D]).

    The paper's figures are in seconds under its own scale of L_ff; we compare
    instants (steps) to 1e-3 of the initial error.  The paper: continuous within
    300 s, (37) 2000 steps, (44) 3000 steps (more than (37)), tuned (43) 1000
    steps (fewer than (37)); we get 366 s, 2382, 2633 and 1400.
    """
    net, system, initial = fig2
    ref = solve_closed_form(system.anchored(net.anchors, net.positions[net.anchors]))
    kw = dict(truth=net.positions, initial=initial, tolerance=1e-11, max_iterations=50_000)
    flow = gradient_flow(system.anchored(net.anchors, net.positions), truth=net.positions, initial=initial,
                         tolerance=1e-10)
    t = np.asarray(flow.info["times"])[_steps_to(flow, 1e-3)]
    assert 100 < t < 1000
    t_37 = pattern_from_instants([0.0, 0.2], 0.3)        # instants 3iT, (3i+2)T with T = 0.1
    t_43 = pattern_from_instants([0.0, 0.02], 0.03)      # T = 0.01
    s37 = aperiodic_sampling(system.anchored(net.anchors, net.positions), intervals=t_37, **kw)
    s44 = partial_communication(system.anchored(net.anchors, net.positions), intervals=t_37, links=FIG2_LINKS, **kw)
    s43 = aperiodic_sampling(system.anchored(net.anchors, net.positions), intervals=t_43, gain=17.0, **kw)
    for sol in (flow, s37, s44, s43):
        np.testing.assert_allclose(sol.positions, ref.positions, atol=1e-5)
    n37, n44, n43 = (_steps_to(s, 1e-3) for s in (s37, s44, s43))
    assert 1000 < n37 < 4000 and n44 > n37 and n43 < n37
    # the papers' conditions fail in their own example while the iterations converge
    assert not s37.info["lemma5"]["holds"] and not s43.info["lemma5"]["holds"]
    assert not s44.info["theorem6"]["holds"] and s44.info["rho_cycle"] < 1
    # partial communication uses 3 links per instant on average instead of 6
    assert s44.info["link_uses"] == 3 * s44.iterations + (s44.iterations % 2)


def test_partial_schedule_must_be_2_jointly_localizable(fig2):
    net, system, _ = fig2
    with pytest.raises(InputError, match="not 2-jointly localizable"):
        partial_communication(system.anchored(net.anchors, net.positions), intervals=[0.2, 0.1],
                              links=[[(3, 4), (3, 6), (5, 6), (4, 5)], [(4, 6)]])
    with pytest.raises(InputError, match="pairs of node labels"):
        partial_communication(system.anchored(net.anchors, net.positions), intervals=[0.2], links=[[(3, 99)]])


# ------------------------------------------------------------------ wu primal-dual
def _random_complex(seed, n_anchors=3, n_free=8, degree=3):
    """Complex x-y weights of a random planar network, as wu section 3.3 builds them.

    Each free node takes a random non-zero vector of the null space of its
    measured row ``[r_ij]``; returns ``H``, ``B``, complex positions, and the
    same constraints as ``gravity_xy`` blocks plus real ``gravity_z`` ones.
    """
    rng = np.random.default_rng(seed)
    n = n_anchors + n_free
    p3 = rng.normal(size=(n, 3))
    p = p3[:, 0] + 1j * p3[:, 1]
    h = np.zeros((n_free, n_free), complex)
    bmat = np.zeros((n_free, n_anchors), complex)
    nodes, xy, zb = [], [], []
    for r, i in enumerate(range(n_anchors, n)):
        nb = rng.choice([j for j in range(n) if j != i], degree, replace=False)
        _, _, vh = np.linalg.svd((p[nb] - p[i])[None, :])
        w = vh[1:].conj().T @ (rng.normal(size=degree - 1) + 1j * rng.normal(size=degree - 1))
        _, _, vz = np.linalg.svd((p3[nb, 2] - p3[i, 2])[None, :])
        wz = vz[1:].T @ rng.normal(size=degree - 1)
        h[r, r] -= w.sum()
        for j, wj in zip(nb, w):
            if j >= n_anchors:
                h[r, j - n_anchors] += wj
            else:
                bmat[r, j] += wj
        ww = np.concatenate([[-w.sum()], w])
        wzz = np.concatenate([[-wz.sum()], wz])
        nodes.append([i, *nb])
        xy.append([[[a.real, -a.imag, 0.0], [a.imag, a.real, 0.0]] for a in ww])
        zb.append([[[0.0, 0.0, v]] for v in wzz])
    system = ConstraintSystem([ConstraintBatch(nodes, blocks=xy, source="gravity_xy", owner=[t[0] for t in nodes]),
                               ConstraintBatch(nodes, blocks=zb, source="gravity_z", owner=[t[0] for t in nodes])], n)
    return h, bmat, p, p3, system


def _delayed_map(h, eps, conjugate):
    n = h.shape[0]
    ht = h.conj().T if conjugate else h.T
    return np.block([[np.zeros((n, n)), h], [-eps * ht, np.eye(n)]])


@pytest.mark.parametrize("seed", range(1, 9))  # seed 0 draws a singular H (a free node unreachable)
def test_primal_dual_converges_whenever_the_bound_holds(seed):
    h, bmat, p, p3, system = _random_complex(seed)
    assert np.linalg.svd(h, compute_uv=False).min() > 1e-6
    bound = 1.0 / (np.abs(h).sum(axis=0).max() * np.abs(h).sum(axis=1).max())  # complex-modulus norms
    for frac in (0.3, 0.999):
        eps = frac * bound
        assert np.abs(np.linalg.eigvals(_delayed_map(h, eps, True))).max() < 1   # with H^*: always
    # the printed H^T is not Hermitian-safe: it diverges inside the bound
    assert np.abs(np.linalg.eigvals(_delayed_map(h, 0.999 * bound, False))).max() > 1
    # the real embedding is the conjugate transpose: optloc's iterates equal complex ones with H^*
    anchors = np.arange(3)
    eps = 0.5 / (abs(system.R).sum(axis=0).max() * abs(system.R).sum(axis=1).max())
    traj = []
    from optloc.distributed.primal_dual import primal_dual
    sol = primal_dual(system.anchored(anchors, p3), epsilon=eps, max_iterations=40, tolerance=0.0,
                      callback=lambda it, x, m: traj.append(x[:, 0] + 1j * x[:, 1]))
    x = np.zeros(h.shape[0], complex)
    ba = bmat @ p[:3]
    zeta = h @ x + ba
    for it in range(40):
        zeta_new = h @ x + ba
        x = x - eps * (h.conj().T @ zeta)
        zeta = zeta_new
        np.testing.assert_allclose(traj[it], x, atol=1e-10)
    assert sol.iterations == 40


def test_primal_dual_default_step_reaches_the_closed_form():
    from optloc.distributed.primal_dual import primal_dual

    net, system = _load("fang2020_fig4")
    sol = primal_dual(system.anchored(net.anchors, net.positions), tolerance=1e-12, max_iterations=50_000,
                      truth=net.positions)
    assert sol.status == "optimal"
    np.testing.assert_allclose(sol.positions, net.positions, atol=1e-8)
    assert 0 < sol.info["epsilon"] < 1 / sol.info["lambda_max"]
    assert sol.info["consensus_rounds"] >= 1 and sol.info["rounds"] == (
        sol.info["consensus_rounds"] + 1 + sol.iterations + 1)  # consensus + column sums + setup + one per step


def test_primal_dual_step_above_the_bound():
    from optloc.distributed.primal_dual import primal_dual

    system, anchors, pos = _one_free(2.0)  # Phi = 4 I: the bound is 1/4
    with pytest.raises(InputError, match=r"at or above 1 / lambda_max\(Phi\) = 0\.25"):
        primal_dual(system.anchored(anchors, pos), epsilon=0.3)


def test_max_consensus_rounds_and_components():
    from optloc.distributed.primal_dual import max_consensus

    # path 0-1-2-3 and an isolated edge 4-5
    e = np.array([[0, 1], [1, 2], [2, 3], [4, 5]])
    a = sp.coo_matrix((np.ones(4), (e[:, 0], e[:, 1])), shape=(6, 6))
    a = (a + a.T).tocsr()
    vals, rounds = max_consensus(a, np.array([0.0, 0, 0, 7, 1, 2]))
    assert vals.tolist() == [7, 7, 7, 7, 2, 2] and rounds == 3

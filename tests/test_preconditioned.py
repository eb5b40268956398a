"""Block-Jacobi preconditioning of the one-level neighbour-only methods: Chebyshev and the gradient law (issue 16)."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import optloc
from optloc.constraints import ConstraintBatch
from optloc.distributed import NeighbourStructure, gradient_descent, neighbour_spectral_bounds, solve_chebyshev
from optloc.distributed.accelerated import Chebyshev, jacobi_scaling
from optloc.exceptions import InputError
from optloc.system import ConstraintSystem

# sensors omitted: the generator's five kinds in equal shares (all scalar rows); gravity adds 3 x 3 block rows
KINDS = {"scalar": {"sensors": "relative_position"}, "mixed": {}, "block": {"gravity": 0.5}}
METHODS = {"chebyshev": solve_chebyshev, "gradient": gradient_descent}


@functools.cache  # the methods do not modify the system: build each network once
def _anchored(n: int, kind: str, seed: int):
    net = optloc.random_network(n, n_anchors=8, degree=12, seed=seed, **KINDS[kind])
    return optloc.build_system(optloc.Problem(net)).anchored


@pytest.fixture(scope="module", params=sorted(KINDS))
def system(request):
    anchored = _anchored(80, request.param, seed=5)
    return request.param, anchored, optloc.solve_closed_form(anchored)


def _dense_s(anchored) -> np.ndarray:
    """``D^{-1/2} A D^{-1/2}`` from dense matrices, independently of the library's scaling."""
    part = anchored.partition
    a = (part.K_ff if anchored.system.is_scalar else part.M_ff).toarray()
    r = 1 if anchored.system.is_scalar else 3
    half = np.zeros_like(a)
    for i in range(0, a.shape[0], r):
        w, v = np.linalg.eigh(a[i:i + r, i:i + r])
        half[i:i + r, i:i + r] = v @ np.diag(w ** -0.5) @ v.T
    return half @ a @ half


def _unknowns_rescaled(anchored, scale: np.ndarray, monkeypatch: pytest.MonkeyPatch):
    """The system in the unknowns ``y_i = x_i / scale_i`` (``W_ci -> scale_i W_ci``; anchors keep scale 1).

    The rescaled weights no longer sum to zero, which ConstraintBatch refuses for measured constraints:
    the check is switched off, the linear algebra does not need it.
    """
    monkeypatch.setattr(ConstraintBatch, "validate", lambda self, *args, **kwargs: None)
    s = np.ones(anchored.system.n)
    s[anchored.free] = scale
    batches = []
    for b in anchored.system.batches:
        f = s[b.nodes]
        if b.is_scalar:
            batches.append(ConstraintBatch(b.nodes, weights=b.weights * f, owner=b.owner, check=False))
        else:
            batches.append(ConstraintBatch(b.nodes, blocks=b.blocks * f[:, :, None, None], owner=b.owner, check=False))
    return ConstraintSystem(batches, anchored.system.n).anchored(anchored.mask, anchored.require_positions("test"))


def _owners_rescaled(anchored, weight: np.ndarray):
    """Every constraint times its owner's ``weight`` (noise-free: the same solution, a very different M_ff)."""
    batches = []
    for b in anchored.system.batches:
        f = weight[np.where(b.owner >= 0, b.owner, b.nodes[:, 0])]
        if b.is_scalar:
            batches.append(ConstraintBatch(b.nodes, weights=b.weights * f[:, None], owner=b.owner))
        else:
            batches.append(ConstraintBatch(b.nodes, blocks=b.blocks * f[:, None, None, None], owner=b.owner))
    return ConstraintSystem(batches, anchored.system.n).anchored(anchored.mask, anchored.require_positions("test"))


# ----------------------------------------------------------------------------- exactness
@pytest.mark.parametrize("name", sorted(METHODS))
def test_reaches_the_closed_form(system, name):
    kind, anchored, ref = system
    assert anchored.system.is_scalar == (kind != "block")
    sol = METHODS[name](anchored, preconditioner="block_jacobi", tolerance=1e-9)
    assert sol.status == "optimal" and sol.error_bound <= 1e-9
    assert sol.info["preconditioner"] == "block_jacobi"
    np.testing.assert_allclose(sol.positions, ref.positions, atol=1e-6, rtol=0)
    x, xr = sol.positions[sol.free], ref.positions[ref.free]
    assert np.linalg.norm(x - xr) <= (sol.error_bound + 1e-11) * sol.info["extent"]  # the shared bound holds
    plain = METHODS[name](anchored, tolerance=1e-9, max_iterations=1)
    assert sol.info["messages_per_step"] == plain.info["messages_per_step"]  # node-local: same exchange
    assert sol.info["rounds_per_step"] == plain.info["rounds_per_step"]


@pytest.mark.parametrize("kind", ["scalar", "block"])
@pytest.mark.parametrize("seed", [11, 12])
def test_reaches_the_closed_form_on_other_networks(kind, seed):
    anchored = _anchored(150, kind, seed)
    ref = optloc.solve_closed_form(anchored)
    for run in METHODS.values():
        sol = run(anchored, preconditioner="block_jacobi", tolerance=1e-9)
        assert sol.status == "optimal"
        np.testing.assert_allclose(sol.positions, ref.positions, atol=1e-6, rtol=0)


def test_gradient_optimal_step_is_that_of_s(system):
    _, anchored, _ = system
    ev = la.eigvalsh(_dense_s(anchored))
    sol = gradient_descent(anchored, preconditioner="block_jacobi", tolerance=1e-6)
    np.testing.assert_allclose(sol.info["step"], 2 / (ev[0] + ev[-1]), rtol=1e-8)
    np.testing.assert_allclose(sol.info["rate"], (ev[-1] - ev[0]) / (ev[-1] + ev[0]), rtol=1e-8)
    np.testing.assert_allclose([sol.info["scaled_lambda_min"], sol.info["scaled_lambda_max"]], ev[[0, -1]],
                               rtol=1e-8)


# ----------------------------------------------------------------------------- spectral bounds
def test_spectral_bounds_of_the_preconditioned_operator(system):
    _, anchored, _ = system
    s = _dense_s(anchored)
    js = jacobi_scaling(anchored)
    np.testing.assert_allclose(js.scaled.toarray(), s, atol=1e-12)
    ev = la.eigvalsh(s)
    # D^{-1} M_ff has the spectrum of S
    part = anchored.partition
    a = (part.K_ff if anchored.system.is_scalar else part.M_ff).toarray()
    r = 1 if anchored.system.is_scalar else 3
    d = np.zeros_like(a)
    for i in range(0, a.shape[0], r):
        d[i:i + r, i:i + r] = a[i:i + r, i:i + r]
    dinv_a = np.linalg.solve(d, a)
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(dinv_a).real), ev, atol=1e-9 * ev[-1])
    est = neighbour_spectral_bounds(anchored, preconditioner="block_jacobi", seed=3)
    assert ev[0] * (1 - 1e-9) <= est.theta_min <= est.theta_max <= ev[-1] * (1 + 1e-9)
    assert ev[-1] <= est.gershgorin <= min(np.abs(s).sum(axis=1).max(), np.abs(dinv_a).sum(axis=1).max()) + 1e-12
    assert est.lower == est.theta_min and est.upper == est.theta_max  # no margins asked for
    assert est.theta_max >= 0.5 * ev[-1]  # the top of the spectrum converges first
    structure = NeighbourStructure(anchored)
    per, red = structure.product_cost(), structure.reduction_cost()
    # the moments' products, one max- and one sum-reduction, one exchange of D_j^{-1/2} for S's rows
    products = est.steps + 1
    assert est.cost == (products * per.messages + 2 * red.messages, products * per.rounds + 2 * red.rounds)
    plain = neighbour_spectral_bounds(anchored, seed=3)
    assert plain.gershgorin >= la.eigvalsh(a)[-1]


def test_chebyshev_interval_contains_the_spectrum_of_s(system):
    _, anchored, _ = system
    ev = la.eigvalsh(_dense_s(anchored))
    method = Chebyshev(anchored, preconditioner="block_jacobi")
    assert 0 < method.a and method.b >= ev[-1]  # b: the Gershgorin bound, never below lambda_max(S)
    sol = solve_chebyshev(anchored, preconditioner="block_jacobi", tolerance=1e-8)
    a, b = sol.info["bounds"]
    assert b >= ev[-1]


# ----------------------------------------------------------------------------- scaling
def _interval(anchored) -> tuple[float, float]:
    method = Chebyshev(anchored, preconditioner="block_jacobi")
    return method.a, method.b


def _steps_to(run, anchored, x_star: np.ndarray, fraction: float, steps: int, **options) -> int | None:
    """First step at which ``||x - x*||_D`` (``D`` the block diagonal of M_ff) is below ``fraction`` of its start."""
    inv = jacobi_scaling(anchored).inverse
    d = 1.0 / inv if inv.ndim == 1 else np.linalg.inv(inv)
    errors = []

    def d_norm(it, x, measure):
        e = x - x_star
        errors.append(float(np.sqrt(np.sum(d[:, None] * e**2) if d.ndim == 1 else np.einsum("ni,nij,nj->", e, d, e))))

    run(anchored, preconditioner="block_jacobi", tolerance=0.0, max_iterations=steps, callback=d_norm, **options)
    e0 = np.sqrt(np.sum((d[:, None] * x_star**2) if d.ndim == 1 else np.einsum("ni,nij,nj->", x_star, d, x_star)))
    hit = np.flatnonzero(np.array(errors) <= fraction * e0)  # started from zero
    return int(hit[0]) + 1 if hit.size else None


@pytest.mark.parametrize("kind", ["scalar", "block"])
def test_invariant_to_a_per_node_rescaling_of_the_unknowns(kind, monkeypatch):
    anchored = _anchored(80, kind, seed=7)
    ref = optloc.solve_closed_form(anchored)
    scale = 10 ** np.random.default_rng(1).uniform(-1, 1, anchored.n_free)
    scaled = _unknowns_rescaled(anchored, scale, monkeypatch)
    np.testing.assert_allclose(jacobi_scaling(scaled).scaled.toarray(), jacobi_scaling(anchored).scaled.toarray(),
                               atol=1e-12)  # S itself is unchanged: the same rate, the same spectral estimate
    truth = ref.positions.copy()
    truth[ref.free] /= scale[:, None]
    for name, run in METHODS.items():
        a = run(anchored, preconditioner="block_jacobi", tolerance=1e-8)
        b = run(scaled, preconditioner="block_jacobi", tolerance=1e-8)
        assert a.status == b.status == "optimal"
        np.testing.assert_allclose(b.positions, truth, atol=1e-5)
        # the stopping bound ||M_ff x + M_fa p_a|| / lambda_lower is not scale-invariant (a slow method
        # needs many steps for its new scale), the error in the D-norm is: the steps to cut it 1e6-fold agree
        fixed = {"bounds": _interval(anchored)} if name == "chebyshev" else {}
        counts = [_steps_to(run, sys_, xs, 1e-6, 2 * a.iterations, **fixed)
                  for sys_, xs in ((anchored, ref.positions[ref.free]), (scaled, truth[ref.free]))]
        assert counts[0] is not None and abs(counts[0] - counts[1]) <= 1, (name, counts)
        if name == "chebyshev":
            plain = run(anchored, tolerance=1e-8)
            assert plain.status == "optimal" and a.iterations < plain.iterations
            # unpreconditioned, the rescaled system needs over twice the steps
            assert run(scaled, tolerance=1e-8, max_iterations=2 * plain.iterations).status == "max_iterations"
        else:  # the rate 1 - 2 / (kappa + 1) of the plain law: twice kappa, twice the steps
            rate = [1 - run(x, max_iterations=1).info["rate"] for x in (anchored, scaled)]
            assert rate[1] <= 0.5 * rate[0] and 1 - a.info["rate"] > rate[0]
        # the iterates themselves correspond: y_k = x_k / scale after any number of steps (Chebyshev on the
        # same interval: the 16-step moment estimate of the interval amplifies S's rounding differences)
        k, fixed = 40, ({"bounds": _interval(anchored)} if name == "chebyshev" else {})
        a = run(anchored, preconditioner="block_jacobi", tolerance=0.0, max_iterations=k, **fixed)
        b = run(scaled, preconditioner="block_jacobi", tolerance=0.0, max_iterations=k, **fixed)
        np.testing.assert_allclose(b.positions[b.free] * scale[:, None], a.positions[a.free],
                                   rtol=1e-7, atol=1e-7 * np.abs(a.positions).max())


@pytest.mark.parametrize("kind", ["scalar", "block"])
def test_fewer_steps_on_constraints_scaled_very_differently_per_node(kind):
    anchored = _anchored(100, kind, seed=4)
    weight = 10 ** np.random.default_rng(0).uniform(-1.5, 1.5, anchored.system.n)
    scaled = _owners_rescaled(anchored, weight)
    ref = optloc.solve_closed_form(anchored)
    for run, tol in ((solve_chebyshev, 1e-8), (gradient_descent, 1e-4)):
        pre = run(scaled, preconditioner="block_jacobi", tolerance=tol)
        assert pre.status == "optimal"
        np.testing.assert_allclose(pre.positions, ref.positions, atol=tol * pre.info["extent"])  # same solution
        plain = run(scaled, tolerance=tol, max_iterations=2 * pre.iterations)
        assert plain.status == "max_iterations", (run.__name__, pre.iterations)  # needs over twice as many


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31 - 1), spread=st.floats(0.0, 3.0))
def test_s_is_invariant_to_rescaling_property(small, seed, spread):
    scale = 10 ** np.random.default_rng(seed).uniform(-spread, spread, small.n_free)
    with pytest.MonkeyPatch.context() as mp:
        scaled = _unknowns_rescaled(small, scale, mp)
        s0, s1 = jacobi_scaling(small), jacobi_scaling(scaled)
    np.testing.assert_allclose(s1.scaled.toarray(), s0.scaled.toarray(), atol=1e-11)
    # D^{-1} of the rescaled system is T^{-1} D^{-1} T^{-1}: node by node
    inv0 = s0.inverse
    expect = inv0 / scale**2 if inv0.ndim == 1 else inv0 / scale[:, None, None] ** 2
    np.testing.assert_allclose(s1.inverse, expect, rtol=1e-9)


@pytest.fixture(scope="module")
def small():
    return _anchored(25, "block", seed=2)


# ----------------------------------------------------------------------------- neighbour-only
def _m_distances(anchored) -> np.ndarray:
    """Hop distances between free nodes in the graph of M_ff's nonzero blocks."""
    part = anchored.partition
    a = part.K_ff if anchored.system.is_scalar else part.M_ff
    a = abs(a.tocsr())
    if not anchored.system.is_scalar:
        a = a.tocoo()
        a = sp.csr_matrix((np.ones(a.nnz), (a.row // 3, a.col // 3)), shape=(anchored.n_free,) * 2)
    return csgraph.shortest_path(a, unweighted=True, directed=False)


@pytest.mark.parametrize("kind", ["scalar", "block"])
@pytest.mark.parametrize("name", sorted(METHODS))
def test_a_step_reads_only_neighbours(kind, name):
    anchored = _anchored(200, kind, seed=9)
    dist = _m_distances(anchored)
    rng = np.random.default_rng(0)
    x0 = rng.normal(size=(anchored.n_free, 3)) * 30
    j = int(np.argmax(dist.max(axis=1)))  # a peripheral node
    moved = x0.copy()
    moved[j] += [5.0, -3.0, 2.0]
    for k in (1, 2):
        a = METHODS[name](anchored, preconditioner="block_jacobi", initial=x0, max_iterations=k, tolerance=0.0)
        b = METHODS[name](anchored, preconditioner="block_jacobi", initial=moved, max_iterations=k, tolerance=0.0)
        xa, xb = a.positions[a.free], b.positions[b.free]
        far = dist[j] > k
        assert far.sum() >= 10
        assert np.array_equal(xa[far], xb[far])  # bit for bit: nothing from j reaches them in k steps
        assert not np.array_equal(xa[j], xb[j])
        near = (dist[j] == k)
        assert not np.array_equal(xa[near], xb[near])  # ...and it does reach k hops


def test_preconditioner_is_each_nodes_own_block():
    anchored = _anchored(40, "block", seed=3)
    js = jacobi_scaling(anchored)
    m = anchored.partition.M_ff.toarray()
    r = np.random.default_rng(0).normal(size=(anchored.n_free, 3))
    z = js.apply(r)
    for i in range(anchored.n_free):
        np.testing.assert_allclose(m[3 * i:3 * i + 3, 3 * i:3 * i + 3] @ z[i], r[i], atol=1e-10)
        np.testing.assert_allclose(js.half[i] @ js.half[i] @ m[3 * i:3 * i + 3, 3 * i:3 * i + 3], np.eye(3),
                                   atol=1e-10)


# ----------------------------------------------------------------------------- options
def test_bad_preconditioner_names_the_option():
    anchored = _anchored(20, "scalar", seed=0)
    for call in (lambda: solve_chebyshev(anchored, preconditioner="ilu"),
                 lambda: solve_chebyshev(anchored, preconditioner="ilu", check=True),
                 lambda: Chebyshev(anchored, preconditioner="jacobi"),
                 lambda: neighbour_spectral_bounds(anchored, preconditioner="two_level"),
                 lambda: gradient_descent(anchored, preconditioner="BLOCK_JACOBI")):
        with pytest.raises(InputError, match=r"preconditioner: expected one of \['block_jacobi', 'none'\]"):
            call()
    with pytest.raises(InputError, match=r"restart: expected one of \['cycle', 'update'\]"):
        solve_chebyshev(anchored, restart="never", check=True)


@pytest.mark.parametrize("pre", ["none", "block_jacobi"])
def test_restart_only_on_update_keeps_the_polynomial(system, pre):
    _, anchored, ref = system
    cycle = solve_chebyshev(anchored, preconditioner=pre, restart="cycle", tolerance=1e-9)
    update = solve_chebyshev(anchored, preconditioner=pre, restart="update", tolerance=1e-9)
    assert cycle.status == update.status == "optimal"
    np.testing.assert_allclose(update.positions, ref.positions, atol=1e-6, rtol=0)
    assert update.iterations <= cycle.iterations
    default = solve_chebyshev(anchored, preconditioner=pre, tolerance=1e-9)
    assert default.iterations == update.iterations  # "update" is the default, with or without block Jacobi


def test_none_is_the_default_and_the_papers_law():
    anchored = _anchored(40, "scalar", seed=1)
    for run in METHODS.values():
        a = run(anchored, tolerance=1e-6)
        b = run(anchored, preconditioner="none", tolerance=1e-6)
        assert a.iterations == b.iterations and np.array_equal(a.positions, b.positions)
        assert a.info["preconditioner"] == "none"

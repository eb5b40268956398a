"""Neighbour-only ADMM: agreement with the closed form, block constraints, counting, errors."""


import numpy as np
import pytest
from known_answers import PROBLEMS

from optloc.constraints import ConstraintBatch
from optloc.distributed import NeighbourStructure
from optloc.distributed.admm import solve_admm
from optloc.exceptions import InputError, NotLocalizableError
from optloc.generators import random_network
from optloc.io import Problem, load_problem
from optloc.pipeline import build_system
from optloc.solvers import solve_closed_form
from optloc.system import ConstraintSystem

# random_mixed_100 needs ~2e3 iterations of 4e4 copies: benchmarks/bench_distributed.py covers it
BUNDLED = sorted(p.name for p in PROBLEMS.glob("*.json") if p.name != "random_mixed_100.json")


def _relerr(sol, ref) -> float:
    x, xr = sol.positions[sol.free], ref.positions[ref.free]
    return float(np.linalg.norm(x - xr) / np.linalg.norm(xr))


def block_system(seed: int = 0, n_free: int = 12):
    """Hand-built mixed system: tetrahedral-like 6x3 blocks, gravity-like 2x3 and 1x3 rows, scalars.

    Blocks are random with zero sum and satisfied by the true positions.
    """
    rng = np.random.default_rng(seed)
    n = n_free + 4
    pos = rng.uniform(0, 10, (n, 3))
    batches = []
    for k, r, m in [(4, 6, 2 * n), (3, 2, n), (3, 1, n)]:
        nodes = np.array([rng.choice(n, k, replace=False) for _ in range(m)])
        d = pos[nodes[:, 1:]] - pos[nodes[:, :1]]  # (m, k-1, 3)
        w = rng.standard_normal((m, k - 1, r, 3))
        t = -np.einsum("mjrc,mjc->mr", w[:, :-1], d[:, :-1])  # last block must give t on d_last
        dl = d[:, -1]
        w[:, -1] += np.einsum("mr,mc->mrc", t - np.einsum("mrc,mc->mr", w[:, -1], dl), dl) / (dl**2).sum(1)[:, None,
                                                                                                            None]
        blocks = np.concatenate([-w.sum(axis=1, keepdims=True), w], axis=1)
        batches.append(ConstraintBatch(nodes, blocks=blocks, source=f"test/{r}x3", owner=nodes[:, 0]))
    # scalar constraints on 5 nodes: w spans the null space of [p_j^T; 1] (sum w_j p_j = 0, sum w_j = 0)
    nodes4 = np.array([rng.choice(n, 5, replace=False) for _ in range(n)])
    a = np.concatenate([pos[nodes4].transpose(0, 2, 1), np.ones((n, 1, 5))], axis=1)  # (n, 4, 5)
    wts = np.linalg.svd(a)[2][:, -1]
    batches.append(ConstraintBatch(nodes4, weights=wts, source="test/scalar"))
    anchors = np.zeros(n, bool)
    anchors[:4] = True
    return ConstraintSystem(batches, n), anchors, pos


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_problems_match_closed_form(name):
    prob = load_problem(PROBLEMS / name)
    system = build_system(prob).system
    net = prob.network
    ref = solve_closed_form(system.anchored(net.anchors, net.positions[net.anchors]))
    sol = solve_admm(system.anchored(net.anchors, net.positions), truth=ref.positions)
    assert sol.status == "optimal", sol.stop_reason
    assert _relerr(sol, ref) < 1e-6
    assert sol.info["errors"][-1] < 1e-6 * sol.info["errors"][0]
    np.testing.assert_array_equal(sol.positions[net.anchors], net.positions[net.anchors])


@pytest.mark.parametrize("seed", [0, 1])
def test_random_networks_match_closed_form(seed):
    net = random_network(25, n_anchors=8, min_degree=12, seed=seed)
    system = build_system(Problem(net)).system
    ref = solve_closed_form(system.anchored(net.anchors, net.positions[net.anchors]))
    sol = solve_admm(system.anchored(net.anchors, net.positions[net.anchors]), adaptive=seed == 1)
    assert sol.status == "optimal"
    assert _relerr(sol, ref) < 1e-6
    np.testing.assert_allclose(sol.positions, net.positions, atol=1e-5 * 100)


def test_block_constraints_recover_truth():
    system, anchors, pos = block_system()
    assert not system.is_scalar and {b.r for b in system.batches} == {1, 2, 3, 6}
    sol = solve_admm(system.anchored(anchors, pos[anchors]), truth=pos)
    assert sol.status == "optimal"
    np.testing.assert_allclose(sol.positions, pos, rtol=0, atol=1e-6 * np.abs(pos).max())


def test_rounds_and_messages_are_counted_per_iteration():
    system, anchors, pos = block_system(1)
    sol = solve_admm(system.anchored(anchors, pos[anchors]), max_iterations=7, tolerance=0)
    st = NeighbourStructure(system.anchored(anchors))
    per = st.owner_exchange_cost()
    setup = st.setup_cost()
    assert sol.status == "max_iterations" and sol.iterations == 7
    assert per.rounds == 2
    assert sol.info["rounds"] == setup.rounds + 7 * 2
    assert sol.info["messages"] == setup.messages + 7 * per.messages
    assert sol.info["cum_rounds"][-1] == sol.info["rounds"]


def test_history_every_k_and_invariance_to_weight_scale():
    system, anchors, pos = block_system(2)
    sol = solve_admm(system.anchored(anchors, pos[anchors]), history_every=5, max_iterations=20, tolerance=0)
    assert sol.info["history_iterations"] == [0, 5, 10, 15, 20]
    assert len(sol.history) == 5 and sol.history[0].shape == (system.n, 3)
    # scaling every weight by 10 scales the default rho by 100: same iterates
    scaled = ConstraintSystem([ConstraintBatch(b.nodes, blocks=10 * b.blocks, owner=b.owner) for b in system.batches],
                              system.n)
    sol10 = solve_admm(scaled.anchored(anchors, pos[anchors]), history_every=5, max_iterations=20, tolerance=0)
    np.testing.assert_allclose(sol10.history[-1], sol.history[-1], rtol=1e-9, atol=1e-9)


def test_adaptive_penalty_changes_rho_and_converges():
    system, anchors, pos = block_system(3)
    fixed = solve_admm(system.anchored(anchors, pos[anchors]), rho=1e3, max_iterations=1)
    sol = solve_admm(system.anchored(anchors, pos[anchors]), rho=1e3, adaptive=True)
    assert sol.status == "optimal"
    assert sol.info["rho_changes"] > 0 and sol.info["rho"] < fixed.info["rho"]
    np.testing.assert_allclose(sol.positions, pos, atol=1e-5 * np.abs(pos).max())


def test_not_localizable_is_refused():
    # node 3 appears in no constraint
    b = ConstraintBatch([[0, 1, 2], [1, 2, 4]], weights=[[1.0, -2.0, 1.0], [1.0, -2.0, 1.0]])
    system = ConstraintSystem([b], 5)
    with pytest.raises(NotLocalizableError, match="free nodes 3"):
        solve_admm(system.anchored([0, 2, 4], np.zeros((3, 3))), check=True)


@pytest.mark.parametrize("kw, match", [({"rho": -1.0}, "rho: expected a positive"),
                                       ({"mu": 0.5}, "mu, tau"),
                                       ({"max_iterations": 0}, "max_iterations"),
                                       ({"on_divergence": "ignore"}, "on_divergence")])
def test_bad_settings(kw, match):
    system, anchors, pos = block_system()
    with pytest.raises(InputError, match=match):
        solve_admm(system.anchored(anchors, pos[anchors]), check=False, **kw)


# ---------------------------------------------------------------- the vectorized iteration against its definition
def reference_admm(anchored, rho_c, iterations, alpha=1.0, fitted=False):
    """Consensus ADMM slot by slot with dense per-constraint solves: the textbook form, independent of the module.

    ``rho_c`` is one penalty per constraint (batch order).  Returns the free estimates after each iteration.
    """
    system, part = anchored.system, anchored.partition
    nf = part.free.size
    fidx = np.full(system.n, -1)
    fidx[part.free] = np.arange(nf)
    pos = np.zeros((system.n, 3))
    pos[part.anchors] = anchored.require_positions("reference")
    cons = []
    for b in system.batches:
        blocks = b.blocks if not b.is_scalar else np.einsum("mk,rc->mkrc", b.weights, np.eye(3))
        for nodes, blk in zip(b.nodes, blocks):
            free = fidx[nodes] >= 0
            a = np.concatenate(list(blk[free]), axis=1)  # (r, 3 k_free)
            bc = np.einsum("krc,kc->r", blk[~free], pos[nodes[~free]])
            cons.append((fidx[nodes[free]], a, bc))
    x = np.zeros((nf, 3))
    us = [-(2.0 / r) * a.T @ (a @ x[idx].ravel() + bc) if fitted else np.zeros(a.shape[1])
          for (idx, a, bc), r in zip(cons, rho_c)]
    out = []
    for _ in range(iterations):
        num, den, zh = np.zeros((nf, 3)), np.zeros(nf), []
        for (idx, a, bc), r, u in zip(cons, rho_c, us):
            xc = x[idx].ravel()
            z = np.linalg.solve(2 * a.T @ a + r * np.eye(a.shape[1]), r * (xc - u) - 2 * a.T @ bc)
            zh.append(alpha * z + (1 - alpha) * xc)
            np.add.at(num, idx, r * (zh[-1] + u).reshape(-1, 3))
            np.add.at(den, idx, r)
        x = num / den[:, None]
        for (idx, _, _), u, zc in zip(cons, us, zh):
            u += zc - x[idx].ravel()
        out.append(x.copy())
    return out


def _iterates(anchored, iterations, **kw):
    sol = solve_admm(anchored, max_iterations=iterations, tolerance=0, history_every=1, **kw)
    return [h[anchored.partition.free] for h in sol.history[1:]], sol


def _penalties(anchored, sol):
    """Per-constraint penalties the method used (uniform: its rho; scaled: rho times the mean squared row norm)."""
    out = []
    for b in anchored.system.batches:
        free = ~anchored.mask[b.nodes]
        if sol.info["penalty"] == "uniform":
            out.append(np.full(b.m, sol.info["rho"]))
        elif b.is_scalar:
            out.append(sol.info["rho"] * np.sum(np.where(free, b.weights, 0) ** 2, axis=1))
        else:
            out.append(sol.info["rho"] * np.sum(np.where(free[:, :, None, None], b.blocks, 0) ** 2, axis=(1, 2, 3))
                       / b.r)
    return np.concatenate(out)


@pytest.mark.parametrize("kw", [{}, {"relaxation": 1.6}, {"penalty": "scaled", "relaxation": 1.3},
                                {"penalty": "scaled", "dual_start": "fitted"}, {"rho": 7.0, "dual_start": "fitted",
                                                                                "relaxation": 0.8}])
def test_iterates_are_those_of_slot_by_slot_admm(kw):
    system, anchors, pos = block_system(4)
    anchored = system.anchored(anchors, pos[anchors])
    got, sol = _iterates(anchored, 25, **kw)
    ref = reference_admm(anchored, _penalties(anchored, sol), 25, alpha=kw.get("relaxation", 1.0),
                         fitted=kw.get("dual_start") == "fitted")
    scale = np.abs(pos).max()
    for g, r in zip(got, ref):
        np.testing.assert_allclose(g, r, rtol=0, atol=1e-10 * scale)


@pytest.mark.parametrize("kw", [{}, {"relaxation": 1.5, "dual_start": "fitted"}])
def test_nodes_form_equals_rows_form_on_scalar_constraints(kw):
    net = random_network(30, n_anchors=6, degree=8, sensors="relative_position", seed=3)
    anchored = build_system(Problem(net)).system.anchored(net.anchors, net.positions[net.anchors])
    nodes, sn = _iterates(anchored, 40, penalty="scaled", **kw)
    rows, sr = _iterates(anchored, 40, penalty="scaled", form="rows", **kw)
    assert (sn.info["form"], sr.info["form"]) == ("nodes", "rows")
    ref = reference_admm(anchored, _penalties(anchored, sr), 40, alpha=kw.get("relaxation", 1.0),
                         fitted=kw.get("dual_start") == "fitted")
    for a, b, c in zip(nodes, rows, ref):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * 100)
        np.testing.assert_allclose(a, c, rtol=0, atol=1e-9 * 100)


def test_adaptive_residuals_are_the_slot_residuals():
    """Residual balancing reads the primal and dual residuals from node and constraint sums: they are the slot ones."""
    system, anchors, pos = block_system(5)
    anchored = system.anchored(anchors, pos[anchors])
    for it in (1, 2, 7):
        sol = solve_admm(anchored, rho=1e3, adaptive=True, relaxation=1.4, max_iterations=it, tolerance=0)
        ref = solve_admm(anchored, rho=1e3, adaptive=True, relaxation=1.4, max_iterations=it, tolerance=0, form="rows")
        assert sol.info["primal"] == pytest.approx(ref.info["primal"])
    # one step from zero, rho fixed: u^1 - u^0 = zh - x^1 and rho sqrt(copies) |x^1 - x^0|, slot by slot
    sol = solve_admm(anchored, rho=3.0, adaptive=True, mu=1e300, max_iterations=1, tolerance=0, relaxation=1.4)
    cons = []
    part = anchored.partition
    x1 = sol.positions[part.free]
    ref = reference_admm(anchored, np.full(sum(b.m for b in system.batches), 3.0), 1, alpha=1.4)[0]
    np.testing.assert_allclose(x1, ref, atol=1e-12 * np.abs(pos).max())
    fidx = np.full(system.n, -1)
    fidx[part.free] = np.arange(part.free.size)
    copies = np.zeros(part.free.size)
    for b in system.batches:
        f = fidx[b.nodes]
        np.add.at(copies, f[f >= 0], 1)
        cons.append(f)
    assert sol.info["dual"] == pytest.approx(3.0 * np.sqrt(np.sum(copies[:, None] * x1**2)), rel=1e-12)
    assert sol.info["primal"] > 0 and sol.info["rho_changes"] == 0


def test_scaled_penalty_is_invariant_to_weight_scale():
    """rho_c follows each constraint's norm: scaling every weight by 10 leaves the iterates (and each owner's prox)."""
    system, anchors, pos = block_system(6)
    scaled = ConstraintSystem([ConstraintBatch(b.nodes, blocks=10 * b.blocks, owner=b.owner) for b in system.batches],
                              system.n)
    a, sa = _iterates(system.anchored(anchors, pos[anchors]), 15, penalty="scaled", relaxation=1.4)
    b, sb = _iterates(scaled.anchored(anchors, pos[anchors]), 15, penalty="scaled", relaxation=1.4)
    assert sa.info["rho"] == sb.info["rho"]  # the factor: no median over the network
    np.testing.assert_allclose(a[-1], b[-1], rtol=0, atol=1e-9 * np.abs(pos).max())


# ---------------------------------------------------------------- neighbour-only
def _shares_constraint(system, free):
    fidx = np.full(system.n, -1)
    fidx[free] = np.arange(free.size)
    adj = np.eye(free.size, dtype=bool)
    for b in system.batches:
        for nodes in fidx[b.nodes]:
            f = nodes[nodes >= 0]
            adj[np.ix_(f, f)] = True
    return adj


@pytest.mark.parametrize("kw", [{}, {"penalty": "scaled", "relaxation": 1.7, "dual_start": "fitted"},
                                {"penalty": "scaled", "form": "rows", "adaptive": False},
                                {"relaxation": 1.5, "dual_start": "fitted"}])
def test_updates_read_only_neighbours(kw):
    """Moving one node's start changes, after k iterations, only nodes within k constraint hops of it, bit for bit.

    Each iteration is members -> owner -> members, so node ``i`` may read the values of the nodes it
    shares a constraint with and nothing else: the change must not travel further per iteration.
    """
    net = random_network(40, n_anchors=6, degree=6, sensors={"relative_position": 0.5, "distance": 0.5}, seed=2)
    system = build_system(Problem(net)).system
    anchored = system.anchored(net.anchors, net.positions[net.anchors])
    free = anchored.free
    hop = _shares_constraint(system, free).astype(int)
    rng = np.random.default_rng(0)
    x0 = rng.uniform(0, 100, (free.size, 3))
    for j in (0, 17):
        moved = x0.copy()
        moved[j] += [1.0, -2.0, 0.5]
        reach = np.zeros(free.size, bool)
        reach[j] = True
        for it in (1, 2, 3):
            reach = (hop @ reach) > 0
            a = solve_admm(anchored, initial=x0, max_iterations=it, tolerance=0, **kw).positions[free]
            b = solve_admm(anchored, initial=moved, max_iterations=it, tolerance=0, **kw).positions[free]
            changed = (a != b).any(axis=1)
            assert changed[j] and not (changed & ~reach).any(), (j, it, np.flatnonzero(changed & ~reach))
            assert reach.sum() < free.size or it > 1  # the test means something: not everyone is in reach


# ---------------------------------------------------------------- penalties, relaxation, warm start
@pytest.mark.parametrize("name", ["fang2020_fig5.json", "chen2022_fig2.json", "wu_gravity_20.json"])
@pytest.mark.parametrize("kw", [{"penalty": "scaled"}, {"penalty": "scaled", "relaxation": 1.6},
                                {"relaxation": 1.6}])
def test_penalty_and_relaxation_choices_reach_the_closed_form(name, kw):
    if not (PROBLEMS / name).exists():
        pytest.skip(f"{name} not bundled")
    prob = load_problem(PROBLEMS / name)
    system = build_system(prob).system
    net = prob.network
    ref = solve_closed_form(system.anchored(net.anchors, net.positions[net.anchors]))
    sol = solve_admm(system.anchored(net.anchors, net.positions), **kw)
    assert sol.status == "optimal", sol.stop_reason
    assert _relerr(sol, ref) < 1e-6


@pytest.mark.parametrize("kw", [{}, {"penalty": "scaled", "relaxation": 1.6}])
def test_warm_start_after_measurements_change_needs_fewer_rounds(kw):
    """Measured again (another noise draw), the network restarts from the previous solution in fewer rounds.

    Fitted duals help with the uniform default (3101 -> 2801 from x alone -> 2607 with duals) and hurt
    with the small scaled penalties (3917 -> 2123 -> 2550): their duals scale with 1 / rho.
    """
    net = random_network(80, n_anchors=8, degree=10, sensors="relative_position", seed=4)

    def anchored(seed):
        sysm = build_system(Problem(net, noise={"relative_position": 0.05}, seed=seed)).system
        return sysm.anchored(net.anchors, net.positions[net.anchors])

    kw = {"tolerance": 1e-7, **kw}
    old = solve_admm(anchored(0), **kw)
    new = anchored(1)  # the same network measured again: other noise, another minimizer
    ref = solve_closed_form(new)
    cold = solve_admm(new, **kw)
    warm_x = solve_admm(new, initial=old.positions, **kw)
    warm = solve_admm(new, initial=old.positions, dual_start="fitted", **kw)
    for sol in (cold, warm_x, warm):
        assert sol.status == "optimal"
        assert _relerr(sol, ref) < 1e-6
    assert warm_x.iterations < 0.95 * cold.iterations and warm.iterations < 0.9 * cold.iterations
    if not kw.get("penalty"):
        assert warm.iterations < warm_x.iterations
    assert warm.info["dual_start"] == "fitted" and cold.info["dual_start"] == "zero"


def test_fitted_duals_at_the_minimizer_are_a_fixed_point():
    system, anchors, pos = block_system(7)
    anchored = system.anchored(anchors, pos[anchors])
    for kw in ({}, {"penalty": "scaled", "relaxation": 1.5}):
        sol = solve_admm(anchored, initial=pos, dual_start="fitted", max_iterations=5, tolerance=0, **kw)
        np.testing.assert_allclose(sol.positions, pos, rtol=0, atol=1e-9 * np.abs(pos).max())


@pytest.mark.parametrize("kw, match", [({"relaxation": 2.0}, "relaxation"), ({"penalty": "local"}, "penalty"),
                                       ({"dual_start": "warm"}, "dual_start"), ({"form": "nodes"}, "form"),
                                       ({"form": "nodes", "penalty": "scaled", "adaptive": True}, "form")])
def test_bad_new_settings(kw, match):
    net = random_network(20, n_anchors=6, degree=8, sensors="relative_position", seed=0)
    anchored = build_system(Problem(net)).system.anchored(net.anchors, net.positions[net.anchors])
    with pytest.raises(InputError, match=match):
        solve_admm(anchored, **kw)

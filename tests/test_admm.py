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

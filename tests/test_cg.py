"""Neighbour-only preconditioned conjugate gradients (issue 16, item 1)."""

from __future__ import annotations

import numpy as np
import pytest
from known_answers import PROBLEMS

import optloc
from optloc.distributed import solve_chebyshev
from optloc.distributed.cg import block_jacobi, solve_cg
from optloc.exceptions import InputError
from optloc.generators import random_network


@pytest.fixture(scope="module")
def noisy():
    net = random_network(200, n_anchors=6, degree=12, sensors="relative_position", seed=2)
    asm = optloc.build_system(optloc.Problem(net, noise={"relative_position": 0.05}, seed=3))
    return net, asm.anchored, optloc.solve_closed_form(asm.anchored)


def test_reaches_the_noisy_closed_form_and_counts_its_reductions(noisy):
    net, anchored, ref = noisy
    sol = solve_cg(anchored, tolerance=1e-10)
    assert sol.status == "optimal"
    scale = np.abs(net.positions).max()
    np.testing.assert_allclose(sol.positions, ref.positions, atol=1e-8 * scale)  # the same least-squares point
    info = sol.info
    assert info["reductions"] == 1 + 2 * sol.iterations + 0 * info["restarts"]  # r^T z at start, two a step
    from optloc.distributed.base import NeighbourStructure

    per = NeighbourStructure(anchored).reduction_cost()
    assert info["rounds"] >= info["reductions"] * per.rounds  # every global sum is paid for in rounds


def test_block_jacobi_needs_fewer_steps_than_none_and_than_chebyshev(noisy):
    _, anchored, _ = noisy
    bj = solve_cg(anchored, tolerance=1e-9)
    plain = solve_cg(anchored, preconditioner="none", tolerance=1e-9)
    cheb = solve_chebyshev(anchored, tolerance=1e-9)
    assert bj.status == plain.status == "optimal"
    assert bj.iterations < plain.iterations < cheb.iterations


def test_block_jacobi_is_each_nodes_own_block(noisy):
    _, anchored, _ = noisy  # relative positions: a scalar system, K_ff's diagonal
    inv = block_jacobi(anchored)
    np.testing.assert_allclose(inv * anchored.partition.K_ff.diagonal(), 1.0)
    prob = optloc.load_problem(PROBLEMS / "wu_gravity_20.json")  # gravity rows: 3 x 3 blocks of M_ff
    net = prob.network
    mixed = optloc.build_system(prob).anchored
    assert not mixed.system.is_scalar
    inv = block_jacobi(mixed)
    m = mixed.partition.M_ff.toarray()
    for i in range(inv.shape[0]):
        np.testing.assert_allclose(inv[i] @ m[3 * i:3 * i + 3, 3 * i:3 * i + 3], np.eye(3), atol=1e-10)
    sol = solve_cg(mixed, tolerance=1e-10)
    ref = optloc.solve_closed_form(mixed)
    np.testing.assert_allclose(sol.positions, ref.positions, atol=1e-7 * np.abs(net.positions).max())


def test_bad_options():
    net = random_network(20, sensors="relative_position", seed=0)
    anchored = optloc.build_system(optloc.Problem(net)).anchored
    with pytest.raises(InputError, match="preconditioner"):
        solve_cg(anchored, preconditioner="ilu")

"""Sequential localization (fang2020 Algorithm 4): exactness, order, modes, unreached nodes."""


import numpy as np
import pytest
from known_answers import PROBLEMS

from optloc import Problem, build_system, load_problem, random_network, solve_closed_form
from optloc.constraints import ConstraintBatch
from optloc.distributed.sequential import sequential_localization
from optloc.exceptions import InputError
from optloc.system import ConstraintSystem


@pytest.fixture(scope="module")
def dense_anchors():
    """A random mixed network with 20 anchors among 80 nodes: reachable sequentially."""
    return Problem(random_network(60, n_anchors=20, seed=1, localizable=False))


@pytest.mark.parametrize("mode, rule", [("nullspace", "eliminate"), ("combinations", "eliminate"),
                                        ("combinations", "single")])
def test_agrees_with_the_closed_form_without_noise(dense_anchors, mode, rule):
    net = dense_anchors.network
    system = build_system(dense_anchors, displacement={"mode": mode}).system
    ref = solve_closed_form(system.anchored(net.anchors, net.positions[net.anchors]))
    sol = sequential_localization(system.anchored(net.anchors, net.positions[net.anchors]), rule=rule,
                                  truth=net.positions)
    assert sol.status == "optimal" and sol.unlocalizable == []
    np.testing.assert_allclose(sol.positions, ref.positions, atol=1e-6)
    np.testing.assert_allclose(sol.positions, net.positions, atol=1e-6)
    order = sol.info["order"]
    assert sorted(lab for lab, _, _ in order) == sorted(net.labels[i] for i in sol.free)
    rounds = [r for _, r, _ in order]
    assert rounds == sorted(rounds) and rounds[-1] == sol.info["rounds"] == len(sol.history) - 1
    assert sol.info["errors"][-1] < 1e-6 and sol.info["messages"] > 0


def test_elimination_reaches_more_than_single_constraints(dense_anchors):
    net = dense_anchors.network
    system = build_system(dense_anchors).system  # compact null-space constraints
    single = sequential_localization(system.anchored(net.anchors, net.positions), rule="single")
    elim = sequential_localization(system.anchored(net.anchors, net.positions), rule="eliminate")
    assert single.info["n_localized"] < elim.info["n_localized"] == net.n - 20
    assert set(elim.unlocalizable) <= set(single.unlocalizable)
    assert single.status == "partial" and "never reached" in single.stop_reason


def test_equations_of_algorithm_4():
    """(47) own five-node constraint, (48) a neighbour's, (62) coplanar four-node, (64) colinear three-node."""
    pos = np.array([[0.0, 0, 0], [4, 0, 0], [0, 4, 0], [0, 0, 4],  # anchors 0-3
                    [1, 1, 1],        # 4 = (p0 + p1 + p2 + p3) / 4                       (47), owner 4
                    [1.6, 1.6, 0],    # 5 = 0.2 p0 + 0.4 p1 + 0.4 p2, coplanar with 0, 1, 2 (62)
                    [2, 0, 0],        # 6 = (p0 + p1) / 2, colinear                         (64)
                    [-1, -1, -1]])    # 7: in node 0's constraint 4 e_07 + e_01 + e_02 + e_03 = 0 (48)
    system = ConstraintSystem([
        ConstraintBatch([[4, 0, 1, 2, 3]], weights=[[-1.0, 0.25, 0.25, 0.25, 0.25]], owner=[4]),
        ConstraintBatch([[5, 0, 1, 2]], weights=[[-1.0, 0.2, 0.4, 0.4]], owner=[5]),
        ConstraintBatch([[6, 0, 1]], weights=[[-1.0, 0.5, 0.5]], owner=[6]),
        ConstraintBatch([[0, 7, 1, 2, 3]], weights=[[-7.0, 4.0, 1.0, 1.0, 1.0]], owner=[0]),
    ], 8)
    assert np.abs(system.residuals(pos)).max() < 1e-12
    sol = sequential_localization(system.anchored([0, 1, 2, 3], pos[:4]), rule="single")
    got = {lab: how for lab, _, how in sol.info["order"]}
    assert got == {4: "(47)", 5: "(62)", 6: "(64)", 7: "(48)"}
    np.testing.assert_allclose(sol.positions, pos, atol=1e-12)
    # a zero weight on the node itself (mu_ji = 0 in (48)) pins nothing: Algorithm 4 line 11
    zero = ConstraintSystem([ConstraintBatch([[0, 7, 1, 2]], weights=[[-1.0, 0.0, 0.5, 0.5]], owner=[0])], 8)
    assert 7 in sequential_localization(zero.anchored([0, 1, 2, 3], pos[:4]), rule="single").unlocalizable


def test_chain_is_localized_in_order():
    """Theorem 3-style chain: each node needs the one before it."""
    b = ConstraintBatch([[0, 1, 2], [1, 2, 3], [2, 3, 4]], weights=[[1.0, -2.0, 1.0]] * 3)
    truth = np.arange(5.0)[:, None] * np.array([1.0, 2.0, 3.0])
    sol = sequential_localization(ConstraintSystem([b], 5).anchored([0, 1], truth[:2]), truth=truth)
    assert [(lab, r) for lab, r, _ in sol.info["order"]] == [(2, 1), (3, 2), (4, 3)]
    np.testing.assert_allclose(sol.positions, truth, atol=1e-12)
    assert len(sol.info["errors"]) == 3 and sol.info["errors"][-1] < 1e-12


def test_nodes_never_reached_are_reported():
    # 3 and 4 share one constraint with anchor 0: one equation cannot pin two nodes
    b1 = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    b2 = ConstraintBatch([[0, 3, 4]], weights=[[1.0, -2.0, 1.0]])
    truth = np.array([[0.0, 0, 0], [1, 1, 1], [2, 2, 2], [5, 0, 0], [10, 0, 0]])
    sol = sequential_localization(ConstraintSystem([b1, b2], 5).anchored([0, 1], truth[:2]))
    assert sol.status == "partial" and sol.unlocalizable == [3, 4]
    assert np.isnan(sol.positions[[3, 4]]).all() and np.allclose(sol.positions[2], [2, 2, 2])


def test_tetrahedral_network_fig2():
    """chen2022 Fig. 2: two anchors; elimination over the three tetrahedra localizes 3, 4, 6, then 5."""
    problem = load_problem(PROBLEMS / "chen2022_fig2.json")
    system = build_system(problem).system
    net = problem.network
    sol = sequential_localization(system.anchored(net.anchors, net.positions))
    assert [(lab, r) for lab, r, _ in sol.info["order"]] == [(3, 1), (4, 1), (6, 1), (5, 2)]
    np.testing.assert_allclose(sol.positions, net.positions, atol=1e-9)
    # one tetrahedron at a time (the literal rule) never has three localized vertices here
    single = sequential_localization(system.anchored(net.anchors, net.positions), rule="single")
    assert single.unlocalizable == [3, 4, 5, 6]


def test_noisy_measurements_give_finite_estimates():
    problem = Problem(random_network(40, n_anchors=16, seed=3, localizable=False), noise={"relative_position": 0.01,
                                                                         "distance": 0.01, "bearing": 0.001,
                                                                         "angle": 0.001, "ratio": 0.001}, seed=3)
    system = build_system(problem).system
    net = problem.network
    sol = sequential_localization(system.anchored(net.anchors, net.positions), truth=net.positions)
    located = np.isfinite(sol.positions).all(axis=1)
    assert located[sol.free].sum() == sol.info["n_localized"] > 0
    assert np.median(sol.errors(net.positions)[located[sol.free]]) < 5.0  # on a cube of side 100


def test_bad_arguments():
    b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    system = ConstraintSystem([b], 3)
    with pytest.raises(InputError, match="rule: expected one of"):
        sequential_localization(system.anchored([0, 2], np.zeros((2, 3))), rule="greedy")
    with pytest.raises(InputError, match="tol"):
        sequential_localization(system.anchored([0, 2], np.zeros((2, 3))), rank_tolerance=2.0)
    with pytest.raises(InputError, match="expected 2 rows"):
        sequential_localization(system.anchored([0, 2], np.zeros((1, 3))))

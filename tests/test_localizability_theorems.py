"""The papers' rank conditions: fang2020 rigidity (rows (11), (12)), chen2022 R_A and K_A, wu NS-1/NS-2/H."""


import networkx as nx
import numpy as np
import pytest
from known_answers import PROBLEMS
from numpy.testing import assert_allclose

from optloc import ConstraintBatch, ConstraintSystem, build_system, load_problem
from optloc.constraints.tetrahedral import tetrahedral_blocks
from optloc.localizability import (
    check_localizability,
    ns2_test,
    rigidity_test,
    tetrahedral_test,
    two_reachable,
)
from optloc.localizability.reachability import gravity_graph, h_test
from optloc.localizability.rigidity import ORDERED_TRIPLES, anchor_triangles, angle_rows, angle_weights, rigidity_matrix
from optloc.localizability.theorems import K_A

K4 = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]  # a1..a4 mutual neighbours (Assumption 1)


# --------------------------------------------------------------- rows (12)
def test_angle_rows_are_the_printed_gradient_12_and_vanish_on_p():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(3, 3))
    w = angle_weights(p, [[0, 1, 2]])[0]
    rows = angle_rows(p, [[0, 1, 2]], 3, normalize=False).toarray()
    # (12) for constraint (1): vertices i=0, j=1, k=2, parameters w_ik, w_ki
    wik, wki = w[0]
    pi, pj, pk = p
    printed = np.concatenate([2 * wik * pi + (wki - wik) * pj - (wik + wki) * pk,
                              (wki - wik) * pi + (wik - wki) * pk,
                              -(wik + wki) * pi + (wik - wki) * pj + 2 * wki * pk])
    assert_allclose(rows[0], printed, atol=1e-12)
    # every row is the gradient of its angle function (central differences)
    def g(x, c):
        x = x.reshape(3, 3)
        a, b, cc = ORDERED_TRIPLES[c]
        return w[c, 0] * (x[b] - x[a]) @ (x[cc] - x[a]) + w[c, 1] * (x[a] - x[b]) @ (x[cc] - x[b])
    for c in range(3):
        assert abs(g(p.ravel(), c)) < 1e-12  # (1)-(3) hold with the w of (5)
        num = [(g(p.ravel() + 1e-6 * e, c) - g(p.ravel() - 1e-6 * e, c)) / 2e-6 for e in np.eye(9)]
        assert_allclose(rows[c], num, atol=1e-7)
    assert_allclose(rows @ p.ravel(), 0, atol=1e-12)  # (13)


def test_one_row_per_triangle_cannot_make_a_triangle_rigid():
    p = np.array([[0.0, 0, 0], [3, 0, 0], [1, 2, 0.5]])
    rows = angle_rows(p, [[0, 1, 2]], 3).toarray()
    assert np.linalg.matrix_rank(rows) == 2          # (1)-(3): the triangle's two shape freedoms
    assert np.linalg.matrix_rank(rows[:1]) == 1      # (6) read literally: one row per triangle
    assert 9 - np.linalg.matrix_rank(rows) == 7      # rigid: only the 7 similarities remain
    assert 9 - np.linalg.matrix_rank(rows[:1]) == 8  # one row: a non-trivial motion is left


def test_lemma2_trivial_motions_and_affine_invariance_of_displacement_rows():
    prob = load_problem(PROBLEMS / "fang2020_fig4.json")
    s = build_system(prob).system
    p = prob.network.positions
    r = rigidity_matrix(s, p, anchor_triangles(K4, range(4))).toarray()
    skew = np.array([[0, -1, 2], [1, 0, -3], [-2, 3, 0.0]])
    for motion in (np.tile([1.0, 2, 3], 7), (p @ skew.T).ravel(), p.ravel()):  # translation, rotation, scaling
        assert_allclose(r @ motion, 0, atol=1e-10)
    shear = (p @ np.array([[1, 0, 0], [0, 1, 0], [0.5, 0, 1.0]]).T).ravel()  # affine, not a similarity
    disp = s.R.toarray()
    assert_allclose(disp @ shear, 0, atol=1e-10)     # displacement rows (11): affine-invariant
    assert np.abs(r @ shear).max() > 1e-3           # the anchor angle rows (12) are not


# --------------------------------------------------------------- Theorem 2 and Fig. 4 + a5
def _fig4_system():
    prob = load_problem(PROBLEMS / "fang2020_fig4.json")
    s = build_system(prob).system
    return prob.network, s


def test_fig4_with_anchor_triangles_is_infinitesimally_rigid():
    net, s = _fig4_system()
    t = rigidity_test(s.anchored(net.anchors), positions=net.positions, edges=np.r_[net.edges, K4])
    assert t.passed and t.figures["rank"] == 3 * 7 - 7 == 14
    assert "Theorem 2 predicts localizable" in t.note
    # without anchor edges (the file lists only the constraints' edges) no angle rows exist
    t0 = rigidity_test(s.anchored(net.anchors), positions=net.positions, edges=net.edges)
    assert not t0.passed and t0.figures["anchor_triangles"] == 0


def test_fig4_plus_a5_is_localizable_but_not_infinitesimally_rigid():
    # fang2020 after Theorem 2: anchor a5 joined to a1 and a2 -> not rigid, still localizable
    net, s = _fig4_system()
    a5 = 7
    s5 = ConstraintSystem(s.batches, 8, labels=net.labels + ["a5"])
    pos = np.vstack([net.positions, [10.0, 10, 10]])
    anchors = np.r_[net.anchors, True]
    edges = np.r_[net.edges, K4, [(0, a5), (1, a5)]]
    rep = check_localizability(s5.anchored(anchors), positions=pos, tests=["rank", "rigidity"],
                               triangles=anchor_triangles(edges, anchors))
    assert rep.localizable and rep.rank == rep.expected_rank == 9
    rig = rep.tests["rigidity"]
    assert rig.passed is False
    # a5 can turn about the line a1-a2 (triangle a1 a2 a5 fixes only its shape): one motion more than 7
    assert rig.figures["nullity"] == 8 and rig.figures["rank"] == 16 < rig.figures["expected_rank"] == 17


def test_three_anchors_rigidity_fails_with_the_verdict():
    net, s = _fig4_system()
    anchors = np.array([False, True, True, True, False, False, False])  # a2, a3, a4 (all at z = 0)
    tri = anchor_triangles(K4, np.flatnonzero(anchors))
    rep = check_localizability(s.anchored(anchors), positions=net.positions, tests=["rank", "rigidity", "anchor_span"],
                               triangles=tri)
    assert not rep.localizable
    assert rep.tests["rigidity"].passed is False and rep.tests["anchor_span"].figures["affine_dimension"] == 2


# --------------------------------------------------------------- chen2022
def _tetra_system(p, tets, z_node=0):
    """Algorithm-1 blocks from true positions: Null(S) of q = p_j - p_1 (scale and Z rotation drop out)."""
    tets = np.asarray(tets)
    q = p[tets] - p[tets[:, :1]]
    return ConstraintSystem([ConstraintBatch(tets, blocks=tetrahedral_blocks(q), source="tetrahedral",
                                             owner=tets[:, z_node])], len(p))


def _chain(p):
    n = len(p)
    return [(i, i + 1, i + 2, i + 3) for i in range(n - 3)]  # chen2022 Theorem 3: consecutive tetrahedra


def test_chen2022_rank_3n_minus_6_and_K_A():
    rng = np.random.default_rng(4)
    p = rng.uniform(0, 10, (7, 3))
    s = _tetra_system(p, _chain(p))
    t = tetrahedral_test(s.anchored([0, 1]), positions=p)
    assert t.passed and t.figures["rank"] == 3 * 7 - 6 and t.figures["K_A_residual"] < 1e-12
    assert t.figures["corrected_predicts_localizable"]
    assert check_localizability(s.anchored([0, 1]), positions=p, tests=["rank"]).localizable  # Proposition 1, n_a = 2
    assert_allclose(s.R @ K_A(p), 0, atol=1e-10)  # Lemma 2: span K_A in Null(R_A)


def test_chen2022_theorem2_slip_anchors_at_one_height():
    # Theorem 2 / Proposition 1 claim L_ff nonsingular from Rank(R_A) = 3n - 6 alone; with both
    # anchors at one height the vertical scaling about that height fixes them and moves the rest
    rng = np.random.default_rng(5)
    p = rng.uniform(0, 10, (7, 3))
    p[1, 2] = p[0, 2]
    p[4, 2] = p[0, 2]  # a free node at the anchors' height is not moved by that scaling
    s = _tetra_system(p, _chain(p))
    t = tetrahedral_test(s.anchored([0, 1]), positions=p)
    assert t.passed and t.figures["paper_predicts_localizable"] and not t.figures["corrected_predicts_localizable"]
    rep = check_localizability(s.anchored([0, 1]), positions=p, tests=["rank"])
    assert not rep.localizable and rep.nullity == 1
    assert rep.unlocalizable_nodes == [2, 3, 5, 6] and set(rep.freedom.values()) == {1}


def test_chen2022_anchors_on_one_vertical_line():
    rng = np.random.default_rng(6)
    p = rng.uniform(0, 10, (7, 3))
    p[1, :2] = p[0, :2]
    s = _tetra_system(p, _chain(p))
    rep = check_localizability(s.anchored([0, 1]), positions=p, tests=["rank", "tetrahedral"])
    assert rep.tests["tetrahedral"].passed and not rep.localizable
    assert rep.nullity == 2  # similarity of the xy plane about the anchors' vertical line


# --------------------------------------------------------------- wu: NS-1, NS-2, H
def _gravity(p, in_nbrs):
    """wu's constraints from true positions: sum_j w_ij (p_j - p_i) = 0, complex xy and real z weights."""
    xy_nodes, xy_blocks, z_nodes, z_blocks = [], [], [], []
    for i, js in in_nbrs.items():
        r = (p[js, 0] - p[i, 0]) + 1j * (p[js, 1] - p[i, 1])
        w = np.ones(len(js), complex)
        w[-1] = -r[:-1].sum() / r[-1]
        blk = np.zeros((len(js) + 1, 2, 3))
        blk[1:, 0, 0], blk[1:, 0, 1], blk[1:, 1, 0], blk[1:, 1, 1] = w.real, -w.imag, w.imag, w.real
        blk[0] = -blk[1:].sum(axis=0)
        dz = p[js, 2] - p[i, 2]
        wz = np.ones(len(js))
        wz[-1] = -dz[:-1].sum() / dz[-1]
        bz = np.zeros((len(js) + 1, 1, 3))
        bz[1:, 0, 2] = wz
        bz[0] = -bz[1:].sum(axis=0)
        xy_nodes.append([i] + list(js)), xy_blocks.append(blk), z_nodes.append([i] + list(js)), z_blocks.append(bz)
    batches = []
    for nodes, blocks, src in ((xy_nodes, xy_blocks, "gravity_xy"), (z_nodes, z_blocks, "gravity_z")):
        for nd, bl in zip(nodes, blocks):
            batches.append(ConstraintBatch([nd], blocks=[bl], source=src, owner=[nd[0]]))
    return ConstraintSystem(batches, len(p))


@pytest.mark.parametrize("x_in, ok", [((3, 0), True), ((3, 5), False)])
def test_wu_ns2_and_h_flip_together(x_in, ok):
    # anchors 0, 1; v=3 measures both; node 4 measures (v, 0); x=2 and y=5: x measures x_in
    rng = np.random.default_rng(9)
    p = rng.uniform(0, 10, (6, 3))
    in_nbrs = {3: [0, 1], 4: [3, 0], 2: list(x_in), 5: [3, 2]}
    s = _gravity(p, in_nbrs)
    rep = check_localizability(s.anchored([0, 1]), positions=p, tests=["rank", "gravity"])
    assert rep.tests["wu_ns1"].passed
    assert rep.tests["wu_ns2"].passed is ok and rep.tests["wu_H"].passed is ok
    assert rep.localizable is ok
    if not ok:
        # 2 and 5 are reachable only through 3: they turn, scale (xy) and scale (z) about node 3
        assert rep.tests["wu_ns2"].nodes == [2, 5] and rep.unlocalizable_nodes == [2, 5]
        assert rep.nullity == 3 and rep.tests["wu_H"].figures["H_rank"] == 6


def test_wu_one_anchor_fails_ns1_and_ns2():
    rng = np.random.default_rng(10)
    p = rng.uniform(0, 10, (4, 3))
    s = _gravity(p, {2: [0, 1], 3: [1, 2]})
    rep = check_localizability(s.anchored([1]), positions=p, tests=["rank", "gravity"])
    assert not rep.tests["wu_ns1"].passed and not rep.tests["wu_ns2"].passed and not rep.localizable


def test_two_reachability_on_undirected_graphs_and_gravity_graph():
    g = nx.path_graph(4)  # 0 - 1 - 2 - 3, anchors 0 and 3: every inner node has two disjoint routes
    assert all(two_reachable(g, [0, 3]).values())
    g.add_edge(2, 4)
    r = two_reachable(g, [0, 3])
    assert r[4] is False and r[1] and r[2]
    s = _gravity(np.random.default_rng(1).uniform(0, 1, (4, 3)), {2: [0, 1], 3: [1, 2]})
    assert sorted(gravity_graph(s).edges) == [(0, 2), (1, 2), (1, 3), (2, 3)]
    assert ns2_test(gravity_graph(s), [0, 1]).passed
    assert h_test(s.anchored([0, 1])).passed

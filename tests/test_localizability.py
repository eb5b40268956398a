"""Localizability verdicts: bundled problems, anchors and edges removed, degenerate anchors, per-node reports."""

import json

import numpy as np
import pytest
from known_answers import PROBLEMS
from numpy.testing import assert_allclose

from optloc import (
    ConstraintBatch,
    ConstraintSystem,
    InputError,
    Network,
    NotLocalizableError,
    build_system,
    check_problem,
    displacement_constraints,
    load_problem,
    random_network,
    simulate,
    solve_closed_form,
)
from optloc.linalg import rf_nullspace
from optloc.localizability import check_localizability
from optloc.solvers import localize_partial


def _system(net, seed=1):
    return ConstraintSystem(displacement_constraints(simulate(net, seed=seed)).batches, net.n, labels=net.labels)


def _with_anchors(net, anchors, positions=None):
    """The same graph, sensors and frames with another anchor set (and optionally positions)."""
    lab = net.labels
    return Network(net.positions if positions is None else positions,
                   [(lab[i], lab[j]) for i, j in net.edges.tolist()], anchors=anchors, sensors=net.sensors,
                   frames=net.frames, labels=lab, directed=net.directed)


@pytest.fixture(scope="module")
def dense_net():
    # 40 free nodes, relative-position sensors, many neighbours: well constrained
    return random_network(40, n_anchors=8, degree=14, min_degree=10, sensors="relative_position", seed=3,
                          localizable=False)


# --------------------------------------------------------------- bundled problems
@pytest.mark.parametrize("name, rank", [("fang2020_fig4", 9), ("fang2020_fig5", 69), ("random_mixed_100", 300),
                                        ("chen2022_fig2", 12)])
def test_bundled_problems_get_the_papers_verdict(name, rank):
    # fang2020: Fig. 4 and Fig. 5 "3-D localizable network"; chen2022 Sec. VI: Rank(L_ff) = 12
    rep = check_problem(PROBLEMS / f"{name}.json", tests=["rank"], solve=True)
    assert rep.localizable and rep.unlocalizable_nodes == []
    assert (rep.rank, rep.expected_rank, rep.nullity) == (rank, rank, 0)
    net = load_problem(PROBLEMS / f"{name}.json").network
    assert_allclose(rep.solution.positions[net.free], net.positions[net.free], atol=1e-6 * np.ptp(net.positions))


def test_verdict_agrees_with_closed_form(dense_net):
    s = _system(dense_net)
    for anchors in (dense_net.anchors, dense_net.anchor_indices[:3]):
        rep = check_localizability(s.anchored(anchors), tests=["rank"])
        try:
            solve_closed_form(s.anchored(anchors, dense_net.positions))
            raised = False
        except NotLocalizableError:
            raised = True
        assert rep.localizable is not raised


# --------------------------------------------------------------- removing anchors
def test_removing_anchors_flips_exactly_at_three(dense_net):
    s = _system(dense_net)
    idx = dense_net.anchor_indices
    # 8 .. 4 anchors: still spanning 3-D, localizable; 3 anchors: the affine motion
    # p -> p + v (n . (p - p_a)) fixes them and moves every node off their plane
    for k in range(8, 3, -1):
        assert check_localizability(s.anchored(idx[:k]), tests=["rank"]).localizable, k
    rep = check_localizability(s.anchored(idx[:3]), positions=dense_net.positions, tests=["rank", "anchor_span"])
    assert not rep.localizable
    assert rep.nullity == 3 and rep.rank == rep.expected_rank - 3
    assert rep.tests["anchor_span"].figures["affine_dimension"] == 2
    # the null vector of K_ff is the signed distance to the anchors' plane
    ns = rf_nullspace(s.anchored(idx[:3]))
    (_, v), = ns.pieces
    p = dense_net.positions
    normal = np.cross(p[idx[1]] - p[idx[0]], p[idx[2]] - p[idx[0]])
    dist = (p[ns.free] - p[idx[0]]) @ normal
    assert abs(np.corrcoef(v[:, 0], dist)[0, 1]) > 1 - 1e-9
    assert len(rep.unlocalizable_nodes) == ns.free.size and set(rep.freedom.values()) == {3}


def test_single_anchor_and_no_anchor(dense_net):
    s = _system(dense_net)
    rep = check_localizability(s.anchored(dense_net.anchor_indices[:1]), tests=["rank"])
    # every linear map about the anchor: K_ff null space = span{x, y, z}, nullity 9
    assert not rep.localizable and rep.nullity == 9
    assert len(rep.unlocalizable_nodes) == dense_net.n - 1
    rep0 = check_localizability(s.anchored([]), tests=["rank"])
    assert rep0.nullity == 12 and len(rep0.unlocalizable_nodes) == dense_net.n


def test_coplanar_anchors_leave_off_plane_nodes_unlocalizable():
    rng = np.random.default_rng(7)
    anchors = np.array([[0, 0, 0], [100, 0, 0], [0, 100, 0], [100, 100, 0]], float)
    in_plane = np.column_stack([rng.uniform(10, 90, (6, 2)), np.zeros(6)])
    off = rng.uniform(5, 95, (30, 3))
    pos = np.vstack([anchors, in_plane, off])
    from optloc.generators import random_geometric_edges

    net = Network(pos, random_geometric_edges(pos, 14, 10), anchors=range(4), sensors="relative_position", seed=1)
    s = _system(net)
    rep = check_localizability(s.anchored(net.anchors), positions=net.positions, tests=["rank", "anchor_span"])
    assert not rep.localizable and rep.nullity == 3
    assert sorted(rep.unlocalizable_nodes) == list(range(10, 40))  # exactly the off-plane nodes
    assert rep.tests["anchor_span"].passed is False
    sol = localize_partial(s.anchored(net.anchors, net.positions))
    assert_allclose(sol.positions[4:10], pos[4:10], atol=1e-7)  # in-plane nodes located exactly
    assert np.isnan(sol.positions[10:]).all() and sol.status == "partial"


def test_colinear_anchors():
    rng = np.random.default_rng(8)
    line = np.column_stack([np.linspace(0, 100, 4), np.zeros(4), np.zeros(4)])
    on_line = np.column_stack([[25.0, 60.0], np.zeros(2), np.zeros(2)])
    pos = np.vstack([line, on_line, rng.uniform(5, 95, (30, 3))])
    from optloc.generators import random_geometric_edges

    net = Network(pos, random_geometric_edges(pos, 14, 10), anchors=range(4), sensors="relative_position", seed=2)
    rep = check_localizability(_system(net).anchored(net.anchors), tests=["rank"])
    # linear maps fixing the x axis: K_ff null space = span{y, z}
    assert rep.nullity == 6 and sorted(rep.unlocalizable_nodes) == list(range(6, 36))


# --------------------------------------------------------------- free nodes at fault
def test_free_node_without_constraints_and_cut_off_component(dense_net):
    s = _system(dense_net)
    n = dense_net.n
    # node n: no constraint at all; nodes n+1..n+5: constraints among themselves only
    extra = ConstraintBatch([[n + 1, n + 2, n + 3], [n + 2, n + 3, n + 4], [n + 3, n + 4, n + 5],
                             [n + 1, n + 3, n + 5]], weights=[[1.0, -2, 1]] * 4, source="cut-off")
    big = ConstraintSystem(s.batches + [extra], n + 6, labels=list(range(n)) + ["iso", "c1", "c2", "c3", "c4", "c5"])
    for dense_limit in (10**6, 0):  # dense eigendecomposition and the pinned sparse path agree
        rep = check_localizability(big.anchored(np.r_[dense_net.anchors, np.zeros(6, bool)]), tests=["rank"],
                                   dense_limit=dense_limit)
        assert not rep.localizable
        assert rep.unlocalizable_nodes == ["iso", "c1", "c2", "c3", "c4", "c5"]
        assert rep.freedom["iso"] == 3
        # the isolated node: 3; the chain c1..c5 (4 collinear-type constraints on 5 nodes): 5 - 3 = 2 per axis
        assert rep.nullity == 3 + 3 * 2


def test_removing_an_edge_flips_exactly_when_a_constraint_is_lost():
    # directed: f1 measures the four anchors (one constraint), f2 measures a1, a2, a3, f1
    pos = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10], [3, 4, 2], [6, 5, 4.0]])
    lab = ["a0", "a1", "a2", "a3", "f1", "f2"]
    edges = [("a0", "f1"), ("a1", "f1"), ("a2", "f1"), ("a3", "f1"),
             ("a1", "f2"), ("a2", "f2"), ("a3", "f2"), ("f1", "f2")]
    expect = {None: [], ("f1", "f2"): ["f2"], ("a0", "f1"): ["f1", "f2"], ("a1", "f2"): ["f2"]}
    for drop, bad in expect.items():
        net = Network(pos, [e for e in edges if e != drop], anchors=lab[:4], labels=lab, directed=True,
                      sensors={"f1": "relative_position", "f2": "relative_position"}, seed=1)
        rep = check_localizability(_system(net).anchored(net.anchors), tests=["rank"])
        assert rep.unlocalizable_nodes == bad, drop


# --------------------------------------------------------------- dense vs sparse, partial solve
def test_sparse_path_matches_dense_on_a_sparse_network():
    net = random_network(300, n_anchors=8, degree=10, min_degree=6, seed=0, localizable=False)
    s = _system(net)
    dense = rf_nullspace(s.anchored(net.anchors), dense_limit=10**6)
    pinned = rf_nullspace(s.anchored(net.anchors), dense_limit=0)
    assert dense.nullity == pinned.nullity > 0
    assert (dense.freedom() == pinned.freedom()).all()
    assert pinned.method == "pinned" and pinned.stats["pinned"] > 0
    sol = localize_partial(s.anchored(net.anchors, net.positions), nullspace=pinned)
    ok = np.isfinite(sol.positions).all(axis=1)
    assert ok[net.free].sum() == (pinned.freedom() == 0).sum()
    assert_allclose(sol.positions[ok], net.positions[ok], atol=1e-6 * 100)


def test_block_system_freedom_counts_coordinates():
    # gravity-like z-only constraint: node 2's z fixed, its x, y free -> freedom 2
    b = ConstraintBatch([[0, 1, 2]], blocks=[[[[0, 0, 1.0]], [[0, 0, 1.0]], [[0, 0, -2.0]]]], source="z")
    rep = check_localizability(ConstraintSystem([b], 3).anchored([0, 1]), tests=["rank"])
    assert rep.freedom == {2: 2} and rep.rank == 1 and rep.nullity == 2


# --------------------------------------------------------------- report and input
def test_report_text_and_json(dense_net):
    s = _system(dense_net)
    rep = check_localizability(s.anchored(dense_net.anchor_indices[:3]), positions=dense_net.positions,
                               network=dense_net)
    text = str(rep)
    assert text.startswith("not localizable by these constraints: rank R_f")
    assert "degree(s) of freedom" in text and "anchor_span: no" in text
    doc = json.loads(json.dumps(rep.to_dict()))
    assert doc["localizable"] is False and doc["expected_rank"] == 3 * (dense_net.n - 3)
    assert doc["rank"] == doc["expected_rank"] - 3 and len(doc["unlocalizable_nodes"]) == dense_net.n - 3
    assert {"rank", "anchor_span", "rigidity", "tetrahedral"} <= set(doc["tests"])
    assert doc["tests"]["rank"]["passed"] is False


def test_bad_input_is_named():
    s = ConstraintSystem([ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2, 1]])], 3)
    with pytest.raises(InputError, match="tests: expected names among"):
        check_localizability(s.anchored([0]), tests=["rank", "bogus"])
    with pytest.raises(InputError, match="tolerance"):
        check_localizability(s.anchored([0]), rank_tolerance=2.0)
    with pytest.raises(InputError, match="anchors: expected a mask of length 3"):
        check_localizability(s.anchored(np.ones(4, bool)))
    with pytest.raises(InputError, match="positions: expected shape"):
        check_localizability(s.anchored([0]), positions=np.zeros((2, 3)))
    with pytest.raises(InputError, match="anchor_positions: expected 1 rows"):
        localize_partial(s.anchored([0], np.zeros((2, 3))))
    with pytest.raises(InputError, match="solve: the anchor positions are needed"):
        check_localizability(s.anchored([0]), solve=True)


def test_problem_file_errors_propagate(tmp_path):
    from optloc import ProblemFileError

    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "optloc-problem", "version": 1, "nodes": []}')
    with pytest.raises(ProblemFileError, match="nodes"):
        check_problem(bad)


def test_fig4_with_a_constraint_removed_is_not_localizable():
    prob = load_problem(PROBLEMS / "fang2020_fig4.json")
    s = build_system(prob).system
    net = prob.network
    # dropping f3's constraint (the only one on f3) leaves exactly f3 free
    batches = [b.select(np.flatnonzero((b.nodes != net.index("f3")).all(axis=1))) for b in s.batches]
    batches = [b for b in batches if b.m]  # (an empty batch does not validate: base.py reshape(0, -1))
    rep = check_localizability(ConstraintSystem(batches, net.n, labels=net.labels).anchored(net.anchors),
                               tests=["rank"])
    assert rep.unlocalizable_nodes == ["f3"] and rep.nullity == 3

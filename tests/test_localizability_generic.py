"""Graph-only verdicts, the distributed check and the assumption checks."""


import networkx as nx
import numpy as np
import pytest
from known_answers import PROBLEMS

from optloc import (
    ConstraintBatch,
    ConstraintSystem,
    InputError,
    OptlocWarning,
    build_system,
    displacement_constraints,
    load_problem,
    random_network,
    simulate,
)
from optloc.localizability import (
    check_localizability,
    chen2022_problem1,
    degree_conditions,
    distributed_check,
    fang2020_assumption1,
    fang2020_assumption2,
    fang2020_assumption3,
    generic_localizability,
)
from optloc.network import Network


# --------------------------------------------------------------- generic
def test_fig4_graph_is_not_generically_localizable():
    # "The same graph with sensor kinds": the measurement graph of Fig. 4's three constraints,
    # directed from each measured node to the node whose constraint it is (f1 measures a2, a3, a4;
    # f2 measures a3, f1; f3 measures a1, a4, f1, f2), relative-position sensors on the free nodes
    # (the kind whose constraint uses only the node's own measurements), none on the anchors.
    # Generically f1's three and f2's two relative positions are independent, so they give no
    # displacement constraint: Fig. 4 is localizable only because f1 is coplanar with a2, a3, a4
    # and f2 colinear with a3, f1.
    prob = load_problem(PROBLEMS / "fang2020_fig4.json")
    net = prob.network
    lab = net.labels
    owner = [(lab[c.nodes[0]], [lab[j] for j in c.nodes[1:]]) for b in prob.constraints for c in b]
    assert [o for o, _ in owner] == ["f1", "f2", "f3"]
    g = nx.DiGraph()
    g.add_nodes_from(lab)
    g.add_edges_from((j, i) for i, js in owner for j in js)
    sensors = {v: None if v.startswith("a") else "relative_position" for v in lab}
    rep = generic_localizability(g, sensors, ["a1", "a2", "a3", "a4"], seed=0)
    assert not rep.localizable and rep.agreement == 1.0 and rep.verdicts == [False] * 5
    assert rep.unlocalizable_nodes == ["f1", "f2", "f3"] and rep.varying_nodes == []
    assert "generically not localizable by these constraints" in str(rep)
    # the concrete realization (constraints given directly) is localizable
    s = build_system(prob).system
    assert check_localizability(s.anchored(net.anchors), tests=["rank"]).localizable
    # read undirected, every free node would also measure the free nodes that measure it (f1: five
    # neighbours, two constraints): a richer measurement graph, and generically localizable
    und = generic_localizability(g.to_undirected(), sensors, ["a1", "a2", "a3", "a4"], seed=0)
    assert und.localizable


def test_generic_verdicts_of_a_rich_graph_agree_and_are_reproducible():
    net = random_network(30, n_anchors=6, degree=12, min_degree=8, seed=2)
    a = generic_localizability(net, realizations=3, seed=11)
    b = generic_localizability(net, realizations=3, seed=11)
    assert a.localizable and a.agreement == 1.0
    assert a.ranks == b.ranks == [90] * 3 and not a.anchors_placed
    g = nx.relabel_nodes(net.graph, {k: f"n{k}" for k in range(net.n)})
    c = generic_localizability(g, "relative_position", [f"n{k}" for k in net.anchor_indices], realizations=2, seed=1)
    assert c.localizable and c.to_dict()["ranks"] == [90, 90]


def test_generic_bad_input():
    with pytest.raises(InputError, match="realizations"):
        generic_localizability(nx.complete_graph(5), "distance", [0], realizations=0)
    with pytest.raises(InputError, match="anchors"):
        generic_localizability(nx.complete_graph(5), "distance")
    with pytest.raises(TypeError, match="network_or_graph"):
        generic_localizability([(0, 1)], "distance", [0])


# --------------------------------------------------------------- distributed
@pytest.mark.parametrize("name", ["fang2020_fig4", "fang2020_fig5", "random_mixed_100", "chen2022_fig2"])
def test_distributed_agrees_with_centralized_on_bundled_problems(name):
    prob = load_problem(PROBLEMS / f"{name}.json")
    s = build_system(prob).system
    net = prob.network
    d = distributed_check(s.anchored(net.anchors), seed=0)
    assert d.converged and d.localizable and all(d.decisions.values())
    # three anchors (fewer than chen2022's problem needs is fine: drop to the first three anchors)
    anchors = net.anchor_indices[:3] if net.anchors.sum() > 3 else net.anchor_indices[:1]
    central = check_localizability(s.anchored(anchors), tests=["rank"])
    d3 = distributed_check(s.anchored(anchors), seed=1)
    assert d3.converged and d3.unlocalizable_nodes == central.unlocalizable_nodes
    assert d3.nullity == central.nullity and d3.exchanges > d3.iterations


def test_unconverged_distributed_check_gives_no_verdict():
    # a random network with soft modes near the null space: three iterations resolve nothing,
    # and the check must not call the network localizable
    net = random_network(300, n_anchors=8, degree=10, min_degree=8, seed=1)
    s = ConstraintSystem(displacement_constraints(simulate(net, seed=1)).batches, net.n)
    with pytest.warns(OptlocWarning, match="did not converge"):
        d = distributed_check(s.anchored(net.anchors), seed=0, max_iterations=3)
    assert not d.converged and not d.localizable


def test_distributed_finds_an_isolated_node_and_counts_messages():
    b = ConstraintBatch([[0, 1, 2], [1, 2, 3]], weights=[[1.0, -2, 1], [1.0, -2, 1]])
    d = distributed_check(ConstraintSystem([b], 5).anchored([0, 3]), seed=0, block_size=1)
    assert d.decisions == {1: True, 2: True, 4: False} and d.nullity == 3
    assert d.reductions >= 3 and d.exchanges >= 1
    with pytest.raises(InputError, match="positive integers"):
        distributed_check(ConstraintSystem([b], 5).anchored([0, 3]), degree=0)


# --------------------------------------------------------------- assumptions
def _fig4_with_anchor_edges():
    net = load_problem(PROBLEMS / "fang2020_fig4.json").network
    lab = net.labels
    edges = [(lab[i], lab[j]) for i, j in net.edges.tolist()] + [
        ("a1", "a2"), ("a1", "a3"), ("a1", "a4"), ("a2", "a3"), ("a2", "a4"), ("a3", "a4")]
    return Network(net.positions, edges, anchors=net.anchors, labels=lab, seed=0)


def test_fang2020_assumptions_name_the_nodes_at_fault():
    net = load_problem(PROBLEMS / "fang2020_fig4.json").network
    a1 = fang2020_assumption1(net)
    assert not a1.passed and a1.figures == {"anchors_at_fault": 4, "free_at_fault": 3, "colinearity_unchecked": 0}
    full = _fig4_with_anchor_edges()
    a1 = fang2020_assumption1(full)
    # anchors now form triangles; no free node has four mutually adjacent neighbours
    assert a1.nodes == ["f1", "f2", "f3"]
    assert fang2020_assumption2(full).passed and fang2020_assumption3(full).passed
    # f2 with its neighbours a3, f1, f3 only: make it colinear with two of them -> Assumption 3 still
    # holds (f3 is off the line); f2's degree 3 fails the displacement degree condition
    dc = degree_conditions(full)
    assert dc.nodes == ["f2"] and dc.figures["required"] == 4


def test_assumption3_colinear_free_node():
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [3, 0, 0.0]])
    net = Network(pos, [(0, 1), (0, 2), (1, 2), (3, 0), (3, 1), (3, 4), (4, 0)], anchors=[0, 1, 2], seed=0)
    assert fang2020_assumption2(net).nodes == [4]            # node 4 has two neighbours
    a3 = fang2020_assumption3(net)
    assert a3.nodes == [3, 4]                                # node 3 is colinear with 0, 1, 4


def test_chen2022_problem1_z_aware_nodes():
    prob = load_problem(PROBLEMS / "chen2022_fig2.json")
    s = build_system(prob).system
    net = prob.network
    assert chen2022_problem1(net, s).passed
    blind = Network(net.positions, [(net.labels[i], net.labels[j]) for i, j in net.edges.tolist()],
                    anchors=net.anchors, labels=net.labels, seed=0)  # nobody knows Z
    r = chen2022_problem1(blind, s)
    assert not r.passed and r.figures["without_z_node"] == 3 and len(r.nodes) == 6
    rep = check_localizability(s.anchored(net.anchors), network=net)
    assert "chen2022_problem1" in rep.assumptions and rep.assumptions["degree_conditions"].figures["required"] == 3

"""optloc check FILE --generic: a verdict for a bare graph (problem file without positions, GraphML, edge list)."""

from __future__ import annotations

import json

import networkx as nx
import pytest
from cli_helpers import assert_bad_input, run
from known_answers import PROBLEMS


def test_a_problem_file_with_null_free_positions(tmp_path, capsys):
    doc = json.loads((PROBLEMS / "fang2020_fig5.json").read_text())
    for nd in doc["nodes"]:
        if not nd.get("anchor"):
            nd["position"] = None
    (tmp_path / "bare.json").write_text(json.dumps(doc))
    rc, out, _ = run(capsys, "check", str(tmp_path / "bare.json"), "--generic", "--json")
    rep = json.loads(out)
    assert rc == 0 and rep["localizable"] and rep["unlocalizable_nodes"] == [] and not rep["anchors_placed"]
    # without an edge the Fig. 5 graph loses node 17 (tests/test_notebooks.py, localizability notebook)
    doc["edges"] = [e for e in doc["edges"] if sorted(map(str, e)) != ["17", "8"]]
    (tmp_path / "cut.json").write_text(json.dumps(doc))
    rc, out, _ = run(capsys, "check", str(tmp_path / "cut.json"), "--generic")
    assert rc == 1 and "unlocalizable: [17]" in out


def test_an_edge_list_and_graphml_with_anchors_placed_at_random(tmp_path, capsys):
    g = nx.complete_graph(7)
    g = nx.relabel_nodes(g, {i: f"n{i}" for i in g})
    nx.write_edgelist(g, tmp_path / "g.edgelist", data=False)
    rc, out, _ = run(capsys, "check", str(tmp_path / "g.edgelist"), "--generic", "--anchors", "n0,n1,n2,n3",
                     "--sensors", "relative_position", "--json")
    rep = json.loads(out)
    assert rc == 0 and rep["localizable"] and rep["anchors_placed"]
    leaf = g.copy()
    leaf.add_edge("n6", "n7")  # n7 seen only by n6's bearing: its distance along the ray is free
    for v in leaf:
        leaf.nodes[v]["sensor"] = {"n6": "bearing", "n7": "distance"}.get(v, "relative_position")
        leaf.nodes[v]["anchor"] = v in ("n0", "n1", "n2", "n3")
    nx.write_graphml(leaf, tmp_path / "leaf.graphml")
    rc, out, _ = run(capsys, "check", str(tmp_path / "leaf.graphml"), "--generic", "--json")
    assert rc == 1 and json.loads(out)["unlocalizable_nodes"] == ["n7"]


@pytest.mark.parametrize("extra, content, match", [
    (["--anchors", "n0,zz"], "n0 n1\nn1 n2\n", "unknown node id 'zz'"),
    ([], "n0 n1\nn1 n2\n", "no anchors"),
    (["--anchors", "n0", "--sensors", "sonar"], "n0 n1\n", "--sensors"),
    (["--anchors", "n0", "--realizations", "0"], "n0 n1\n", "--realizations"),
])
def test_bad_graph_input_is_one_clean_line(tmp_path, capsys, extra, content, match):
    (tmp_path / "g.edgelist").write_text(content)
    assert_bad_input(*run(capsys, "check", str(tmp_path / "g.edgelist"), "--generic", *extra), match)


def test_graph_options_without_generic_and_plot_with_it(tmp_path, capsys):
    fig4 = str(PROBLEMS / "fang2020_fig4.json")
    assert_bad_input(*run(capsys, "check", fig4, "--anchors", "a1"), "only with --generic")
    assert_bad_input(*run(capsys, "check", fig4, "--generic", "--sensors", "distance"), "apply to graph files")
    assert_bad_input(*run(capsys, "check", fig4, "--generic", "--plot", str(tmp_path / "x.png")), "not with --generic")
    (tmp_path / "bad.graphml").write_text("<graphml><node")
    assert_bad_input(*run(capsys, "check", str(tmp_path / "bad.graphml"), "--generic"), "not a readable GraphML")

"""Bad input: every kind gets an OptlocError subclass naming the node or field."""

import json
import subprocess
import sys

import numpy as np
import pytest
from known_answers import PROBLEMS

from optloc import (
    CollocatedNodesError,
    ConstraintBatch,
    ConstraintError,
    InputError,
    MeasurementError,
    Measurements,
    Network,
    ProblemFileError,
    from_networkx,
    load_problem,
    localize,
    save_problem,
    to_networkx,
)
from optloc.io import Problem, problem_from_dict, problem_to_dict


def base_doc():
    return json.loads((PROBLEMS / "fang2020_fig4.json").read_text())


def test_collocated_nodes():
    with pytest.raises(CollocatedNodesError, match="'b'.*'c'|'c'.*'b'"):
        Network([[0, 0, 0], [1, 0, 0], [1, 0, 0]], [], anchors=["a"], labels=["a", "b", "c"])


def test_nan_position_names_node():
    with pytest.raises(InputError, match="'z'"):
        Network([[0, 0, 0], [np.inf, 0, 0]], [], anchors=[0], labels=["y", "z"])


def test_unknown_node_and_self_loop():
    with pytest.raises(InputError, match="unknown node id 7"):
        Network(np.eye(3), [(0, 7)], anchors=[0])
    with pytest.raises(InputError, match="self-loop"):
        Network(np.eye(3), [(1, 1)], anchors=[0])


def test_non_rotation_frame():
    frames = np.stack([np.eye(3)] * 3)
    frames[2] = np.diag([1, 1, -1])
    with pytest.raises(InputError, match="frame of node 2"):
        Network(np.eye(3), [(0, 1)], anchors=[0], frames=frames)


def test_anchor_without_position():
    with pytest.raises(InputError, match="anchor 'a' has no position"):
        Network([[np.nan] * 3, [0, 0, 0]], [], anchors=["a"], labels=["a", "b"])


@pytest.mark.parametrize(
    "record, match",
    [
        ({"kind": "distance", "at": 0, "to": 2, "value": 1.0}, "not a neighbour"),
        ({"kind": "distance", "at": 0, "to": 1, "value": float("nan")}, "NaN"),
        ({"kind": "distance", "at": 0, "to": 1, "value": -1.0}, "positive"),
        ({"kind": "bearing", "at": 0, "to": 1, "value": [0, 0, 1]}, "sensor"),
        ({"kind": "distance", "at": 0, "to": 9, "value": 1.0}, "unknown node id 9"),
        ({"kind": "angle", "at": 1, "between": [0, 0], "value": 1.0}, "same node"),
        ({"kind": "speed", "at": 0, "to": 1, "value": 1.0}, "kind"),
        ({"kind": "distance", "at": 0, "value": 1.0}, "missing field 'to'"),
    ],
)
def test_bad_measurement_records(record, match):
    net = Network(np.eye(3), [(0, 1), (1, 2)], anchors=[0], sensors=["distance", "angle", "angle"], seed=0)
    with pytest.raises(MeasurementError, match=match):
        Measurements.from_records(net, [record])


def test_duplicate_measurement():
    net = Network(np.eye(3), [(0, 1)], anchors=[0], sensors="distance", seed=0)
    rec = {"kind": "distance", "at": 0, "to": 1, "value": 1.0}
    with pytest.raises(MeasurementError, match="duplicate"):
        Measurements.from_records(net, [rec, rec])


def test_constraint_weights_must_sum_to_zero():
    with pytest.raises(ConstraintError, match="sum to zero"):
        ConstraintBatch([[0, 1]], weights=[[1.0, 1.0]])
    with pytest.raises(ConstraintError, match="NaN"):
        ConstraintBatch([[0, 1]], weights=[[np.nan, 1.0]])
    with pytest.raises(ConstraintError, match="twice"):
        ConstraintBatch([[0, 0]], weights=[[1.0, -1.0]])
    with pytest.raises(ConstraintError, match=r"weights must have shape \(1, 2\)"):
        ConstraintBatch([[0, 1]], weights=[[1.0, -1.0, 0.0]])


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda d: d.update(format="other"), "format"),
        (lambda d: d["nodes"][0].update(position=[0, 0]), r"nodes\[0\].position"),
        (lambda d: d["nodes"][1].update(frame=[[2, 0, 0], [0, 1, 0], [0, 0, 1]]), "frame"),
        (lambda d: d["nodes"][2].update(sensor="sonar"), r"nodes\[2\].sensor"),
        (lambda d: d["edges"].append(["a1", "zz"]), r"edges\[9\]"),
        (lambda d: d["edges"].append(["a1", "a1"]), "self-loop"),
        (lambda d: d["constraints"][0].update(weights=[1, 1, 1, 1]), r"constraints\[0\]"),
        (lambda d: d.update(noise={"distance": -1}), "noise.distance"),
        (lambda d: d["nodes"][1].update(id="a1"), "duplicate node id"),
        (lambda d: d.update(colour="red"), "unknown field"),
    ],
)
def test_bad_problem_files(mutate, match):
    doc = base_doc()
    mutate(doc)
    with pytest.raises(ProblemFileError, match=match):
        problem_from_dict(doc)


def test_round_trips(tmp_path):
    prob = load_problem(PROBLEMS / "fang2020_fig5.json")
    loc = localize(prob)
    prob.measurements = loc.measurements
    save_problem(prob, tmp_path / "p.json")
    again = load_problem(tmp_path / "p.json")
    assert again.network.labels == prob.network.labels
    assert len(again.measurements) == len(prob.measurements)
    loc2 = localize(again)
    np.testing.assert_allclose(loc2.solution.positions, loc.solution.positions, atol=1e-9)
    net2 = from_networkx(to_networkx(prob.network))
    np.testing.assert_array_equal(net2.edges, prob.network.edges)
    np.testing.assert_allclose(net2.frames, prob.network.frames)


def test_real_data_without_free_positions(tmp_path):
    prob = load_problem(PROBLEMS / "fang2020_fig5.json")
    meas = localize(prob).measurements
    doc = problem_to_dict(prob)
    doc["measurements"] = meas.to_records()
    for nd in doc["nodes"]:
        if not nd["anchor"]:
            nd["position"] = None
    path = tmp_path / "real.json"
    path.write_text(json.dumps(doc))
    out = subprocess.run([sys.executable, "-m", "optloc.cli", "solve", str(path), "--json"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["rmse"] is None
    truth = prob.network.positions
    for k, lab in enumerate(prob.network.labels):
        if not prob.network.anchors[k]:
            np.testing.assert_allclose(res["estimates"][str(lab)], truth[k], atol=1e-8)


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "optloc.cli", *args], capture_output=True, text=True)


def test_cli_exit_codes(tmp_path):
    ok = run_cli("solve", str(PROBLEMS / "fang2020_fig5.json"), "--json")
    assert ok.returncode == 0
    doc = json.loads(ok.stdout)
    assert len(doc["estimates"]) == 23 and doc["rmse"] < 1e-8 and doc["unlocalizable_nodes"] == []
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    r = run_cli("solve", str(bad))
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    d = base_doc()
    d["constraints"] = d["constraints"][:2]  # f3 loses its only constraint
    p = tmp_path / "unloc.json"
    p.write_text(json.dumps(d))
    r = run_cli("solve", str(p))
    assert r.returncode == 1 and "'f3'" in r.stderr and r.stdout == ""


def test_empty_batch_is_valid():
    from optloc.constraints import ConstraintBatch

    b = ConstraintBatch(np.zeros((0, 3), int), weights=np.zeros((0, 3)))
    assert b.m == 0 and len(b) == 0


@pytest.mark.parametrize("solver", ["closed_form", "gradient"])
def test_anchor_positions_one_row_per_anchor(solver):
    from optloc import ConstraintSystem
    from optloc.constraints import ConstraintBatch
    from optloc.distributed import gradient_descent
    from optloc.solvers import solve_closed_form

    system = ConstraintSystem([ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])], 3)
    fn = solve_closed_form if solver == "closed_form" else gradient_descent
    with pytest.raises(InputError, match=r"anchor_positions: expected 2 rows \(one per anchor\), got 1"):
        fn(system.anchored([0, 2], [[0.0, 0.0, 0.0]]))


def test_hidden_truth_file_reads_as_real_data_and_the_truth_file_restores_it(tmp_path):
    from optloc.generators import random_network
    from optloc.io import truth_from_dict, truth_to_dict
    from optloc.measurements import simulate

    net = random_network(30, n_anchors=5, degree=10, sensors="mixed", seed=7, localizable=False)
    prob = Problem(net, simulate(net, {"distance": 0.01, "bearing": 0.01}, seed=8))
    save_problem(prob, tmp_path / "real.json", hide_truth=True)
    real = load_problem(tmp_path / "real.json")
    free = real.network.free
    assert np.isnan(real.network.positions[free]).all()
    assert np.array_equal(real.network.positions[net.anchors], net.positions[net.anchors])
    assert real.measurements.to_records() == prob.measurements.to_records()
    pos, frames = truth_from_dict(json.loads(json.dumps(truth_to_dict(net))), real.network)
    np.testing.assert_array_equal(pos, net.positions)
    np.testing.assert_array_equal(frames, net.frames)
    with pytest.raises(InputError, match="measurement records"):
        problem_to_dict(Problem(net), hide_truth=True)
    with pytest.raises(ProblemFileError, match="unknown node id"):
        truth_from_dict({"format": "optloc-truth", "positions": {"nope": [0, 0, 0]}}, real.network)

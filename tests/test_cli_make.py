"""``optloc generate`` and ``optloc simulate``: the files they write, their one-line errors, and the pipe."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from cli_helpers import assert_bad_input, run
from known_answers import PROBLEMS

import optloc.generators
from optloc.cli import main
from optloc.generators import random_network
from optloc.io import load_problem, truth_from_dict
from optloc.measurements import NOISE_KINDS


@pytest.fixture(scope="module")
def net_file(tmp_path_factory):
    """A generated localizable network of 30 free nodes, mixed kinds (no records)."""
    path = tmp_path_factory.mktemp("gen") / "net.json"
    assert main(["generate", "--nodes", "30", "--seed", "1", "-o", str(path), "--quiet"]) == 0
    return path


# ------------------------------------------------------------------ generate
def test_generate_writes_the_library_network(net_file, capsys):
    problem = load_problem(net_file)
    net, ref = problem.network, random_network(30, seed=1)
    assert problem.measurements is None and problem.noise == {} and problem.seed == 1
    np.testing.assert_array_equal(net.positions, ref.positions)
    np.testing.assert_array_equal(net.frames, ref.frames)
    assert net.sensors == ref.sensors and net.anchors.tolist() == ref.anchors.tolist()
    assert sorted(map(tuple, net.edges.tolist())) == sorted(map(tuple, ref.edges.tolist()))
    assert "random_network(30, n_anchors=4" in problem.description and "seed=1" in problem.description
    code, out, err = run(capsys, "check", net_file)  # densified until localizable
    assert code == 0 and out.startswith("localizable")


def test_generate_options_reach_the_network(tmp_path, capsys):
    path = tmp_path / "g.json"
    code, out, err = run(capsys, "generate", "--nodes", "40", "--anchors", "6", "--radius", "4", "--box", "10",
                         "--sensors", "distance=2,bearing=1", "--gravity", "0.5", "--min-degree", "3",
                         "--seed", "5", "--not-localizable", "-o", path)
    assert code == 0 and err == "" and out.startswith(f"wrote {path}: 46 nodes (40 free, 6 anchors)")
    net = load_problem(path).network
    assert net.n == 46 and int(net.anchors.sum()) == 6 and int(net.knows_gravity.sum()) == 23
    assert set(net.sensors) == {"distance", "bearing"}
    assert net.positions.min() >= 0 and net.positions.max() <= 10
    ref = random_network(40, n_anchors=6, radius=4.0, size=10.0, sensors={"distance": 2.0, "bearing": 1.0},
                         gravity=0.5, min_degree=3, seed=5, localizable=False)
    np.testing.assert_array_equal(net.positions, ref.positions)
    assert len(net.edges) == len(ref.edges)


def test_generate_json_summary_and_a_drawn_seed_that_repeats(tmp_path, capsys):
    path = tmp_path / "g.json"
    code, out, err = run(capsys, "generate", "--nodes", "12", "--sensors", "relative_position", "-o", path, "--json")
    doc = json.loads(out)
    assert code == 0 and err == ""
    assert doc["output"] == str(path) and doc["nodes"] == 16 and doc["free"] == 12 and doc["anchors"] == 4
    assert doc["sensors"] == {"relative_position": 16} and doc["edges"] == len(load_problem(path).network.edges)
    again = tmp_path / "again.json"  # no --seed: the seed drawn is in the summary and the file, and repeats it
    assert load_problem(path).seed == doc["seed"]
    assert main(["generate", "--nodes", "12", "--sensors", "relative_position", "--seed", str(doc["seed"]),
                 "-o", str(again), "-q"]) == 0
    assert again.read_text() == path.read_text()
    capsys.readouterr()


def test_generate_to_stdout_is_the_file_alone(capsys):
    code, out, err = run(capsys, "generate", "--nodes", "8", "--seed", "2", "-o", "-")
    doc = json.loads(out)  # nothing but the problem: no summary line
    assert code == 0 and err == "" and doc["format"] == "optloc-problem" and len(doc["nodes"]) == 12


@pytest.mark.parametrize("argv, fragment", [
    (["--nodes", "0"], "--nodes: expected at least 1 free node, got 0"),
    (["--nodes", "5", "--anchors", "3"], "--anchors: expected at least 4"),
    (["--nodes", "5", "--degree", "-1"], "--degree: expected a positive number"),
    (["--nodes", "5", "--radius", "nan"], "--radius: expected a positive number"),
    (["--nodes", "5", "--degree", "5", "--radius", "3"], "not allowed with argument --degree"),
    (["--nodes", "5", "--box", "0"], "--box: expected a positive number"),
    (["--nodes", "5", "--gravity", "1.5"], "--gravity: expected a share in [0, 1]"),
    (["--nodes", "5", "--min-degree", "-2"], "--min-degree"),
    (["--nodes", "5", "--seed", "-1"], "--seed: expected an integer in [0, 2**63)"),
    (["--nodes", "5", "--sensors", "range"], "--sensors: unknown kind 'range'"),
    (["--nodes", "5", "--sensors", "distance=x"], "--sensors: distance: expected a share"),
    (["--nodes", "5", "--sensors", "distance=0"], "--sensors: the shares are all zero"),
    (["--nodes", "5", "--sensors", "distance,distance"], "--sensors: distance given twice"),
    (["--nodes", "five"], "invalid int value: 'five'"),
    (["--degree", "5"], "the following arguments are required: --nodes"),
    (["--nodes", "5", "--json", "-o", "-"], "--json: standard output carries the file"),
    (["--nodes", "5", "-o", "{missing}/net.json"], "-o: cannot write"),
])
def test_generate_bad_options_exit_2_in_one_line(capsys, tmp_path, argv, fragment):
    argv = [a.replace("{missing}", str(tmp_path / "no such dir")) for a in argv]
    out_file = [] if "-o" in argv else ["-o", str(tmp_path / "net.json")]
    code, out, err = run(capsys, "generate", *argv, *out_file)
    assert_bad_input(code, out, err, fragment)
    assert not (tmp_path / "net.json").exists()


def test_generate_gives_up_in_the_command_line_s_words(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(optloc.generators, "DENSIFY_ATTEMPTS", 0)  # the first sparse graph is the last
    code, out, err = run(capsys, "generate", "--nodes", "30", "--radius", "1", "--min-degree", "0", "-o",
                         tmp_path / "net.json")
    assert_bad_input(code, out, err, "no localizable network", "--anchors", "--not-localizable")
    assert "localizable=False" not in err and not (tmp_path / "net.json").exists()


# ------------------------------------------------------------------ simulate
NOISE = {"distance": 0.01, "bearing": 0.001, "angle": 0.001, "ratio": 0.001, "relative_position": 0.01}


def test_simulate_writes_records_with_their_sigmas(net_file, tmp_path, capsys):
    out_file = tmp_path / "data.json"
    code, out, err = run(capsys, "simulate", net_file, "--noise", "distance=0.01,bearing=0.001",
                         "--noise", "angle=0.001,ratio=0.001,relative_position=0.01", "--seed", "2", "-o", out_file)
    assert code == 0 and err == "" and out.startswith(f"wrote {out_file}: ") and "seed 2" in out
    doc = json.loads(out_file.read_text())
    assert doc["noise"] == NOISE and doc["seed"] == 2 and all("frame" in nd for nd in doc["nodes"])
    assert {r["kind"] for r in doc["measurements"]} == set(NOISE)
    assert all(r["sigma"] == NOISE[r["kind"]] for r in doc["measurements"])
    prob, net = load_problem(out_file), load_problem(net_file).network
    np.testing.assert_array_equal(prob.network.positions, net.positions)
    code, out, err = run(capsys, "solve", out_file, "--json")  # noisy records: the refinement runs
    sol = json.loads(out)
    assert code == 0 and sol["method"] == "refine" and sol["rmse"] < 0.05


def test_simulate_without_noise_gives_exact_records_the_solve_recovers(net_file, tmp_path, capsys):
    out_file = tmp_path / "exact.json"
    assert run(capsys, "simulate", net_file, "-o", out_file, "-q")[:2] == (0, "")
    records = json.loads(out_file.read_text())["measurements"]
    assert records and all(r["sigma"] == 0 for r in records)
    code, out, _ = run(capsys, "solve", out_file, "--json")
    assert code == 0 and json.loads(out)["rmse"] < 1e-8


def test_simulate_hide_truth_writes_real_data_and_the_truth_beside(net_file, tmp_path, capsys):
    data, truth = tmp_path / "data.json", tmp_path / "truth.json"
    code, out, err = run(capsys, "simulate", net_file, "--noise", "distance=0", "--hide-truth", "--truth-out",
                         truth, "--seed", "3", "-o", data, "--json")
    summary = json.loads(out)
    assert code == 0 and err == "" and summary["hide_truth"] is True and summary["truth"] == str(truth)
    assert summary["records"] == {k: v for k, v in summary["records"].items() if v > 0} and summary["seed"] == 3
    doc = json.loads(data.read_text())
    assert all((nd["position"] is None) != nd["anchor"] for nd in doc["nodes"])
    assert not any("frame" in nd for nd in doc["nodes"])
    net = load_problem(net_file).network
    pos, frames = truth_from_dict(json.loads(truth.read_text()), net)
    np.testing.assert_array_equal(pos, net.positions)
    np.testing.assert_array_equal(frames, net.frames)
    code, out, _ = run(capsys, "solve", data, "--json")  # exact records: located, but no truth to compare
    blind = json.loads(out)
    assert code == 0 and blind["rmse"] is None and len(blind["estimates"]) == 30
    code, out, _ = run(capsys, "solve", data, "--json", "--truth", truth)  # the truth for the report only
    told = json.loads(out)
    assert code == 0 and told["rmse"] < 1e-8 and told["estimates"] == blind["estimates"]
    code, out, _ = run(capsys, "solve", data, "--truth", truth)
    assert ", RMSE " in out.splitlines()[0] and out.splitlines()[1].split()[-1] == "error"


def test_simulate_warns_of_replaced_records_and_of_kinds_not_measured(net_file, tmp_path, capsys):
    first, second = tmp_path / "a.json", tmp_path / "b.json"
    assert main(["simulate", str(net_file), "-o", str(first), "-q"]) == 0
    code, out, err = run(capsys, "simulate", first, "--noise", "z_angle=0.1,distance=0.1", "-o", second, "-q")
    lines = err.strip().splitlines()
    assert code == 0 and out == "" and len(lines) == 2 and all(ln.startswith("optloc: warning: ") for ln in lines)
    assert "measurement records are replaced" in lines[0] and "no z_angle records" in lines[1]


@pytest.mark.parametrize("argv, fragment", [
    (["--noise", "distance"], "--noise: expected KIND=SIGMA, got 'distance'"),
    (["--noise", "dist=0.1"], "--noise: unknown kind 'dist'"),
    (["--noise", "distance=-1"], "--noise: distance: expected a sigma (a finite number >= 0), got '-1'"),
    (["--noise", "distance=nan"], "--noise: distance: expected a sigma"),
    (["--noise", "distance=0.1", "--noise", "distance=0.2"], "--noise: distance given twice"),
    (["--seed", "-3"], "--seed: expected an integer"),
    (["--hide-truth"], "--hide-truth: needs --truth-out"),
    (["--truth-out", "{out}"], "--truth-out: the same file as -o"),
    (["--hide-truth", "--truth-out", "-", "-o", "-"], "--truth-out: standard output already carries"),
    (["--truth-out", "{missing}/t.json"], "--truth-out: cannot write"),
    (["--json", "-o", "-"], "--json: standard output carries the file"),
])
def test_simulate_bad_options_exit_2_in_one_line(net_file, capsys, tmp_path, argv, fragment):
    target = str(tmp_path / "data.json")
    argv = [a.replace("{out}", target).replace("{missing}", str(tmp_path / "no dir")) for a in argv]
    code, out, err = run(capsys, "simulate", net_file, *argv, *([] if "-o" in argv else ["-o", target]))
    assert_bad_input(code, out, err, fragment)
    assert not (tmp_path / "data.json").exists()


def test_simulate_bad_files_exit_2_in_one_line(net_file, capsys, tmp_path):
    data, truth = tmp_path / "data.json", tmp_path / "truth.json"
    assert main(["simulate", str(net_file), "--hide-truth", "--truth-out", str(truth), "-o", str(data)]) == 0
    capsys.readouterr()
    code, out, err = run(capsys, "simulate", data, "-o", tmp_path / "again.json")  # no positions to simulate from
    assert_bad_input(code, out, err, "data.json: node", "has no position", "--hide-truth")
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    assert_bad_input(*run(capsys, "simulate", bad, "-o", tmp_path / "x.json"), "bad.json: not valid JSON")
    assert_bad_input(*run(capsys, "simulate", tmp_path / "none.json", "-o", tmp_path / "x.json"), "cannot read file")
    assert not (tmp_path / "again.json").exists() and not (tmp_path / "x.json").exists()


def test_every_noise_kind_is_accepted():
    from optloc._cli_make import parse_noise

    assert parse_noise([",".join(f"{k}=0.5" for k in NOISE_KINDS)]) == dict.fromkeys(NOISE_KINDS, 0.5)


# ------------------------------------------------------------------ the pipe, as a shell runs it
def _pipe(*commands, timeout=120):
    """Run ``optloc`` commands joined by pipes; every process's (code, stderr), and the last one's stdout."""
    procs, upstream = [], None
    for argv in commands:
        p = subprocess.Popen([sys.executable, "-m", "optloc.cli", *map(str, argv)], stdin=upstream,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=PROBLEMS.parent)
        if upstream is not None:
            upstream.close()  # the next process holds it now: an early exit reaches the writer as SIGPIPE
        procs.append(p)
        upstream = p.stdout
    out = procs[-1].stdout.read().decode()
    results = [(p.wait(timeout=timeout), p.stderr.read().decode()) for p in procs]
    return results, out


def test_generate_simulate_solve_pipe_recovers_the_truth():
    results, out = _pipe(["generate", "--nodes", "25", "--seed", "4", "-o", "-"],
                         ["simulate", "-", "--noise", "distance=0", "--seed", "1", "-o", "-"],
                         ["solve", "-", "--json"])
    assert results == [(0, "")] * 3
    doc = json.loads(out)
    assert doc["status"] == "optimal" and doc["unlocalizable_nodes"] == [] and len(doc["estimates"]) == 25
    assert doc["rmse"] < 1e-8  # no noise: the truth, to rounding
    net = random_network(25, seed=4)
    for i in net.free.tolist():
        np.testing.assert_allclose(doc["estimates"][str(net.labels[i])], net.positions[i], atol=1e-6)


def test_pipe_with_the_truth_hidden_and_a_text_report(tmp_path):
    truth = tmp_path / "truth.json"
    results, out = _pipe(["generate", "--nodes", "20", "--seed", "6", "-o", "-"],
                         ["simulate", "-", "--hide-truth", "--truth-out", truth, "-o", "-"],
                         ["solve", "-", "--truth", truth])
    assert results == [(0, "")] * 3
    lines = out.splitlines()
    assert lines[0].startswith("random network (20 free nodes, seed 6): located 20 of 20 free nodes, RMSE ")
    assert lines[1].split() == ["node", "x", "y", "z", "error"] and len(lines) == 22


def test_a_failing_pipe_gives_one_error_per_command():
    results, out = _pipe(["generate", "--nodes", "0", "-o", "-"], ["solve", "-"])
    (gen_code, gen_err), (solve_code, solve_err) = results
    assert out == "" and gen_code == 2 and solve_code == 2
    assert gen_err.strip().splitlines() == ["optloc: error: --nodes: expected at least 1 free node, got 0"]
    assert solve_err.strip().splitlines() == ["optloc: error: <stdin>: empty input (did the command before the "
                                              "pipe fail?)"]

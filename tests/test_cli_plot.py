"""``optloc plot`` and ``--plot`` on ``solve`` and ``check``: the picture, what it marks, and its one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from cli_helpers import assert_bad_input, run
from known_answers import PROBLEMS

import optloc.plotting
from optloc.cli import main

pytest.importorskip("matplotlib")

FIG4 = PROBLEMS / "fang2020_fig4.json"
PNG = b"\x89PNG\r\n\x1a\n"


def assert_picture(path, suffix=PNG):
    data = path.read_bytes()
    assert data.startswith(suffix) and len(data) > 10_000  # a drawn figure, not an empty canvas


@pytest.fixture
def drawn(monkeypatch):
    """The keywords of every plot_network call (the real one still draws)."""
    calls = []
    real = optloc.plotting.plot_network

    def spy(network, estimates=None, **kwargs):
        calls.append({"network": network, "estimates": estimates, **kwargs})
        return real(network, estimates, **kwargs)

    monkeypatch.setattr(optloc.plotting, "plot_network", spy)
    return calls


@pytest.fixture
def isolated(tmp_path):
    """Fig. 4 plus a free node "x" that no constraint touches."""
    doc = json.loads(FIG4.read_text())
    doc["nodes"].append({"id": "x", "position": [5, 5, 5], "anchor": False, "sensor": None})
    path = tmp_path / "isolated.json"
    path.write_text(json.dumps(doc))
    return path


# ------------------------------------------------------------------ optloc plot
def test_plot_a_problem(capsys, tmp_path, drawn):
    out_file = tmp_path / "net.png"
    code, out, err = run(capsys, "plot", FIG4, "-o", out_file)
    assert code == 0 and err == "" and out == f"wrote {out_file}: 7 nodes (4 anchors)\n"
    assert_picture(out_file)
    assert drawn[0]["estimates"] is None and drawn[0]["unlocalizable"] == []
    assert drawn[0]["title"] == "fang2020 Fig. 4"


def test_plot_a_solution_from_solve_json(capsys, tmp_path, drawn, isolated):
    sol = tmp_path / "sol.json"
    code, out, _ = run(capsys, "solve", isolated, "--partial", "--json")
    assert code == 1
    sol.write_text(out)
    picture = tmp_path / "sol.svg"  # the suffix gives the format
    code, out, err = run(capsys, "plot", isolated, "--solution", sol, "-o", picture, "--json", "--title", "T")
    doc = json.loads(out)
    assert code == 0 and err == "" and doc == {"output": str(picture), "nodes": 8, "anchors": 4, "estimates": 3,
                                               "unlocalizable_nodes": ["x"]}
    assert picture.read_bytes().lstrip().startswith(b"<?xml")
    call = drawn[0]
    assert call["unlocalizable"] == ["x"] and call["title"] == "T"
    est = call["estimates"]
    assert np.isnan(est[7]).all() and np.isfinite(est[:7]).all()  # anchors at the file's positions


def test_plot_with_a_truth_file_draws_the_hidden_truth(capsys, tmp_path, drawn):
    net, data, truth, sol = (tmp_path / f"{n}.json" for n in ("net", "data", "truth", "sol"))
    for argv in (["generate", "--nodes", "15", "--seed", "2", "-o", net],
                 ["simulate", net, "--hide-truth", "--truth-out", truth, "-o", data]):
        assert main([str(a) for a in argv] + ["-q"]) == 0
    assert main(["solve", str(data), "--json"]) == 0
    sol.write_text(capsys.readouterr().out)
    code, out, err = run(capsys, "plot", data, "--solution", sol, "--truth", truth, "-o", tmp_path / "p.png", "-q")
    assert code == 0 and out == "" and err == ""
    np.testing.assert_allclose(drawn[0]["truth"], drawn[0]["estimates"], atol=1e-6)  # exact records


def test_plot_to_stdout_is_png():
    got = subprocess.run([sys.executable, "-m", "optloc.cli", "plot", str(FIG4), "-o", "-"], capture_output=True,
                         timeout=120)
    assert got.returncode == 0 and got.stderr == b"" and got.stdout.startswith(PNG) and len(got.stdout) > 10_000


@pytest.mark.parametrize("argv, fragment", [
    (["-o", "{tmp}/p.txt"], "-o: expected a picture file name ending in one of .png, .svg, .svgz, ..."),
    (["-o", "{tmp}/no dir/p.png"], "-o: cannot write"),
    (["-o", "-", "--json"], "--json: standard output carries the picture"),
    (["--solution", "{tmp}/missing.json", "-o", "{tmp}/p.png"], "missing.json: cannot read file"),
    (["--solution", "{tmp}/notsol.json", "-o", "{tmp}/p.png"], "notsol.json: expected the output of optloc solve"),
    (["--solution", "{tmp}/stranger.json", "-o", "{tmp}/p.png"], "estimates['zz']: not a node of the problem"),
    (["--solution", "{tmp}/badxyz.json", "-o", "{tmp}/p.png"], "badxyz.json: estimates['f1'][2]: expected a number"),
    (["--solution", "{tmp}/badunloc.json", "-o", "{tmp}/p.png"], "unlocalizable_nodes[0]: 'zz' is not a node"),
    (["--truth", "{tmp}/notsol.json", "-o", "{tmp}/p.png"], "notsol.json: unknown field 'estimates'"),
    ([], "the following arguments are required: -o/--output"),
])
def test_plot_bad_input_exits_2_in_one_line(capsys, tmp_path, argv, fragment):
    docs = {"notsol.json": {"estimates": {}}, "stranger.json": {"estimates": {"zz": [1, 2, 3]},
                                                                "unlocalizable_nodes": []},
            "badxyz.json": {"estimates": {"f1": [1, 2, "3"]}, "unlocalizable_nodes": []},
            "badunloc.json": {"estimates": {}, "unlocalizable_nodes": ["zz"]}}
    for name, doc in docs.items():
        (tmp_path / name).write_text(json.dumps(doc))
    code, out, err = run(capsys, "plot", FIG4, *[a.replace("{tmp}", str(tmp_path)) for a in argv])
    assert_bad_input(code, out, err, fragment)
    assert not list(tmp_path.glob("p.*"))


def test_plot_of_stdin_with_a_solution_on_stdin_is_refused(capsys, tmp_path):
    assert_bad_input(*run(capsys, "plot", "-", "--solution", "-", "-o", tmp_path / "p.png"),
                     "--solution: standard input already carries the problem")


# ------------------------------------------------------------------ --plot on solve and check
def test_solve_plot_marks_the_nodes_not_located(capsys, tmp_path, drawn, isolated):
    picture = tmp_path / "s.png"
    code, out, err = run(capsys, "solve", isolated, "--plot", picture)
    assert code == 1 and out == "" and "'x'" in err  # no estimates shown: none drawn, "x" marked
    assert_picture(picture)
    assert drawn[-1]["estimates"] is None and drawn[-1]["unlocalizable"] == ["x"]
    code, out, err = run(capsys, "solve", isolated, "--partial", "--plot", picture, "--json")
    assert code == 1 and json.loads(out)["unlocalizable_nodes"] == ["x"]
    est = drawn[-1]["estimates"]
    assert drawn[-1]["unlocalizable"] == ["x"] and np.isnan(est[7]).all() and np.isfinite(est[4:7]).all()


def test_solve_plot_draws_the_refinement_s_ellipsoids(capsys, tmp_path, drawn):
    net, data = tmp_path / "net.json", tmp_path / "data.json"
    assert main(["generate", "--nodes", "15", "--seed", "3", "-o", str(net), "-q"]) == 0
    assert main(["simulate", str(net), "--noise", "distance=0.05,bearing=0.01,angle=0.01,ratio=0.01,"
                 "relative_position=0.05", "--seed", "1", "-o", str(data), "-q"]) == 0
    code, out, err = run(capsys, "solve", data, "--plot", tmp_path / "r.png")
    assert code == 0 and out.splitlines()[1].split()[-2:] == ["std", "error"]
    cov = drawn[-1]["covariances"]
    assert cov is not None and cov.shape == (15, 3, 3) and np.isfinite(cov).all()
    assert_picture(tmp_path / "r.png")


def test_check_plot_marks_the_unlocalizable_nodes(capsys, tmp_path, drawn, isolated):
    code, out, _ = run(capsys, "check", isolated, "--plot", tmp_path / "c.png", "--json")
    assert code == 1 and json.loads(out)["unlocalizable_nodes"] == ["x"]
    assert drawn[-1]["unlocalizable"] == ["x"] and drawn[-1]["estimates"] is None
    assert_picture(tmp_path / "c.png")


@pytest.mark.parametrize("command", ["solve", "check"])
def test_a_plot_that_cannot_be_written_is_refused_before_the_work(capsys, tmp_path, command, monkeypatch):
    def no_build(*args, **kwargs):
        raise AssertionError("built before the picture was checked")

    monkeypatch.setattr("optloc.pipeline.build_system", no_build)
    assert_bad_input(*run(capsys, command, FIG4, "--plot", tmp_path / "none" / "x.png"), "--plot: cannot write")
    assert_bad_input(*run(capsys, command, FIG4, "--plot", tmp_path / "x.dat"), "--plot: expected a picture")


@pytest.mark.parametrize("argv", [["solve", str(FIG4), "--plot", "{tmp}/x.png"],
                                  ["check", str(FIG4), "--plot", "{tmp}/x.png"],
                                  ["plot", str(FIG4), "-o", "{tmp}/x.png"]])
def test_without_matplotlib_the_picture_is_a_clean_error(capsys, tmp_path, monkeypatch, argv):
    for name in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib raises ImportError
    code, out, err = run(capsys, *[a.replace("{tmp}", str(tmp_path)) for a in argv])
    assert_bad_input(code, out, err, "needs matplotlib: pip install 'optloc[plot]'")
    assert not (tmp_path / "x.png").exists()

"""The ``optloc`` command, called in-process: exit codes, JSON documents, one-line errors."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from known_answers import PROBLEMS

import optloc.distributed.admm
import optloc.solvers.closed_form
from optloc.cli import main
from optloc.exceptions import ConvergenceError, DivergenceWarning, OptlocError
from optloc.io import load_problem

SOLVE_KEYS = {"estimates", "rmse", "unlocalizable_nodes", "method", "status", "iterations", "n_constraints",
              "residual_norm", "solve_time", "stop_reason"}


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def run_json(capsys, *argv):
    code, out, err = run(capsys, *argv, "--json")
    return code, json.loads(out), err


def truth(name) -> dict:
    net = load_problem(PROBLEMS / f"{name}.json").network
    return {str(net.labels[i]): net.positions[i] for i in net.free.tolist()}


def assert_one_line_error(err: str, *fragments: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("optloc: ") and "Traceback" not in err, err
    for f in fragments:
        assert f in lines[0], lines[0]


@pytest.fixture
def fig4_doc():
    return json.loads((PROBLEMS / "fang2020_fig4.json").read_text())


@pytest.fixture
def fig4_isolated(tmp_path, fig4_doc):
    """Fig. 4 plus a free node "x" that no constraint touches."""
    fig4_doc["nodes"].append({"id": "x", "position": [5, 5, 5], "anchor": False, "sensor": None})
    path = tmp_path / "isolated.json"
    path.write_text(json.dumps(fig4_doc))
    return path


@pytest.fixture
def fig5_coplanar(tmp_path):
    """Fig. 5 with anchor 4 (the one off the z = 0 plane) made free: three coplanar anchors."""
    doc = json.loads((PROBLEMS / "fang2020_fig5.json").read_text())
    for nd in doc["nodes"]:
        if nd["id"] == 4:
            nd["anchor"] = False
    path = tmp_path / "coplanar.json"
    path.write_text(json.dumps(doc))
    return path


# ------------------------------------------------------------------ every method converges
CASES = [
    ("fang2020_fig4", "closed_form", [], 1e-10),
    ("fang2020_fig5", "closed_form", ["--mode", "combinations"], 1e-8),
    ("chen2022_fig2", "closed_form", [], 1e-10),
    ("wu_gravity_20", "closed_form", [], 1e-10),
    ("fang2020_fig5", "cvxpy", [], 1e-7),
    ("chen2022_fig2", "cvxpy", ["--solver", "osqp"], 1e-4),
    ("fang2020_fig4", "cvxpy", ["--loss", "huber", "--huber-threshold", "0.5"], 1e-6),
    ("wu_gravity_20", "cvxpy", ["--loss", "l1", "--solver", "scs"], 1e-3),
    ("wu_gravity_20", "admm", ["--tol", "1e-9"], 1e-6),
    ("wu_gravity_20", "admm", ["--engine", "inprocess", "--n-parts", "3", "--tol", "1e-9"], 1e-6),
    ("chen2022_fig2", "chebyshev", ["--tol", "1e-10"], 1e-6),
    ("fang2020_fig4", "gradient", ["--tol", "1e-10"], 1e-6),
    ("wu_gravity_20", "gradient", ["--engine", "inprocess", "--tol", "1e-10", "--max-iter", "20000"], 1e-6),
    ("fang2020_fig4", "flow", ["--tau", "1.0"], 1e-4),
    ("chen2022_fig2", "aperiodic", ["--intervals", "0.2", "0.1", "--tol", "1e-10", "--max-iter", "40000"], 1e-6),
    ("wu_gravity_20", "primal-dual", ["--tol", "1e-8", "--max-iter", "20000"], 1e-4),
    ("fang2020_fig4", "sequential", [], 1e-10),
    ("wu_gravity_20", "sequential", [], 1e-10),
]


@pytest.mark.parametrize("name, method, extra, atol", CASES, ids=[f"{c[0]}-{c[1]}-{len(c[2])}" for c in CASES])
def test_method_locates_every_free_node(capsys, name, method, extra, atol):
    code, doc, err = run_json(capsys, "solve", PROBLEMS / f"{name}.json", "--method", method, *extra)
    assert code == 0, err
    assert SOLVE_KEYS <= doc.keys() and doc["status"] == "optimal" and doc["unlocalizable_nodes"] == []
    expect = truth(name)
    assert doc["estimates"].keys() == expect.keys()
    for lab, p in expect.items():
        np.testing.assert_allclose(doc["estimates"][lab], p, atol=atol * max(1.0, np.abs(p).max()))
    assert doc["rmse"] is not None and doc["rmse"] < atol * 1e3


def test_method_names_and_counts_reach_the_document(capsys):
    _, doc, _ = run_json(capsys, "solve", PROBLEMS / "wu_gravity_20.json", "--method", "admm",
                         "--engine", "inprocess")
    assert doc["method"] == "admm:inprocess"
    _, doc, _ = run_json(capsys, "solve", PROBLEMS / "fang2020_fig4.json", "--method", "gradient")
    assert doc["method"] == "gradient" and doc["messages"] > 0 and doc["rounds"] >= doc["iterations"]
    _, doc, _ = run_json(capsys, "solve", PROBLEMS / "fang2020_fig4.json", "--method", "sequential")
    assert [lab for lab, _, _ in doc["order"]] == ["f1", "f2", "f3"]  # f2 needs f1, f3 needs f1 and f2
    assert [r for _, r, _ in doc["order"]] == [1, 2, 3]


def test_table_output(capsys):
    code, out, err = run(capsys, "solve", PROBLEMS / "fang2020_fig4.json", "--method", "cvxpy")
    lines = out.splitlines()
    assert code == 0 and err == ""
    # the summary first: located, RMSE (the truth is in the file), method and time, then the sizes
    assert lines[0].startswith("fang2020 Fig. 4: located 3 of 3 free nodes, RMSE ") and "cvxpy:clarabel in " in lines[0]
    assert lines[0].endswith(" s; 7 nodes (4 anchors), 3 constraints")
    assert lines[1].split() == ["node", "x", "y", "z", "error"]
    assert [ln.split()[0] for ln in lines[2:]] == ["f1", "f2", "f3"]
    for ln in lines[2:]:  # fixed point: no exponent, no signed zero (f1's z is 0 up to rounding)
        numbers = ln.split()[1:]
        assert all("e" not in v and v != "-0" and not v.startswith("-0.0") for v in numbers), ln
        assert len({len(v.split(".")[1]) for v in numbers}) == 1, ln  # one number of decimals per table


# ------------------------------------------------------------------ did not converge: exit 3
def test_iteration_budget_exhausted_exits_3_without_estimates(capsys):
    path = PROBLEMS / "fang2020_fig5.json"  # ill-conditioned: the gradient law needs far more steps
    code, out, err = run(capsys, "solve", path, "--method", "gradient", "--max-iter", "50")
    assert code == 3 and out == ""
    assert_one_line_error(err, "gradient did not converge", "max_iterations=50")
    code, doc, err = run_json(capsys, "solve", path, "--method", "primal-dual", "--max-iter", "50")
    assert code == 3 and doc["estimates"] == {} and doc["rmse"] is None and doc["status"] == "max_iterations"
    assert_one_line_error(err, "primal_dual did not converge")


def test_divergence_exits_3(capsys, monkeypatch):
    def diverge(*args, **kwargs):
        raise ConvergenceError("admm: diverged at iteration 7 (measure 1e+09, first 1)")

    monkeypatch.setattr(optloc.distributed.admm, "solve_admm", diverge)  # the registry resolves it at run time
    code, out, err = run(capsys, "solve", PROBLEMS / "fang2020_fig4.json", "--method", "admm")
    assert code == 3 and out == ""
    assert_one_line_error(err, "admm failed", "diverged at iteration 7")


def test_warnings_are_one_line(capsys, monkeypatch):
    real = optloc.solvers.closed_form.solve_closed_form

    def warn_then_solve(*args, **kwargs):
        warnings.warn("step forced\n  past the bound", DivergenceWarning, stacklevel=2)
        return real(*args, **kwargs)

    monkeypatch.setattr(optloc.solvers.closed_form, "solve_closed_form", warn_then_solve)
    code, _, err = run(capsys, "solve", PROBLEMS / "fang2020_fig4.json")
    assert code == 0 and err == "optloc: warning: step forced past the bound\n"


# ------------------------------------------------------------------ check
def test_check_localizable(capsys):
    code, out, _ = run(capsys, "check", PROBLEMS / "fang2020_fig4.json")
    assert code == 0 and out.startswith("localizable by these constraints: rank R_f = 9 of 9")
    code, doc, _ = run_json(capsys, "check", PROBLEMS / "wu_gravity_20.json")
    assert code == 0 and {"localizable", "unlocalizable_nodes", "rank", "expected_rank", "tests"} <= doc.keys()
    assert doc["localizable"] is True and doc["rank"] == doc["expected_rank"] == 60
    assert doc["unlocalizable_nodes"] == [] and doc["tests"]["rank"]["passed"] is True


def test_check_coplanar_anchors(capsys, fig5_coplanar):
    code, doc, _ = run_json(capsys, "check", fig5_coplanar)
    assert code == 1 and doc["localizable"] is False
    assert doc["rank"] == doc["expected_rank"] - 3  # one affine direction off the anchors' plane, x 3
    free = [k for k in truth("fang2020_fig5")] + ["4"]
    off_plane = sorted(int(k) for k in free if k != "5")  # node 5 lies in the anchors' plane z = 0
    assert sorted(doc["unlocalizable_nodes"]) == off_plane
    code, out, _ = run(capsys, "check", fig5_coplanar)
    assert code == 1 and out.startswith("not localizable by these constraints")


def test_check_isolated_node(capsys, fig4_isolated):
    code, doc, _ = run_json(capsys, "check", fig4_isolated)
    assert code == 1 and doc["unlocalizable_nodes"] == ["x"] and doc["freedom"] == {"x": 3}


# ------------------------------------------------------------------ some nodes cannot be located
def test_unlocalizable_exits_1_naming_them_without_estimates(capsys, fig4_isolated):
    code, out, err = run(capsys, "solve", fig4_isolated)
    assert code == 1 and out == ""
    assert_one_line_error(err, "'x'")
    code, doc, _ = run_json(capsys, "solve", fig4_isolated, "--method", "admm")
    assert code == 1 and doc["estimates"] == {} and doc["unlocalizable_nodes"] == ["x"]


def test_partial_locates_the_others(capsys, fig4_isolated, fig5_coplanar):
    code, doc, _ = run_json(capsys, "solve", fig4_isolated, "--partial")
    assert code == 1 and doc["unlocalizable_nodes"] == ["x"] and SOLVE_KEYS <= doc.keys()
    for lab, p in truth("fang2020_fig4").items():
        np.testing.assert_allclose(doc["estimates"][lab], p, atol=1e-9)
    assert "x" not in doc["estimates"] and doc["rank"] == doc["expected_rank"] - 3
    code, out, _ = run(capsys, "solve", fig5_coplanar, "--partial")
    assert code == 1 and out.splitlines()[-1].startswith("not localizable by these constraints: 4, 6, 7")
    assert [ln.split()[0] for ln in out.splitlines()[2:-1]] == ["5"]  # the one in the anchors' plane
    code, doc, _ = run_json(capsys, "solve", PROBLEMS / "fang2020_fig4.json", "--partial")
    assert code == 0 and doc["unlocalizable_nodes"] == [] and len(doc["estimates"]) == 3


def test_sequential_nodes_not_reached(capsys):
    path = PROBLEMS / "fang2020_fig5.json"  # localizable, but few nodes have enough localized neighbours
    code, out, err = run(capsys, "solve", path, "--method", "sequential")
    assert code == 3 and out == ""  # localizable: a limitation of the method, not of the network
    assert_one_line_error(err, "sequential localization did not reach 22 free node(s)", "and 2 more")
    code, doc, _ = run_json(capsys, "solve", path, "--method", "sequential", "--partial")
    assert code == 3 and len(doc["unlocalizable_nodes"]) == 22 and doc["estimates"].keys() == {"5"}
    np.testing.assert_allclose(doc["estimates"]["5"], truth("fang2020_fig5")["5"], atol=1e-9)


# ------------------------------------------------------------------ bad input: exit 2
@pytest.mark.parametrize("argv, fragment", [
    (["solve", "{bad}"], "bad.json"),
    (["check", "{bad}"], "bad.json"),
    (["solve", "{missing}"], "cannot read file"),
    (["solve", "{fig4}", "--method", "newton"], "invalid choice: 'newton'"),
    (["solve", "{fig4}", "--max-iter", "many"], "invalid int value"),
    (["solve", "{fig4}", "--solver", "scs"], "--solver: applies to --method cvxpy"),
    (["solve", "{fig4}", "--method", "admm", "--partial"], "--partial: applies to --method closed_form/sequential"),
    (["solve", "{fig4}", "--method", "aperiodic"], "--intervals: required"),
    (["solve", "{fig4}", "--method", "aperiodic", "--intervals", "100"], "the sampling schedule diverges"),
    (["solve", "{fig4}", "--method", "gradient", "--tol", "-1"], "tolerance"),
    (["solve", "{fig4}", "--method", "cvxpy", "--huber-threshold", "2"], "--huber-threshold: applies to --loss huber"),
    (["solve", "{fig4}", "--method", "admm", "--n-parts", "2"], "--n-parts: applies to --engine inprocess"),
    (["frobnicate"], "invalid choice: 'frobnicate'"),
])
def test_bad_input_exits_2_in_one_line(capsys, tmp_path, argv, fragment):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    paths = {"{bad}": bad, "{missing}": tmp_path / "missing.json", "{fig4}": PROBLEMS / "fang2020_fig4.json"}
    code, out, err = run(capsys, *[paths.get(a, a) for a in argv])
    assert code == 2 and out == ""
    assert_one_line_error(err, fragment)


def test_mpi_engine_without_mpi4py_names_the_extra(capsys, monkeypatch):
    import optloc.distributed._transport_mpi as transport

    def missing():
        raise OptlocError("engine='mpi' needs mpi4py: pip install 'optloc[mpi]'")

    monkeypatch.setattr(transport, "comm_world", missing)
    code, out, err = run(capsys, "solve", PROBLEMS / "fang2020_fig4.json", "--method", "admm", "--engine", "mpi")
    assert code == 2 and out == ""
    assert_one_line_error(err, "pip install 'optloc[mpi]'")

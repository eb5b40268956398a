"""Statuses mean what they say (issue 11): certified error bounds, budgets, exit codes and advice."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as la
import scipy.sparse as sp
from known_answers import PROBLEMS, load_system

import optloc
from optloc import cli
from optloc._cli_methods import LIBRARY_HINTS, for_command_line
from optloc.distributed import gradient_descent, primal_dual, solve_admm, solve_chebyshev
from optloc.distributed.spectral import anchor_extent, certified_lower_bound, spectral_bounds
from optloc.solvers import solve_closed_form

SMALL = ["fang2020_fig4.json", "chen2022_fig2.json", "wu_gravity_20.json"]
METHODS = {"admm": solve_admm, "chebyshev": solve_chebyshev, "gradient": gradient_descent,
           "primal_dual": primal_dual}


def _run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _noisy_random(seed: int, sigma: float):
    """A 30-free-node mixed network, measurements with noise ``sigma`` of the scale (side 100)."""
    net = optloc.random_network(30, degree=14, seed=seed)
    noise = {"distance": 100 * sigma, "relative_position": 100 * sigma, "angle": sigma, "bearing": sigma,
             "ratio": sigma}
    cons = optloc.displacement_constraints(optloc.simulate(net, noise, seed=seed))
    return optloc.ConstraintSystem(cons.batches, net.n).anchored(net.anchors, net.positions[net.anchors])


def _assert_honest(sol, anchored, tol):
    """An ``optimal`` status holds the bound: the distance to the closed form is within ``tol`` x extent."""
    ref = solve_closed_form(anchored)
    dist = np.linalg.norm(sol.positions[sol.free] - ref.positions[ref.free])
    extent = anchor_extent(anchored)
    assert sol.error_bound * extent >= dist - 1e-10 * extent  # conservative (up to the reference's rounding)
    if sol.status == "optimal":
        assert sol.error_bound <= tol and dist <= (tol + 1e-10) * extent


def test_certified_lower_bound_never_exceeds_lambda_min():
    rng = np.random.default_rng(0)
    for n in (40, 120):
        b = sp.random(n, n, density=0.05, random_state=rng) + sp.identity(n)
        a = (b @ b.T).tocsc() * 1e-3
        lam = la.eigvalsh(a.toarray())[0]
        dense, lanczos = spectral_bounds(a), spectral_bounds(a, dense_limit=0)
        assert 0 < dense.lam_lower <= lam and 0 < lanczos.lam_lower <= lam
        assert lanczos.lam_lower >= 0.98 * lam          # useful, not just safe
        assert certified_lower_bound(a, 10 * lam) <= lam  # an overestimate is not certified as is


def test_chebyshev_loose_tolerance_is_not_optimal_far_away(capsys):
    path = PROBLEMS / "fang2020_fig5.json"
    code, out, _ = _run(capsys, "solve", path, "--method", "chebyshev", "--tol", "1e-2", "--json")
    doc = json.loads(out)
    assert doc["status"] == "optimal" and code == 0 and doc["error_bound"] <= 1e-2
    system, net = load_system("fang2020_fig5.json")
    anchored = system.anchored(net.anchors, net.positions[net.anchors])
    ref = solve_closed_form(anchored)
    est = np.array([doc["estimates"][str(net.labels[i])] for i in ref.free])
    assert np.linalg.norm(est - ref.positions[ref.free]) <= 1e-2 * anchor_extent(anchored)
    assert doc["rmse"] < 10  # was 84 with status optimal


@pytest.mark.parametrize("method", sorted(METHODS))
@pytest.mark.parametrize("tol", [1e-2, 1e-5])
@pytest.mark.parametrize("name", SMALL)
def test_optimal_status_holds_on_bundled_problems(name, method, tol):
    system, net = load_system(name)
    anchored = system.anchored(net.anchors, net.positions[net.anchors])
    sol = METHODS[method](anchored, tolerance=tol)
    assert sol.status == "optimal", sol.stop_reason  # the default budgets suffice
    _assert_honest(sol, anchored, tol)


@pytest.mark.parametrize("seed, sigma", [(0, 1e-3), (1, 1e-2), (2, 1e-1), (3, 1e-1)])
@pytest.mark.parametrize("method", ["admm", "chebyshev", "gradient"])
def test_optimal_status_holds_with_noise(seed, sigma, method):
    # under noise the reference is the minimizer of the noisy system (the closed form), not the truth
    anchored = _noisy_random(seed, sigma)
    for tol in (1e-1, 1e-3):
        sol = METHODS[method](anchored, tolerance=tol, max_iterations=20_000)
        _assert_honest(sol, anchored, tol)


def test_budget_stops_honestly():
    system, net = load_system("fang2020_fig5.json")
    anchored = system.anchored(net.anchors, net.positions[net.anchors])
    sol = solve_admm(anchored, tolerance=1e-8, max_iterations=50)
    assert sol.status == "max_iterations" and sol.error_bound > 1e-8
    assert re.search(r"error bound \S+ > 1e-08", sol.stop_reason)


def test_primal_dual_default_budget_converges_on_wu():
    system, net = load_system("wu_gravity_20.json")  # needed 11,204 iterations against a budget of 10,000
    anchored = system.anchored(net.anchors, net.positions[net.anchors])
    sol = primal_dual(anchored)
    assert sol.status == "optimal" and sol.info["max_iterations"] > sol.iterations > 10_000
    _assert_honest(sol, anchored, 1e-8)


def test_gradient_default_budget_converges_on_fig5(capsys):
    # exited 3 even with --max-iter 100000: the budget now follows the rate (kappa 1.2e4)
    code, out, err = _run(capsys, "solve", PROBLEMS / "fang2020_fig5.json", "--method", "gradient", "--json")
    doc = json.loads(out)
    assert code == 0 and doc["status"] == "optimal" and doc["error_bound"] <= 1e-8, err


def test_sequential_limitation_is_exit_3(capsys):
    for name in ("fang2020_fig5.json", "random_mixed_100.json"):  # localizable: check says so
        code, out, err = _run(capsys, "solve", PROBLEMS / name, "--method", "sequential")
        assert code == 3 and out == "" and "a limitation of the method" in err
    code, out, err = _run(capsys, "solve", PROBLEMS / "fang2020_fig5.json", "--method", "sequential", "--partial",
                          "--json")
    assert code == 3 and json.loads(out)["estimates"].keys() == {"5"}


def test_sequential_on_unlocalizable_network_is_exit_1(capsys, tmp_path):
    doc = json.loads((PROBLEMS / "fang2020_fig4.json").read_text())
    anchors = [n for n in doc["nodes"] if n.get("anchor")]
    anchors[0]["anchor"] = False  # three anchors: the affine directions are free
    path = tmp_path / "three_anchors.json"
    path.write_text(json.dumps(doc))
    code, out, err = _run(capsys, "solve", path, "--method", "sequential")
    assert code == 1 and "limitation" not in err


def test_command_line_advice_names_existing_options(capsys):
    # a divergent schedule: the library says force=True, the command line names its own options
    code, _, err = _run(capsys, "solve", PROBLEMS / "fang2020_fig4.json", "--method", "aperiodic",
                        "--intervals", "10", "10")
    assert code == 2 and "force=True" not in err and "--gain" in err
    for library, words in LIBRARY_HINTS.items():
        assert for_command_line(f"x; {library}") == f"x; {words}"
        for option in re.findall(r"--[a-z-]+", words):
            assert option in cli._parser().format_help() or option in _solve_help()


def test_library_hints_are_the_library_messages():
    src = "".join(p.read_text() for p in (Path(optloc.__file__).parent).rglob("*.py")
                  if p.name != "_cli_methods.py")
    flat = " ".join(src.split()).replace('" "', "").replace("\" f\"", "")
    for library in LIBRARY_HINTS:
        assert library in flat, library


def _solve_help() -> str:
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.suppress(SystemExit):
        cli._parser().parse_args(["solve", "--help"])
    return buf.getvalue()


def test_an_exact_measure_that_the_shared_bound_rejects_is_inaccurate_not_a_budget():
    # a method whose own (exact) evaluation passes while the shared one at its estimate does not (in practice a
    # rounding disagreement at the floor; here forced) stopped early: "inaccurate", never "max_iterations"
    from optloc.distributed.base import IterativeMethod

    class Claims(IterativeMethod):
        method = "claims"
        exact_measure = True

        def start(self, x0):
            self.x = x0

        def step(self):
            return 0.0

        def estimate(self):
            return self.x

    anchored = optloc.build_system(optloc.load_problem(PROBLEMS / "fang2020_fig4.json")).anchored
    sol = Claims(anchored, tolerance=1e-8, max_iterations=50).solve()
    assert sol.status == "inaccurate" and sol.iterations == 1
    assert "rounding floor" in sol.stop_reason and sol.error_bound > 1e-8

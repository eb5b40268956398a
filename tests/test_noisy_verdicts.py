"""Noise cannot flip a verdict (issue 11): the rank test at random placements of the same records.

Every case is run with noise at several seeds and levels; exact data keep the test at the data.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from known_answers import PROBLEMS, load_bundled

from optloc import Problem, build_system, check_problem, load_problem
from optloc.cli import main
from optloc.exceptions import DegenerateGeometryWarning
from optloc.generators import random_network
from optloc.io import problem_to_dict
from optloc.localizability import is_exact, placement_verdict, random_placement
from optloc.pipeline import placement_check
from optloc.solvers import solve_closed_form
from optloc.solvers.partial import solve_masked

ALL_KINDS = ("relative_position", "distance", "bearing", "angle", "ratio")
#: The issue's noise on Fig. 5: 0.1 on the lengths, 1e-3 on the angles and ratios.
FIG5_NOISE = {"relative_position": 0.1, "distance": 0.1, "bearing": 0.001, "angle": 0.001, "ratio": 0.001}


def _fig5(*, anchors_off=(), anchors_on=(), noise=None, seed=None, tmp_path=None):
    doc = json.loads((PROBLEMS / "fang2020_fig5.json").read_text())
    for node in doc["nodes"]:
        if node["id"] in anchors_off:
            node["anchor"] = False
        if node["id"] in anchors_on:
            node["anchor"] = True
    if noise is not None:
        doc["noise"] = noise
    if seed is not None:
        doc["seed"] = seed
    if tmp_path is None:
        from optloc.io import problem_from_dict

        return problem_from_dict(doc)
    path = tmp_path / "fig5.json"
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("scale", [1.0, 1e-2])
def test_three_anchors_stay_unlocalizable_under_noise(seed, scale):
    noise = {k: v * scale for k, v in FIG5_NOISE.items()}
    prob = _fig5(anchors_off=[4], noise=noise, seed=seed)
    asm = build_system(prob)
    assert not asm.exact
    # the noisy matrix itself is nonsingular: the old verdict (and solver test) passed
    sol = solve_closed_form(asm.anchored)
    assert np.isfinite(sol.positions).all()
    rep = check_problem(asm)
    assert rep.basis == "random placements"
    assert not rep.localizable
    assert rep.tests["anchor_span"].passed is False  # a failed necessary condition never sits under "localizable"
    assert 5 in rep.exact_only_nodes  # node 5 lies in the anchors' plane: located only if that is exact
    assert set(rep.unlocalizable_nodes) == {n for n in prob.network.labels if n not in (1, 2, 3)}


def test_three_anchors_noise_free_keeps_the_exact_test():
    rep = check_problem(_fig5(anchors_off=[4]))
    assert rep.basis == "data" and not rep.localizable
    assert 5 not in rep.unlocalizable_nodes and rep.exact_only_nodes == []


def test_coplanar_anchors_under_noise():
    # anchors 1, 2, 3 and node 5 (all at z = 0) are coplanar; node 4 (z = 180) is freed
    rep = check_problem(_fig5(anchors_off=[4], anchors_on=[5], noise=FIG5_NOISE, seed=3))
    assert not rep.localizable and rep.tests["anchor_span"].passed is False


def test_exact_only_nodes_warn():
    with pytest.warns(DegenerateGeometryWarning, match="exact coplanar or colinear"):
        check_problem(_fig5(anchors_off=[4], noise=FIG5_NOISE, seed=0))


@pytest.mark.parametrize("name", ["fang2020_fig5", "random_mixed_100", "chen2022_fig2", "wu_gravity_20"])
def test_localizable_bundled_problems_stay_localizable_with_noise(name):
    prob = load_bundled(name)
    noise = {k: 0.01 for k in ALL_KINDS + ("z_angle", "ray_plane_angle", "gravity")}
    noisy = Problem(prob.network, noise=noise, seed=5, constraints=prob.constraints, name=prob.name)
    rep = check_problem(noisy)
    assert rep.basis == "random placements"
    assert rep.localizable, rep.unlocalizable_nodes


def test_user_rows_are_inside_the_guarantee():
    prob = load_bundled("fang2020_fig4")  # constraints given directly, no measurements: exact
    assert build_system(prob).exact
    asm = build_system(prob)
    v = placement_check(asm)
    assert v.user_rows == "inside" and v.all_localizable


@pytest.mark.parametrize("sigma", [1e-3, 1e-2, 1e-1])
def test_unlocalizable_random_network_at_scale_of_noise(sigma):
    net = random_network(120, degree=8, min_degree=4, seed=3, localizable=False)
    exact = check_problem(Problem(net), tests=["rank"])
    assert not exact.localizable
    rep = check_problem(Problem(net, noise=dict.fromkeys(ALL_KINDS, sigma), seed=4), tests=["rank"])
    assert not rep.localizable
    assert set(rep.unlocalizable_nodes) == set(exact.unlocalizable_nodes)


def test_random_network_defaults_are_localizable():
    for seed in range(3):
        net = random_network(100, seed=seed)
        assert check_problem(Problem(net), tests=["rank"]).localizable
        noisy = Problem(net, noise={"distance": 0.05, "angle": 0.01}, seed=seed)
        assert check_problem(noisy, tests=["rank"]).localizable


def test_is_exact_counts_a_missing_sigma_as_noise():
    prob = load_bundled("fang2020_fig5")
    meas = build_system(prob).measurements
    assert is_exact(meas)
    t = next(iter(meas.tables.values()))
    t.sigma[0] = np.nan
    assert not is_exact(meas)


def test_placements_are_reproducible_and_keep_anchors():
    prob = load_bundled("fang2020_fig5")
    net = prob.network
    a = random_placement(net.positions, net.anchors, np.random.default_rng(1))
    b = random_placement(net.positions, net.anchors, np.random.default_rng(1))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert np.array_equal(a[0][net.anchors], net.positions[net.anchors])
    asm = build_system(prob)
    v1 = placement_verdict(asm.measurements, asm.rebuild, net.positions, net.anchors, seed=7)
    v2 = placement_verdict(asm.measurements, asm.rebuild, net.positions, net.anchors, seed=7)
    assert v1.nullities == v2.nullities and np.array_equal(v1.placements[0][0], v2.placements[0][0])


def test_masked_solve_is_covariant_under_rigid_motions():
    prob = _fig5(anchors_off=[4], noise=FIG5_NOISE, seed=1)
    asm = build_system(prob)
    unloc = np.zeros(prob.network.n, bool)
    unloc[[prob.network.labels.index(x) for x in check_problem(asm, tests=["rank"]).unlocalizable_nodes]] = True
    rot = np.linalg.qr(np.random.default_rng(0).standard_normal((3, 3)))[0]
    t = np.array([1e3, -50.0, 7.0])
    sol = solve_masked(asm.anchored, unloc)
    moved = asm.system.anchored(prob.network.anchors, prob.network.positions[prob.network.anchors] @ rot.T + t)
    sol2 = solve_masked(moved, unloc)
    ok = np.isfinite(sol.positions).all(axis=1)
    assert np.allclose(sol2.positions[ok], sol.positions[ok] @ rot.T + t, atol=1e-6)
    assert np.array_equal(ok, np.isfinite(sol2.positions).all(axis=1))


# ------------------------------------------------------------------ command line
def test_cli_noisy_three_anchors_exits_1(tmp_path, capsys):
    path = _fig5(anchors_off=[4], noise=FIG5_NOISE, seed=0, tmp_path=tmp_path)
    assert main(["solve", str(path), "--no-refine"]) == 1  # the linear estimate follows the placement verdict
    err = capsys.readouterr().err
    assert "random placements" in err and "4, 5, 6" in err
    # the refined estimate follows the second verdict: the measurements determine every node, so the
    # network is never called unlocalizable; from three located nodes the fit may fail (a method limit, 3)
    assert main(["solve", str(path)]) in (0, 3)
    capsys.readouterr()
    assert main(["check", str(path)]) == 1
    out = capsys.readouterr().out
    assert out.startswith("not localizable") and "at random placements" in out
    assert main(["solve", str(path), "--partial", "--json", "--no-refine"]) == 1
    doc = json.loads(capsys.readouterr().out)
    assert doc["estimates"] == {} and 4 in doc["unlocalizable_nodes"]


def test_cli_check_json_reports_the_basis(tmp_path, capsys):
    path = _fig5(noise=FIG5_NOISE, seed=0, tmp_path=tmp_path)
    assert main(["check", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["basis"] == "random placements" and doc["tests"]["rank_at_data"]["passed"] is True


def test_broken_pipe_is_quiet():
    proc = subprocess.Popen([sys.executable, "-m", "optloc.cli", "solve", str(PROBLEMS / "random_mixed_100.json")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()
    assert proc.wait(timeout=120) == 141
    assert b"Traceback" not in proc.stderr.read()


# ------------------------------------------------------------------ property
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**16), log_sigma=st.floats(-6, -1), kind=st.sampled_from(ALL_KINDS + ("mixed",)))
def test_noise_never_makes_an_unlocalizable_network_localizable(seed, log_sigma, kind):
    net = random_network(25, degree=5, min_degree=3, sensors=kind, seed=seed, localizable=False)
    asm0 = build_system(Problem(net))
    if placement_check(asm0).all_localizable:
        return  # this draw is localizable: nothing to test
    sigma = 10.0**log_sigma
    noisy = Problem(net, noise=dict.fromkeys(ALL_KINDS, sigma), seed=seed + 1)
    assert not check_problem(noisy, tests=["rank"]).localizable


def test_noisy_problem_round_trips_through_a_file(tmp_path):
    net = random_network(40, seed=2)
    prob = Problem(net, noise={"distance": 0.01, "angle": 0.01}, seed=3)
    path = tmp_path / "p.json"
    path.write_text(json.dumps(problem_to_dict(prob)))
    assert main(["check", str(path)]) == 0
    assert load_problem(path).noise == {"distance": 0.01, "angle": 0.01}


# ------------------------------------------------------------------ refinement at the command line
def test_cli_refines_noisy_files_by_default(tmp_path, capsys):
    path = _fig5(noise={"distance": 0.1, "angle": 0.001}, seed=0, tmp_path=tmp_path)
    assert main(["solve", str(path), "--json"]) == 0
    refined = json.loads(capsys.readouterr().out)
    assert refined["method"] == "refine" and refined["linear"] == "closed_form:partial"
    assert set(refined["std"]) == set(refined["estimates"]) and all(v > 0 for v in refined["std"].values())
    assert main(["solve", str(path), "--json", "--no-refine"]) == 0
    linear = json.loads(capsys.readouterr().out)
    assert "std" not in linear
    assert refined["rmse"] < 0.1 * linear["rmse"]  # 2.5e-4 vs 0.44 on a network of side 400
    assert main(["solve", str(path)]) == 0
    assert "std" in capsys.readouterr().out.splitlines()[1]


def test_cli_refines_a_range_network_from_the_stitched_start(tmp_path, capsys):
    # the linear estimate of a noisy distance-only network is tens of units off; the stitched start is not
    net = random_network(120, n_anchors=8, degree=12, sensors="distance", seed=4, localizable=False)
    path = tmp_path / "d.json"
    path.write_text(json.dumps(problem_to_dict(Problem(net, noise={"distance": 0.05}, seed=5))))
    assert main(["solve", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["start"] == "stitched" and out["rmse"] < 0.2
    assert main(["solve", str(path), "--json", "--no-refine", "--partial"]) == 1
    assert json.loads(capsys.readouterr().out)["rmse"] > 10 * out["rmse"]


def test_cli_refine_applies_to_measurements_and_the_closed_form(capsys):
    assert main(["solve", str(PROBLEMS / "fang2020_fig4.json"), "--refine"]) == 2
    assert "no measurements" in capsys.readouterr().err
    assert main(["solve", str(PROBLEMS / "fang2020_fig5.json"), "--refine", "--method", "admm"]) == 2
    assert "--refine: applies to --method closed_form" in capsys.readouterr().err
    assert main(["solve", str(PROBLEMS / "fang2020_fig5.json"), "--refine", "--json"]) == 0  # exact data: unchanged
    assert json.loads(capsys.readouterr().out)["rmse"] < 1e-8


# ------------------------------------------------------------------ unreadable files (issue 14, first cases)
@pytest.mark.parametrize("payload, fragment", [
    ("latin1", "not UTF-8 text"),
    ("utf16", "not UTF-8 text"),
    ("nested", "nested too deeply"),
])
def test_unreadable_files_are_clean_errors(tmp_path, capsys, payload, fragment):
    text = (PROBLEMS / "fang2020_fig4.json").read_text()
    data = {"latin1": text.replace('"name": "', '"name": "caf\u00e9 ').encode("latin-1"),
            "utf16": text.encode("utf-16"),
            "nested": ("[" * 100_000 + "]" * 100_000).encode()}[payload]
    path = tmp_path / "bad.json"
    path.write_bytes(data)
    for command in ("solve", "check"):
        assert main([command, str(path)]) == 2
        err = capsys.readouterr().err
        assert fragment in err and "Traceback" not in err and err.count("\n") == 1


@pytest.mark.parametrize("sigma", [-0.1, float("nan"), "0.1", True, [0.1]])
def test_a_record_sigma_is_checked(tmp_path, capsys, sigma):
    doc = problem_to_dict(build_problem_with_records())
    doc["measurements"][0]["sigma"] = sigma
    path = tmp_path / "p.json"
    path.write_text(json.dumps(doc))
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err
    assert "measurements[0].sigma" in err and "finite number >= 0" in err


def test_a_negative_seed_is_refused(tmp_path, capsys):
    doc = json.loads((PROBLEMS / "fang2020_fig5.json").read_text())
    doc["seed"] = -1
    path = tmp_path / "p.json"
    path.write_text(json.dumps(doc))
    assert main(["solve", str(path)]) == 2
    assert "seed: expected an integer >= 0, got -1" in capsys.readouterr().err


def build_problem_with_records() -> Problem:
    asm = build_system(load_bundled("fang2020_fig5"))
    return Problem(asm.network, measurements=asm.measurements, name="fig5 with records")


@pytest.mark.parametrize("new_id", [5, "5"])
def test_ids_that_collide_as_text_are_refused(tmp_path, capsys, new_id):
    # 5 and "5" would share the key "5" in solve --json: one estimate would silently disappear
    doc = json.loads((PROBLEMS / "fang2020_fig5.json").read_text())
    assert doc["nodes"][4]["id"] == 5
    doc["nodes"][-1]["id"] = new_id
    path = tmp_path / "p.json"
    path.write_text(json.dumps(doc))
    assert main(["solve", str(path), "--json"]) == 2
    err = capsys.readouterr().err
    assert f"nodes[{len(doc['nodes']) - 1}].id: duplicate node id: {new_id!r} collides with the id 5 of nodes[4]" in err


def test_simulation_names_the_nodes_without_a_position(tmp_path, capsys):
    doc = json.loads((PROBLEMS / "fang2020_fig5.json").read_text())
    doc["nodes"][6]["position"] = None  # a free node, in a file without measurement records
    path = tmp_path / "p.json"
    path.write_text(json.dumps(doc))
    assert main(["solve", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"node(s) {doc['nodes'][6]['id']!r} have none" in err and err.count("\n") == 1

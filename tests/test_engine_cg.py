"""Two-level CG in the partitioned engine: one exchange and one reduction a round (issue 16, item 1)."""

from __future__ import annotations

import numpy as np
import pytest
from engine_helpers import mpi_missing, mpiexec
from known_answers import PROBLEMS

import optloc
from optloc.cli import main as cli_main
from optloc.distributed.cg import solve_cg
from optloc.distributed.coarse import coarse_space
from optloc.distributed.engine import solve_partitioned
from optloc.generators import random_network


@pytest.fixture(scope="module")
def networks():
    out = {}
    for name, kw in {"scalar": {"sensors": "relative_position"}, "block": {"gravity": 0.3}}.items():
        net = random_network(150, n_anchors=8, degree=12, seed=4, **kw)
        out[name] = (net, optloc.build_system(optloc.Problem(net, noise={"relative_position": 0.01,
                                                                         "gravity": 0.01}, seed=2)).anchored)
    return out


@pytest.mark.parametrize("name, n_parts", [("scalar", 1), ("scalar", 3), ("block", 3)])
def test_partitioned_cg_is_two_level_cg(networks, name, n_parts):
    net, anchored = networks[name]
    assert anchored.system.is_scalar == (name == "scalar")
    cs = coarse_space(anchored)
    ref = solve_cg(anchored, preconditioner="two_level", coarse=cs, tolerance=1e-9)
    sol = solve_partitioned(anchored, method="cg", n_parts=n_parts, tolerance=1e-9)
    assert sol.status == "optimal" and sol.method == "cg:inprocess"
    # the same iteration: a round per step, plus the A-DEF2 start's round; iterates equal up to summation order
    assert abs(sol.iterations - (ref.iterations + 1)) <= 1
    scale = np.abs(net.positions).max()
    np.testing.assert_allclose(sol.positions, ref.positions, atol=1e-7 * scale)
    closed = optloc.solve_closed_form(anchored)
    np.testing.assert_allclose(sol.positions, closed.positions, atol=1e-7 * scale)
    assert sol.info["coarse_dim"] == cs.dim


def test_partitioned_cg_needs_far_fewer_rounds_than_admm(networks):
    _, anchored = networks["scalar"]
    cg = solve_partitioned(anchored, method="cg", n_parts=2, tolerance=1e-6)
    admm = solve_partitioned(anchored, method="admm", n_parts=2, tolerance=1e-6,
                             max_iterations=10 * cg.info["rounds"])
    assert cg.status == "optimal" and admm.status == "max_iterations"  # ADMM needs more than 10x the rounds


def test_partitioned_cg_resumes_from_checkpoints(networks, tmp_path):
    _, anchored = networks["block"]
    full = solve_partitioned(anchored, method="cg", n_parts=2, tolerance=1e-9)
    ck = tmp_path / "ck"
    part = solve_partitioned(anchored, method="cg", n_parts=2, tolerance=1e-9, max_iterations=10,
                             checkpoint_dir=ck, checkpoint_every=5)
    assert part.status == "max_iterations"
    again = solve_partitioned(anchored, method="cg", n_parts=2, tolerance=1e-9, checkpoint_dir=ck,
                              checkpoint_every=5, resume=True)
    assert again.info["resumed_from"] == 10 and again.iterations == full.iterations
    np.testing.assert_allclose(again.positions, full.positions, rtol=0, atol=1e-12 * np.abs(full.positions).max())


@pytest.mark.skipif(mpi_missing() is not None, reason=str(mpi_missing()))
def test_mpiexec_two_ranks_match_in_process(tmp_path):
    solve = ["solve", PROBLEMS / "random_mixed_100.json", "--method", "cg", "--tol", "1e-9"]
    assert cli_main([str(a) for a in [*solve, "--engine", "inprocess", "--out", tmp_path / "local.npz"]]) == 0
    local = np.load(tmp_path / "local.npz")
    run = mpiexec([*solve, "--engine", "mpi", "--out", tmp_path / "mpi.npz"])
    assert run.returncode == 0, run.stderr[-2000:]
    got = np.load(tmp_path / "mpi.npz")
    assert int(got["iterations"]) == int(local["iterations"])
    np.testing.assert_allclose(got["positions"], local["positions"], rtol=0,
                               atol=1e-10 * np.abs(local["positions"]).max())

"""``optloc solve --engine``: the engine's options, exit codes, ``--out``, and the MPI path under mpiexec."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from engine_helpers import REPO, mpi_missing, mpiexec, optloc_lines
from known_answers import PROBLEMS

from optloc.cli import main
from optloc.distributed.engine import solve_partitioned
from optloc.io import load_problem
from optloc.pipeline import build_system

FIG2 = PROBLEMS / "chen2022_fig2.json"
ADMM = ["--method", "admm", "--engine", "inprocess"]
needs_mpi = pytest.mark.skipif(mpi_missing() is not None, reason=str(mpi_missing()))


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(err: str, *fragments: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("optloc: ") and "Traceback" not in err, err
    for f in fragments:
        assert f in lines[0], lines[0]


@pytest.fixture
def isolated(tmp_path):
    """Fig. 4 plus a free node "x" that no constraint touches (exact data)."""
    doc = json.loads((PROBLEMS / "fang2020_fig4.json").read_text())
    doc["nodes"].append({"id": "x", "position": [5, 5, 5], "anchor": False, "sensor": None})
    path = tmp_path / "isolated.json"
    path.write_text(json.dumps(doc))
    return path


@pytest.fixture
def noisy_isolated(tmp_path):
    """Fig. 5 with noisy measurements and an isolated free node "x" (the placement verdict's path)."""
    doc = json.loads((PROBLEMS / "fang2020_fig5.json").read_text())
    doc["noise"] = {"relative_position": 0.01, "distance": 0.01, "bearing": 0.001, "angle": 0.001, "ratio": 0.001}
    doc["nodes"].append({"id": "x", "position": [5, 5, 5], "anchor": False, "sensor": None})
    path = tmp_path / "noisy_isolated.json"
    path.write_text(json.dumps(doc))
    return path


def _checkpoints(directory, n_parts=2):
    """Checkpoints at rounds 40 and 80 of an unconverged ADMM run on Fig. 2, as ``optloc solve`` builds it."""
    anchored = build_system(load_problem(FIG2), displacement={"mode": "nullspace"}).anchored
    solve_partitioned(anchored, n_parts=n_parts, max_iterations=100, checkpoint_dir=directory, checkpoint_every=40)
    return directory


# ------------------------------------------------------------------ one command line
@pytest.mark.parametrize("argv, message", [
    (["--method", "admm", "--resume"], "--resume: applies to --engine inprocess/mpi"),
    (["--method", "admm", "--checkpoint-dir", "ck"], "--checkpoint-dir: applies to --engine inprocess/mpi"),
    (["--method", "gradient", "--checkpoint-every", "5"], "--checkpoint-every: applies to --engine"),
    (["--out", "x.npz"], "--out: applies to --engine inprocess/mpi"),
    ([*ADMM, "--resume"], "--resume: needs --checkpoint-dir"),
    (["--method", "admm", "--engine", "mpi", "--resume"], "--resume: needs --checkpoint-dir"),
    ([*ADMM, "--checkpoint-every", "5"], "--checkpoint-every: needs --checkpoint-dir"),
    ([*ADMM, "--checkpoint-dir", "ck", "--checkpoint-every", "0"], "--checkpoint-every: expected a positive number"),
    ([*ADMM, "--checkpoint-dir", "ck"], "--checkpoint-dir: needs --checkpoint-every N (to write checkpoints) or "
                                        "--resume"),
])
def test_engine_options_outside_their_use_are_usage_errors(capsys, tmp_path, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    code, out, err = run(capsys, "solve", FIG2, *argv)
    assert code == 2 and out == "" and not list(tmp_path.iterdir())
    assert_one_line_error(err, message)


def test_the_engine_module_is_no_command_line_any_more():
    run = subprocess.run([sys.executable, "-m", "optloc.distributed.engine", str(FIG2)], capture_output=True,
                         text=True, timeout=60, cwd=REPO)
    assert run.returncode == 2 and run.stdout == "" and "Traceback" not in run.stderr
    lines = optloc_lines(run.stderr)  # (Python's runpy may warn too: the package imports the module)
    assert len(lines) == 1 and "is gone" in lines[0], run.stderr
    assert "optloc solve FILE --method admm|gradient --engine mpi|inprocess" in lines[0]


def test_checkpoint_and_resume_on_the_command_line(capsys, tmp_path):
    ck = tmp_path / "ck"
    code, out, err = run(capsys, "solve", FIG2, *ADMM, "--checkpoint-dir", ck, "--checkpoint-every", "40",
                         "--max-iter", "100")
    assert code == 3 and sorted(p.name for p in ck.iterdir()) == [f"rank{r}_gen{g}.npz" for r in (0, 1)
                                                                  for g in (0, 1)]
    code, out, err = run(capsys, "solve", FIG2, *ADMM, "--checkpoint-dir", ck, "--resume", "--json")
    doc = json.loads(out)
    assert code == 0 and doc["status"] == "optimal" and doc["resumed_from"] == 80 and err == ""
    code, out, err = run(capsys, "solve", FIG2, *ADMM, "--checkpoint-dir", ck, "--resume")
    assert code == 0 and "resumed from round 80" in out


def test_out_holds_every_node_when_all_are_located(capsys, tmp_path):
    target = tmp_path / "est"  # written under this very name (np.savez would append .npz)
    code, out, err = run(capsys, "solve", FIG2, *ADMM, "--tol", "1e-10", "--out", target)
    assert code == 0
    got = np.load(target)
    net = load_problem(FIG2).network
    assert got["labels"].tolist() == [str(x) for x in net.labels] and got["free"].tolist() == net.free.tolist()
    np.testing.assert_allclose(got["positions"], net.positions, atol=1e-6)
    assert int(got["resumed_from"]) == -1 and int(got["iterations"]) > 0


def test_an_unwritable_out_is_a_clean_error_before_any_estimate(capsys, tmp_path):
    code, out, err = run(capsys, "solve", FIG2, *ADMM, "--out", tmp_path / "no such dir" / "x.npz")
    assert code == 2 and out == ""
    assert_one_line_error(err, "--out: cannot write", "no such dir")


# ------------------------------------------------------------------ exit codes as optloc solve without an engine
def test_not_converged_exits_3_and_writes_no_estimates(capsys, tmp_path):
    code, out, err = run(capsys, "solve", FIG2, *ADMM, "--max-iter", "5", "--out", tmp_path / "x.npz", "--json")
    doc = json.loads(out)
    assert code == 3 and doc["estimates"] == {} and doc["status"] == "max_iterations"
    assert_one_line_error(err, "admm:inprocess did not converge", "raise --max-iter")
    assert not (tmp_path / "x.npz").exists()
    assert run(capsys, "solve", FIG2, "--method", "admm", "--max-iter", "5")[0] == 3  # the same without an engine


@pytest.mark.parametrize("fixture", ["isolated", "noisy_isolated"])
def test_an_unlocalizable_network_exits_1_and_writes_no_estimates(capsys, tmp_path, request, fixture):
    path = request.getfixturevalue(fixture)
    code, out, err = run(capsys, "solve", path, *ADMM, "--out", tmp_path / "x.npz", "--json")
    doc = json.loads(out)
    assert code == 1 and doc["estimates"] == {} and doc["unlocalizable_nodes"] == ["x"]
    assert_one_line_error(err, "'x'")
    assert not (tmp_path / "x.npz").exists()
    assert run(capsys, "solve", path, "--method", "admm")[0] == 1  # the same without an engine


# ------------------------------------------------------------------ bad checkpoints on the command line
def test_a_corrupt_checkpoint_is_one_clean_line(capsys, tmp_path):
    ck = _checkpoints(tmp_path / "ck")
    (ck / "rank1_gen0.npz").write_bytes(b"garbage")
    code, out, err = run(capsys, "solve", FIG2, *ADMM, "--checkpoint-dir", ck, "--resume")
    assert code == 2 and out == ""
    assert_one_line_error(err, "optloc: error: resume: rank 1:", "rank1_gen0.npz: not a checkpoint (.npz) file")


def test_checkpoints_of_another_rank_count_are_one_clean_line(capsys, tmp_path):
    ck = _checkpoints(tmp_path / "ck", n_parts=3)
    code, out, err = run(capsys, "solve", FIG2, *ADMM, "--checkpoint-dir", ck, "--resume")
    assert code == 2 and out == ""
    assert_one_line_error(err, "written by a run on 3 partitions (ranks); this run has 2")


def test_checkpoints_of_another_problem_are_one_clean_line(capsys, tmp_path):
    ck = _checkpoints(tmp_path / "ck")
    doc = json.loads(FIG2.read_text())
    doc["nodes"][0]["position"][0] += 1.0  # an anchor moved
    other = tmp_path / "other.json"
    other.write_text(json.dumps(doc))
    code, out, err = run(capsys, "solve", other, *ADMM, "--checkpoint-dir", ck, "--resume")
    assert code == 2 and out == ""
    assert_one_line_error(err, "written for another problem")


# ------------------------------------------------------------------ under mpiexec
def _assert_one_job_line(run, code, *fragments):
    lines = optloc_lines(run.stderr)
    assert run.returncode == code, run.stderr[-2000:]
    assert len(lines) == 1 and "Traceback" not in run.stderr, run.stderr[-2000:]
    for f in fragments:
        assert f in lines[0], lines[0]


@needs_mpi
def test_mpiexec_corrupt_checkpoint_is_one_error_on_every_rank_not_a_deadlock(tmp_path):
    ck = _checkpoints(tmp_path / "ck")
    (ck / "rank1_gen1.npz").write_bytes(b"garbage")  # rank 1's file only: rank 0's are fine
    got = mpiexec(["solve", FIG2, "--method", "admm", "--engine", "mpi", "--checkpoint-dir", ck, "--resume"],
                  timeout=60)
    _assert_one_job_line(got, 2, "optloc: error: resume: rank 1:", "rank1_gen1.npz: not a checkpoint")
    assert got.stdout == ""


@needs_mpi
def test_mpiexec_checkpoints_of_another_rank_count_are_one_error(tmp_path):
    ck = _checkpoints(tmp_path / "ck", n_parts=3)
    got = mpiexec(["solve", FIG2, "--method", "admm", "--engine", "mpi", "--checkpoint-dir", ck, "--resume"],
                  timeout=60)
    _assert_one_job_line(got, 2, "written by a run on 3 partitions (ranks); this run has 2")


@needs_mpi
def test_mpiexec_resumes_from_in_process_checkpoints(tmp_path):
    ck = _checkpoints(tmp_path / "ck")
    got = mpiexec(["solve", FIG2, "--method", "admm", "--engine", "mpi", "--checkpoint-dir", ck, "--resume",
                   "--json"], timeout=60)
    assert got.returncode == 0, got.stderr[-2000:]
    doc = json.loads(got.stdout)  # one document: rank 0's
    assert doc["resumed_from"] == 80 and doc["status"] == "optimal" and doc["method"] == "admm:mpi"


@needs_mpi
@pytest.mark.parametrize("case", ["bad file", "not converged", "unlocalizable"])
def test_mpiexec_exit_codes_and_one_line_per_job(tmp_path, isolated, case):
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    out = tmp_path / "x.npz"
    file, extra, code, fragment = {
        "bad file": (bad, [], 2, "not valid JSON"),
        "not converged": (FIG2, ["--max-iter", "5", "--out", out], 3, "admm:mpi did not converge"),
        "unlocalizable": (isolated, ["--out", out], 1, "'x'"),
    }[case]
    got = mpiexec(["solve", file, "--method", "admm", "--engine", "mpi", *extra], timeout=60)
    _assert_one_job_line(got, code, fragment)
    assert got.stdout == "" and not out.exists()

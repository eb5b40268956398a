"""Partitioned engine: same iterates as ADMM, transports agree, partitioning, checkpoint and resume, MPI."""

import sys
import warnings

import numpy as np
import pytest
from engine_helpers import FailingInProcessTransport, mpi_missing, mpiexec
from known_answers import PROBLEMS, load_system

import optloc.distributed._transport_mpi as transport_mpi
from optloc.cli import main as cli_main
from optloc.distributed.admm import solve_admm
from optloc.distributed.engine import (
    InProcessTransport,
    RankFailure,
    coupling_graph,
    partition_nodes,
    solve_partitioned,
)
from optloc.exceptions import CheckpointError, InputError, OptlocWarning


def _cut(system, anchors, labels):
    free = np.flatnonzero(labels >= 0)
    g = coupling_graph(system.anchored(labels < 0)).tocoo()
    lab = labels[free]
    return int((lab[g.row] != lab[g.col]).sum() // 2)


@pytest.mark.parametrize("name, n_parts", [("fang2020_fig5.json", 3), ("chen2022_fig2.json", 2),
                                           ("wu_gravity_20.json", 4), ("fang2020_fig4.json", 1)])
def test_partitioned_admm_reproduces_admm(name, n_parts):
    if not (PROBLEMS / name).exists():
        pytest.skip(f"{name} not bundled yet")
    system, net = load_system(name)
    ref = solve_admm(system.anchored(net.anchors, net.positions), tolerance=1e-9)
    sol = solve_partitioned(system.anchored(net.anchors, net.positions), n_parts=n_parts, tolerance=1e-9)
    assert sol.status == "optimal" and sol.iterations == ref.iterations
    scale = np.abs(ref.positions).max()
    np.testing.assert_allclose(sol.positions, ref.positions, rtol=0, atol=1e-12 * scale)


def test_partitioned_gradient_is_the_gradient_law():
    system, net = load_system("fang2020_fig5.json")
    part = system.partition(net.anchors)
    pa = net.positions[net.anchors]
    step = 1.0 / abs(part.K_ff).sum(axis=1).max()
    x = np.zeros((part.free.size, 3))
    for _ in range(60):
        x = x - step * (part.K_ff @ x + part.K_fa @ pa)
    sol = solve_partitioned(system.anchored(net.anchors, net.positions), method="gradient", n_parts=3,
                            max_iterations=60)
    assert sol.status == "max_iterations" and sol.info["step"] == pytest.approx(step)
    np.testing.assert_allclose(sol.positions[part.free], x, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("metis", [True, False])
def test_partition_is_balanced_with_few_cuts(metis, monkeypatch):
    if metis:
        pytest.importorskip("pymetis")
    else:
        monkeypatch.setitem(sys.modules, "pymetis", None)  # force the networkx fallback
    system, net = load_system("random_mixed_100.json")
    labels = partition_nodes(system.anchored(net.anchors), 4, seed=0)
    sizes = np.bincount(labels[labels >= 0])
    assert labels[net.anchors].tolist() == [-1] * int(net.anchors.sum())
    assert sizes.size == 4 and sizes.max() <= 1.25 * sizes.min()
    rng = np.random.default_rng(0)
    shuffled = labels.copy()
    shuffled[labels >= 0] = rng.permutation(labels[labels >= 0])
    assert _cut(system, net.anchors, labels) < 0.7 * _cut(system, net.anchors, shuffled)


def test_restart_after_rank_failure_reaches_same_answer(tmp_path, monkeypatch):
    system, net = load_system("chen2022_fig2.json")
    clean = solve_partitioned(system.anchored(net.anchors, net.positions), n_parts=2, tolerance=1e-9)
    with pytest.raises(RankFailure, match="partition 1 failed at round 157"):
        solve_partitioned(system.anchored(net.anchors, net.positions), n_parts=2, tolerance=1e-9,
                          checkpoint_dir=tmp_path, checkpoint_every=50, transport=FailingInProcessTransport(1, 157))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rank0_gen0.npz", "rank0_gen1.npz",
                                                          "rank1_gen0.npz", "rank1_gen1.npz"]
    resumed = solve_partitioned(system.anchored(net.anchors, net.positions), n_parts=2, tolerance=1e-9,
                                checkpoint_dir=tmp_path, checkpoint_every=50, resume=True)
    assert resumed.info["resumed_from"] == 150
    assert resumed.iterations == clean.iterations
    np.testing.assert_array_equal(resumed.positions, clean.positions)


def test_the_library_carries_no_failure_hook():
    for cls in (InProcessTransport, transport_mpi.MPITransport):
        assert not [name for name in dir(cls) if "fail" in name.lower()], cls
    engine_source = (PROBLEMS.parent / "optloc" / "distributed").glob("*.py")
    assert not [p.name for p in engine_source if "fail_at" in p.read_text() or "fail-at" in p.read_text()]


def test_a_transport_must_match_the_engine():
    system, net = load_system("fang2020_fig4.json")
    with pytest.raises(InputError, match="transport: a 'inprocess' transport, but engine='mpi'"):
        solve_partitioned(system.anchored(net.anchors, net.positions), engine="mpi", transport=InProcessTransport())


# ------------------------------------------------------------------ checkpoints: every bad set is a clean error
@pytest.fixture(scope="module")
def fig2():
    system, net = load_system("chen2022_fig2.json")
    return system.anchored(net.anchors, net.positions)


@pytest.fixture
def saved(fig2, tmp_path):
    """Checkpoints of a 2-partition ADMM run stopped at round 100 (rounds 40 and 80 saved)."""
    sol = solve_partitioned(fig2, n_parts=2, max_iterations=100, checkpoint_dir=tmp_path, checkpoint_every=40)
    assert sol.status == "max_iterations"
    return tmp_path


def _resume(anchored, directory, **kw):
    return solve_partitioned(anchored, **{"n_parts": 2, "tolerance": 1e-9, "checkpoint_dir": directory,
                                          "resume": True, **kw})


def test_resume_from_checkpoints_matches_the_uninterrupted_run(fig2, saved):
    clean = solve_partitioned(fig2, n_parts=2, tolerance=1e-9)
    resumed = _resume(fig2, saved)
    assert resumed.info["resumed_from"] == 80 and resumed.iterations == clean.iterations
    np.testing.assert_array_equal(resumed.positions, clean.positions)


def _garbage(path):
    path.write_bytes(b"\x00 not a zip file")


def _truncated(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _flipped(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0xFF  # inside an array: the zip's CRC no longer matches
    path.write_bytes(bytes(data))


def _empty(path):
    path.write_bytes(b"")


def _foreign(path):
    np.savez(path, x=np.zeros((2, 3)))


def _nan_state(path):
    with np.load(path) as f:
        data = dict(f)
    data["z"][0, 0] = np.nan
    np.savez(path, **data)


def _other_rank(path):
    path.write_bytes((path.parent / "rank0_gen0.npz").read_bytes())


@pytest.mark.parametrize("corrupt, message", [
    (_garbage, "rank1_gen0.npz: not a checkpoint (.npz) file"),
    (_truncated, "rank1_gen0.npz: not a checkpoint (.npz) file"),
    (_flipped, "rank1_gen0.npz: unreadable checkpoint (BadZipFile"),
    (_empty, "rank1_gen0.npz: not a checkpoint (.npz) file"),
    (_foreign, "rank1_gen0.npz: not a checkpoint of this engine (no field x_prev, z, u, round"),
    (_nan_state, "rank1_gen0.npz: field 'z' holds non-finite values"),
    (_other_rank, "rank1_gen0.npz: holds the state of rank 0, not of rank 1"),
])
def test_a_corrupt_checkpoint_file_is_a_clean_error_naming_rank_and_file(fig2, saved, corrupt, message):
    corrupt(saved / "rank1_gen0.npz")
    with pytest.raises(CheckpointError, match=r"^resume: rank 1: .*") as err:
        _resume(fig2, saved)
    assert message in str(err.value)


def _shifted_anchor(anchored):
    pa = anchored.anchor_positions.copy()
    pa[0, 0] += 1e-9
    return anchored.system.anchored(anchored.anchors, pa)


@pytest.mark.parametrize("change, message", [
    ({"n_parts": 3}, "rank 0: {d}/rank0_gen0.npz: written by a run on 2 partitions (ranks); this run has 3"),
    ({"method": "gradient"}, "written by method 'admm', not 'gradient'"),
    ({"rho": 2.5}, "written with rho = "),
    ({"problem": _shifted_anchor}, "written for another problem (its constraints, anchors or anchor positions"),
    ({"labels": np.array([-1, -1, 1, 1, 0, 0])}, "written for another partition of the nodes"),
])
def test_checkpoints_of_another_run_are_refused(fig2, saved, change, message):
    anchored = change.pop("problem", lambda a: a)(fig2)
    with pytest.raises(CheckpointError, match="^resume: ") as err:
        _resume(anchored, saved, **change)
    assert message.format(d=saved) in str(err.value)


def test_checkpoints_of_more_ranks_than_this_run_are_refused(fig2, tmp_path):
    solve_partitioned(fig2, n_parts=3, max_iterations=50, checkpoint_dir=tmp_path, checkpoint_every=40)
    for name in ("rank0_gen1.npz", "rank1_gen1.npz", "rank2_gen1.npz"):
        assert (tmp_path / name).exists()
    with pytest.raises(CheckpointError, match="written by a run on 3 partitions"):
        _resume(fig2, tmp_path)
    # even with rank 0's and 1's files gone stale-free, the files of a rank this run lacks are named
    for f in tmp_path.glob("rank[01]_*"):
        f.unlink()
    with pytest.raises(CheckpointError, match=f"{tmp_path}: holds checkpoints of rank 2, but this run has 2"):
        _resume(fig2, tmp_path)


def test_an_incomplete_checkpoint_set_is_refused(fig2, saved):
    (saved / "rank1_gen1.npz").unlink()  # rank 1 has round 80 only... (gen1 holds round 40)
    assert _resume(fig2, saved).info["resumed_from"] == 80  # the latest round both saved
    for f in saved.glob("rank1_*"):
        f.unlink()
    with pytest.raises(CheckpointError, match=f"resume: {saved} has no checkpoint of rank\\(s\\) 1"):
        _resume(fig2, saved)


def test_checkpoints_with_no_common_round_are_refused(fig2, saved):
    (saved / "rank1_gen0.npz").unlink()  # rank 1 keeps round 40 (gen 1), rank 0 ...
    (saved / "rank0_gen1.npz").unlink()  # ... keeps round 80 (gen 0)
    with pytest.raises(CheckpointError, match=r"no round saved by every rank \(rank 0: 80; rank 1: 40\)"):
        _resume(fig2, saved)


def test_resume_with_nothing_saved_starts_from_round_0_with_a_warning(fig2, tmp_path):
    with pytest.warns(OptlocWarning, match="no checkpoint in .*; starting from round 0"):
        sol = _resume(fig2, tmp_path / "none yet")
    assert sol.status == "optimal" and sol.info["resumed_from"] is None


def test_resume_at_the_budget_returns_the_saved_iterate(fig2, saved):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sol = _resume(fig2, saved, max_iterations=80)
    assert sol.info["resumed_from"] == 80 and sol.info["rounds"] == 80 and sol.status == "max_iterations"


def test_an_unwritable_checkpoint_directory_is_a_clean_error(fig2, tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(CheckpointError, match="checkpoint: rank 0: cannot create .*file/ck"):
        solve_partitioned(fig2, n_parts=2, checkpoint_dir=tmp_path / "file" / "ck", checkpoint_every=10)


def test_a_failed_checkpoint_write_is_a_clean_error(fig2, tmp_path):
    (tmp_path / "rank1_gen1.npz").mkdir()  # os.replace onto a directory fails
    with pytest.raises(CheckpointError, match="checkpoint: rank 1: cannot write a checkpoint in"):
        solve_partitioned(fig2, n_parts=2, checkpoint_dir=tmp_path, checkpoint_every=10)


class _TwoRanks(InProcessTransport):
    """Rank ``rank`` of two, the other rank's checkpoint verdicts given: the collective decision, in-process."""

    def __init__(self, rank, other):
        self.rank, self.other = rank, other

    def partitions(self, n_parts):
        return 2, [self.rank]

    def allgather(self, obj):
        other = self.other.pop(0)
        return [obj, other] if self.rank == 0 else [other, obj]


def test_every_rank_takes_the_same_decision_before_any_round(fig2, saved):
    """Rank 0's files are fine, rank 1's are not: rank 0 raises too, on the shared verdicts, before exchanging."""
    _garbage(saved / "rank1_gen0.npz")
    bad = [f"rank 1: {saved / 'rank1_gen0.npz'}: not a checkpoint (.npz) file"]
    with pytest.raises(CheckpointError, match="rank1_gen0.npz: not a checkpoint") as err0:
        _resume(fig2, saved, engine="inprocess", transport=_TwoRanks(0, [bad]))
    with pytest.raises(CheckpointError) as err1:
        _resume(fig2, saved, engine="inprocess", transport=_TwoRanks(1, [[]]))
    assert str(err0.value) == str(err1.value)


def test_bad_engine_settings(tmp_path):
    system, net = load_system("fang2020_fig4.json")
    anchored = system.anchored(net.anchors, net.positions)
    with pytest.raises(InputError, match="method: expected one of"):
        solve_partitioned(anchored, method="sgd")
    with pytest.raises(InputError, match="n_parts: expected 1..3"):
        solve_partitioned(anchored, n_parts=9)
    with pytest.raises(InputError, match="labels: expected one partition"):
        solve_partitioned(anchored, n_parts=2, labels=np.zeros(3, int))
    with pytest.raises(InputError, match="resume: needs checkpoint_dir"):
        solve_partitioned(anchored, resume=True)
    with pytest.raises(InputError, match="checkpoint_every: needs checkpoint_dir"):
        solve_partitioned(anchored, checkpoint_every=10)
    with pytest.raises(InputError, match="checkpoint_every: expected 0 .* got -1"):
        solve_partitioned(anchored, checkpoint_dir=tmp_path, checkpoint_every=-1)


@pytest.mark.skipif(mpi_missing() is not None, reason=str(mpi_missing()))
def test_mpiexec_two_ranks_match_in_process_and_resume(tmp_path):
    solve = ["solve", PROBLEMS / "chen2022_fig2.json", "--method", "admm", "--tol", "1e-9"]
    assert cli_main([str(a) for a in [*solve, "--engine", "inprocess", "--out", tmp_path / "local.npz"]]) == 0
    local = np.load(tmp_path / "local.npz")
    scale = np.abs(local["positions"]).max()
    solve += ["--engine", "mpi"]
    run = mpiexec([*solve, "--out", tmp_path / "mpi.npz"])
    assert run.returncode == 0, run.stderr[-2000:]
    got = np.load(tmp_path / "mpi.npz")
    assert int(got["iterations"]) == int(local["iterations"]) and int(got["resumed_from"]) == -1
    np.testing.assert_allclose(got["positions"], local["positions"], rtol=1e-12, atol=1e-12 * scale)
    ck = tmp_path / "ck"
    fail = mpiexec([*solve, "--checkpoint-dir", ck, "--checkpoint-every", "40"], fail_at=(1, 130))
    assert fail.returncode == 17, fail.stderr[-2000:]  # the simulated crash of rank 1
    again = mpiexec([*solve, "--checkpoint-dir", ck, "--checkpoint-every", "40", "--resume", "--out",
                     tmp_path / "resumed.npz"])
    assert again.returncode == 0, again.stderr[-2000:]
    assert "resumed from round 120" in again.stdout
    resumed = np.load(tmp_path / "resumed.npz")
    assert int(resumed["resumed_from"]) == 120 and int(resumed["iterations"]) == int(local["iterations"])
    np.testing.assert_allclose(resumed["positions"], got["positions"], rtol=0, atol=1e-12 * scale)


# ------------------------------------------------------------------ setup memory (benchmarks/ENGINE_SCALE.md)
@pytest.mark.parametrize("name", ["fang2020_fig5.json", "chen2022_fig2.json", "wu_gravity_20.json"])
def test_setup_forms_no_m_ff_and_given_bounds_change_nothing(name):
    """The default step is exactly ``1 / ||K_ff||_inf`` of the partition; with ``bounds`` given nothing forms it."""
    from optloc.distributed.spectral import checked_bounds

    system, net = load_system(name)
    ref = solve_partitioned(system.anchored(net.anchors, net.positions), n_parts=2, max_iterations=40)
    part = system.partition(net.anchors)
    mff = part.K_ff if system.is_scalar else part.M_ff
    assert ref.info["step"] == 1.0 / float(abs(mff).sum(axis=1).max())
    fresh, _ = load_system(name)
    anchored = fresh.anchored(net.anchors, net.positions)
    bounds = checked_bounds(fresh.anchored(net.anchors, net.positions))
    if fresh.is_scalar:
        fresh._cache.pop(("part", anchored.mask.tobytes()), None)  # checked_bounds formed it: forget it
    sol = solve_partitioned(anchored, n_parts=2, max_iterations=40, bounds=bounds)
    assert fresh.is_scalar == (("part", anchored.mask.tobytes()) not in fresh._cache)
    assert sol.info["step"] == ref.info["step"] and sol.info["lambda_lower"] == ref.info["lambda_lower"]
    np.testing.assert_array_equal(sol.positions, ref.positions)
    assert sol.residual_norm == float(np.linalg.norm(system.residuals(ref.positions)))  # R is not formed
    assert sol.error_bound == ref.error_bound and set(sol.info["setup_time"]) == {"labels", "rho_step", "bounds",
                                                                                    "parts"}


class _Comm:
    """A two-rank communicator stand-in: ``bcast`` pickles what rank 0 sends (as MPI does) for rank 1."""

    sent: list = []

    def __init__(self, rank):
        self.rank = rank

    def Get_rank(self):  # noqa: N802 - mpi4py's name
        return self.rank

    def Get_size(self):  # noqa: N802
        return 2

    def bcast(self, obj, root=0):
        import pickle

        if self.rank == root:
            _Comm.sent = [pickle.dumps(obj)]
            return obj
        return pickle.loads(_Comm.sent[0])


def test_bounds_computed_on_rank_0_only_and_its_error_raised_on_every_rank():
    from optloc.exceptions import NotLocalizableError

    calls = []

    def fails():
        calls.append(1)
        raise NotLocalizableError("M_ff is singular", nodes=["x"], nullity=3)

    errors = []
    for rank in (0, 1):
        with pytest.raises(NotLocalizableError) as err:
            transport_mpi.MPITransport(_Comm(rank)).computed_once(fails)
        errors.append(err.value)
    assert len(calls) == 1 and [(str(e), e.nodes, e.nullity) for e in errors] == [("M_ff is singular", ["x"], 3)] * 2
    assert [transport_mpi.MPITransport(_Comm(r)).computed_once(lambda: len(calls) * 7) for r in (0, 1)] == [7, 7]
    assert InProcessTransport().computed_once(lambda: "here") == "here"

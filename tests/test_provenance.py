"""Provenance: every constraint knows the measurement records (global ids) that built it.

The central test is the replay: a builder is rerun on the measurements with one record changed; a
constraint whose provenance does not hold that record must come out bit for bit the same, one whose
provenance holds it must change.  That checks that the recorded sets are exact (nothing missing,
nothing extra), not a plausible guess.
"""

from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from optloc.constraints import (
    ConstraintBatch,
    LinearConstraint,
    constraints_from_dicts,
    displacement_constraints,
    gravity_constraints,
    tetrahedral_constraints,
)
from optloc.constraints.displacement import _adjacency_sets, _cliques
from optloc.constraints.ratios import ratio_matrix
from optloc.constraints.ratios_batch import LocalFacts, ratio_matrices
from optloc.exceptions import ConstraintError, InputError
from optloc.generators import random_network
from optloc.io import Problem, load_problem, save_problem
from optloc.measurements import Measurements, simulate
from optloc.network import SENSOR_KINDS, Network
from optloc.pipeline import build_system
from optloc.system import ConstraintSystem

PROBLEMS = sorted((Path(__file__).parent.parent / "problems").glob("*.json"))
NOISE = {"distance": 0.01, "angle": 0.01, "bearing": 0.01, "ratio": 0.01, "relative_position": 0.1}


# ------------------------------------------------------------------ helpers
def table(batches) -> dict:
    """``(source, nodes, occurrence) -> (weights or blocks, record ids)`` over all constraints."""
    out: dict = {}
    for b in batches:
        vals = b.weights if b.is_scalar else b.blocks
        for c in range(b.m):
            key = (b.source, tuple(b.nodes[c].tolist()))
            occ = 0
            while (key, occ) in out:
                occ += 1
            out[(key, occ)] = (vals[c], frozenset(b.records_of(c).tolist()))
    return out


def perturbed(records: list, q: int, rng) -> list:
    """``records`` with the value of record ``q`` changed (a ray-plane angle is mirrored: it only gives a sign)."""
    out = list(records)
    rec = dict(records[q])
    v = np.asarray(rec["value"], float)
    kind = rec["kind"]
    if kind in ("relative_position", "bearing", "gravity"):
        v = v + 2e-3 * np.linalg.norm(v) * rng.standard_normal(3)
    elif kind in ("distance", "ratio"):
        v = v * 1.002
    elif kind == "ray_plane_angle":
        v = np.pi - v
    else:  # angles in [0, pi]
        v = v + 2e-3 if v < np.pi - 0.01 else v - 2e-3
    rec["value"] = v.tolist() if v.ndim else float(v)
    out[q] = rec
    return out


def replay(builder, meas: Measurements, ids, seed=0) -> dict:
    """Rerun ``builder`` with each record of ``ids`` changed; check the provenance exactly.

    Returns the number of (constraint, record) pairs where the record was in the provenance, by source.
    """
    rng = np.random.default_rng(seed)
    net = meas.network
    records = meas.to_records()
    base = table(builder(Measurements.from_records(net, records)))
    hits: dict = {}
    for q in np.asarray(ids).tolist():
        again = table(builder(Measurements.from_records(net, perturbed(records, q, rng))))
        assert again.keys() == base.keys()
        for key, (v0, rec) in base.items():
            v1, rec1 = again[key]
            assert rec1 == rec  # which records were read does not depend on their values
            if q in rec:
                assert np.abs(v1 - v0).max() > 1e-9, f"record {q} is in the provenance of {key} but changed nothing"
                hits[key[0][0]] = hits.get(key[0][0], 0) + 1
            else:
                assert_array_equal(v1, v0, err_msg=f"record {q} is not in the provenance of {key} but changed it")
    return hits


def sample_ids(meas: Measurements, per_kind: int, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = [rng.choice(meas.record_ids(k), min(per_kind, len(t)), replace=False) for k, t in meas.tables.items()]
    return np.concatenate(out)


def mixed_meas(seed: int, n: int = 60, degree: float = 14) -> Measurements:
    return simulate(random_network(n, degree=degree, seed=seed, localizable=False), NOISE, seed=seed + 10)


def gravity_tetra_problem() -> Problem:
    """Relative positions with gravity at some nodes, and two Z-aware angle nodes in tetrahedra."""
    base = random_network(20, n_anchors=4, degree=9, sensors="relative_position", seed=4, localizable=False)
    rng = np.random.default_rng(4)
    n0 = base.n
    t1, t2 = n0, n0 + 1
    a, b, c = (int(v) for v in base.anchor_indices[:3])
    edges = [tuple(e) for e in base.edges.tolist()] + [(t1, t2), (t1, a), (t1, b), (t2, a), (t2, c), (a, b), (a, c)]
    lo, hi = base.positions.min(axis=0), base.positions.max(axis=0)
    net = Network(np.vstack([base.positions, rng.uniform(lo, hi, (2, 3))]), edges,
                  anchors=np.r_[base.anchors, [False, False]], sensors=list(base.sensors) + ["angle", "angle"],
                  frames=np.concatenate([base.frames, np.stack([np.eye(3)] * 2)]),
                  knows_z=np.arange(n0 + 2) >= n0, knows_gravity=np.arange(n0 + 2) % 3 == 0,
                  tetrahedra=[[t1, t2, a, b], [t2, t1, a, c]])
    return Problem(net, noise={"relative_position": 1e-2, "angle": 1e-2, "z_angle": 1e-2, "gravity": 1e-2}, seed=5)


# ------------------------------------------------------------ non-empty
@pytest.mark.parametrize("path", PROBLEMS, ids=lambda p: p.stem)
def test_every_constraint_of_the_bundled_problems_has_provenance(path):
    prob = load_problem(path)
    asm = build_system(prob)
    sys_ = asm.system
    assert all(b.has_records for b in sys_.batches)
    n_rec = np.diff(sys_.constraint_records.indptr)
    user = sys_.constraint_user_index
    assert ((n_rec > 0) | (user >= 0)).all()
    assert sys_.provenance_known.all()
    assert set(user[user >= 0].tolist()) == set(range(sum(b.m for b in prob.constraints)))
    if asm.measurements is not None:
        assert sys_.n_records <= asm.measurements.n_records


def test_user_constraints_carry_their_file_index():
    prob = load_problem(Path(__file__).parent.parent / "problems" / "fang2020_fig4.json")
    assert sorted(np.concatenate([b.user_index for b in prob.constraints]).tolist()) == [0, 1, 2]
    assert all(b.has_records and b.records_idx.size == 0 for b in prob.constraints)
    sys_ = build_system(prob).system
    user = sys_.constraint_user_index
    assert sorted(user[user >= 0].tolist()) == [0, 1, 2]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_built_constraint_has_records_random_mixed(seed):
    meas = mixed_meas(seed)
    res = displacement_constraints(meas)
    sources = {b.source for b in res.batches}
    assert {"relative_position/nullspace", "mixed/nullspace"} <= sources
    for b in res.batches:
        assert b.has_records
        assert (np.diff(b.records_ptr) > 0).all()
        assert (b.user_index == -1).all()
        b.validate(meas.network.n)


def test_constraints_of_one_null_space_share_one_record_list():
    meas = mixed_meas(4)
    for b in displacement_constraints(meas).batches:
        if b.source == "relative_position/nullspace":  # one list per node
            assert b.records_ptr.size - 1 == np.unique(b.owner).size
        assert_array_equal(np.unique(b.records_row), np.arange(b.records_ptr.size - 1))  # no unused list
        ptr, idx = b.records_csr()
        for c in range(b.m):
            assert_array_equal(idx[ptr[c] : ptr[c + 1]], b.records_of(c))


def test_records_name_the_right_measurements():
    meas = mixed_meas(3)
    rp = meas.tables["relative_position"]
    for b in displacement_constraints(meas).batches:
        for c in range(b.m):
            kinds, rows = meas.locate(b.records_of(c))
            nodes = set(b.nodes[c].tolist())
            owner = int(b.owner[c])
            if b.source == "relative_position/nullspace":  # all the owner's vectors
                assert set(kinds.tolist()) == {"relative_position"}
                assert_array_equal(np.sort(rows), np.sort(rp.rows_at(owner, meas.network.n)))
            else:  # measured at a member of the set, of members of the set
                for k, r in zip(kinds.tolist(), rows.tolist()):
                    t = meas.tables[k]
                    assert int(t.at[r]) in nodes and set(np.atleast_1d(t.to[r]).tolist()) <= nodes


def test_batched_ratio_records_equal_the_per_set_ones():
    for kind in ["mixed", *SENSOR_KINDS]:
        net = random_network(30, degree=12, sensors=kind, seed=1, localizable=False)
        meas = simulate(net, NOISE, seed=2)
        adj = _adjacency_sets(net)
        sets: dict = {}
        for i in range(net.n):
            for c in _cliques(adj, net.neighbors(i).tolist()):
                if len(c) >= 3:
                    sets.setdefault(len(c) + 1, []).append([i, *c])
        facts = LocalFacts(meas)
        compared = 0
        for rows in sets.values():
            _, ok, (ptr, idx) = ratio_matrices(facts, np.array(rows), return_records=True)
            for k, row in enumerate(rows):
                d2, ref = ratio_matrix(meas, row, return_records=True)
                assert (d2 is None) == (not ok[k])
                assert_array_equal(idx[ptr[k] : ptr[k + 1]], ref)
                compared += d2 is not None
        assert compared > 10


# ------------------------------------------------------------------ replay
@pytest.mark.parametrize("seed", [0, 1])
def test_replay_displacement_nullspace(seed):
    meas = mixed_meas(seed)
    hits = replay(lambda m: displacement_constraints(m).batches, meas, sample_ids(meas, 4, seed), seed)
    assert hits.get("relative_position/nullspace", 0) > 0
    assert hits.get("mixed/nullspace", 0) > 0


def test_replay_case_2_2_every_record_of_one_constraint():
    """All records of one Case 2.2 constraint change it; a few others at its nodes do not."""
    meas = mixed_meas(5)
    b = next(b for b in displacement_constraints(meas).batches if b.source == "mixed/nullspace")
    mine = b.records_of(0)
    nodes = b.nodes[0]
    at_nodes = np.concatenate([meas.record_ids(k)[np.isin(t.at, nodes)] for k, t in meas.tables.items()])
    others = np.setdiff1d(at_nodes, mine)[:10]
    hits = replay(lambda m: displacement_constraints(m).batches, meas, np.concatenate([mine, others]))
    assert hits["mixed/nullspace"] >= mine.size


#: No noise for the combinations mode: with noise its coplanar branch gives weights that do not sum
#: to zero (a ConstraintError from the builder, not a provenance matter; the replay's perturbation of
#: one record is noise enough).
SMALL: dict = {}


def test_replay_displacement_combinations():
    meas = simulate(random_network(14, degree=7, seed=3, localizable=False), SMALL, seed=4)
    build = lambda m: displacement_constraints(m, mode="combinations").batches  # noqa: E731
    sources = {b.source for b in build(meas)}
    assert any(s.startswith("mixed/algorithm3") for s in sources) and "relative_position/combination4" in sources
    hits = replay(build, meas, sample_ids(meas, 3))
    assert hits.get("relative_position/combination4", 0) > 0
    assert any(k.startswith("mixed/") for k in hits)


def test_replay_tetrahedral():
    prob = load_problem(Path(__file__).parent.parent / "problems" / "chen2022_fig2.json")
    meas = simulate(prob.network, {"angle": 1e-3, "z_angle": 1e-3}, seed=1)
    batch = tetrahedral_constraints(meas)
    assert (np.diff(batch.records_ptr) > 0).all()
    ids = np.unique(np.concatenate([batch.records_of(c) for c in range(batch.m)]))
    extra = np.setdiff1d(np.arange(meas.n_records), ids)[:8]
    hits = replay(lambda m: [tetrahedral_constraints(m)], meas, np.concatenate([ids, extra]))
    assert hits["tetrahedral"] >= ids.size


@pytest.mark.parametrize("weights", ["nullspace", "paper"])
def test_replay_gravity(weights):
    prob = load_problem(Path(__file__).parent.parent / "problems" / "wu_gravity_20.json")
    meas = simulate(prob.network, {"relative_position": 1e-2, "gravity": 1e-2}, seed=2)
    build = lambda m: gravity_constraints(m, weights=weights)  # noqa: E731
    batches = build(meas)
    for b in batches:
        assert (np.diff(b.records_ptr) > 0).all()
        for c in range(b.m):  # the owner's gravity record and its relative positions
            kinds, rows = meas.locate(b.records_of(c))
            assert sorted(kinds.tolist()).count("gravity") == 1
            assert (meas.tables["relative_position"].at[rows[kinds == "relative_position"]] == b.owner[c]).all()
    hits = replay(build, meas, sample_ids(meas, 6))
    assert hits.get("gravity_xy", 0) > 0 and hits.get("gravity_z", 0) > 0


def test_replay_mixed_pipeline_builders():
    prob = gravity_tetra_problem()
    meas = build_system(prob).measurements
    builders = lambda m: (displacement_constraints(m).batches + [tetrahedral_constraints(m)]  # noqa: E731
                          + gravity_constraints(m))
    hits = replay(builders, meas, sample_ids(meas, 3, seed=7), seed=7)
    assert {"tetrahedral", "gravity_xy", "relative_position/nullspace"} <= set(hits)


# -------------------------------------------------------------- rows of R
def test_rows_of_R_are_the_residuals_of_their_constraint():
    prob = gravity_tetra_problem()
    sys_ = build_system(prob).system
    assert not sys_.is_scalar and any(b.is_scalar for b in sys_.batches)
    rng = np.random.default_rng(0)
    p = rng.standard_normal((sys_.n, 3))
    res = sys_.R @ p.ravel()
    rc = sys_.row_constraint
    assert rc.shape == (sys_.n_rows,) == res.shape
    off = sys_.batch_offsets
    for bi, b in enumerate(sys_.batches):
        want = b.residuals(p)  # (m, r)
        for c in range(b.m):
            rows = np.flatnonzero(rc == off[bi] + c)
            assert_array_equal(rows, sys_.rows_of_constraints([off[bi] + c]))
            assert_allclose(res[rows], want[c], rtol=1e-12, atol=1e-12)
            assert_array_equal(sys_.records_of_rows(rows), b.records_of(c))
    assert_array_equal(sys_.constraint_records[rc].indices, np.concatenate(
        [sys_.records_of_rows([i]) for i in range(sys_.n_rows)]))


# ------------------------------------------------------------- round trip
def test_ids_survive_to_records_from_records(tmp_path):
    meas = mixed_meas(1)
    net = meas.network
    again = Measurements.from_records(net, meas.to_records())
    assert again.offsets == meas.offsets
    assert again.to_records() == meas.to_records()
    assert_array_equal(again.source_indices(), np.arange(meas.n_records))
    assert_array_equal(meas.source_indices(), -1)  # simulated: not loaded from a list
    ids = np.array([0, 5, meas.n_records - 1])
    assert meas.records_of(ids) == [meas.to_records()[i] for i in ids]
    r1 = [(b.source, b.records_ptr.tolist(), b.records_idx.tolist()) for b in displacement_constraints(meas).batches]
    r2 = [(b.source, b.records_ptr.tolist(), b.records_idx.tolist()) for b in displacement_constraints(again).batches]
    assert r1 == r2
    # with_values is the same edit without the round trip
    rng = np.random.default_rng(3)
    recs = meas.to_records()
    for q in sample_ids(meas, 1).tolist():
        changed = perturbed(recs, q, rng)
        assert meas.with_values([q], [changed[q]["value"]]).to_records() == \
            Measurements.from_records(net, changed).to_records()
    # through a problem file
    path = tmp_path / "p.json"
    save_problem(Problem(net, meas), path)
    loaded = load_problem(path).measurements
    assert loaded.to_records() == meas.to_records()


def test_shuffled_records_map_back_through_source_indices():
    meas = mixed_meas(2)
    net = meas.network
    records = meas.to_records()
    perm = np.random.default_rng(0).permutation(len(records))
    shuffled = [records[k] for k in perm]
    loaded = Measurements.from_records(net, shuffled)
    src = loaded.source_indices()
    assert sorted(src.tolist()) == list(range(len(records)))
    assert loaded.records_of(np.arange(len(records))) == [shuffled[k] for k in src]
    # the constraints on the same node set name the same file records (the neighbour order, and so the
    # order of the nodes of a constraint and its null-space basis, follow the record order)
    def by_set(m, to_original):
        out: dict = {}
        for b in displacement_constraints(m).batches:
            for c in range(b.m):
                key = (b.source, frozenset(b.nodes[c].tolist()))
                out.setdefault(key, set()).update(to_original(b.records_of(c)).tolist())
        return out

    a = by_set(meas, lambda ids: ids)
    b = by_set(loaded, lambda ids: perm[src[ids]])
    assert a == b


# ------------------------------------------------------ select / concat / dedupe
def test_select_concatenate_iterate_keep_records():
    b = ConstraintBatch([[0, 1], [1, 2], [0, 2]], weights=[[1.0, -1], [2, -2], [3, -3]],
                        records=[[4, 1], [], [7]], user_index=[-1, 3, -1], source="x")
    assert b.records_ptr.tolist() == [0, 2, 2, 3] and b.records_idx.tolist() == [1, 4, 7]
    s = b.select([2, 0])
    assert s.records_of(0).tolist() == [7] and s.records_of(1).tolist() == [1, 4]
    assert s.user_index.tolist() == [-1, -1]
    m = b.select(np.array([False, True, True]))
    assert m.records_ptr.tolist() == [0, 0, 1] and m.user_index.tolist() == [3, -1]
    (cat,) = ConstraintBatch.concatenate([s, m])
    assert [cat.records_of(c).tolist() for c in range(cat.m)] == [[7], [1, 4], [], [7]]
    assert cat.user_index.tolist() == [-1, -1, 3, -1]
    lcs = list(cat)
    assert isinstance(lcs[0], LinearConstraint) and lcs[1].records == (1, 4) and lcs[2].user_index == 3
    unknown = ConstraintBatch([[0, 1]], weights=[[1.0, -1]], source="x")
    assert not unknown.has_records and next(iter(unknown)).records is None
    assert len(ConstraintBatch.concatenate([cat, unknown])) == 2  # known and unknown provenance stay apart


def test_invalid_records_are_rejected():
    with pytest.raises(ConstraintError):
        ConstraintBatch([[0, 1]], weights=[[1.0, -1]], records=[[1], [2]])
    with pytest.raises(ConstraintError):
        ConstraintBatch([[0, 1]], weights=[[1.0, -1]], records=(np.array([0, 2]), np.array([3, 1])))
    with pytest.raises(ConstraintError):
        ConstraintBatch([[0, 1]], weights=[[1.0, -1]], records=(np.array([0, 1]), np.array([-2])))
    with pytest.raises(ConstraintError):
        ConstraintBatch([[0, 1]], weights=[[1.0, -1]], user_index=[1, 2])


def test_dedupe_merges_records_of_copies():
    a = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2, 1]], records=[[3]], source="a")
    b = ConstraintBatch([[2, 1, 0], [0, 1, 3]], weights=[[-2.0, 4, -2], [1, -2, 1]], records=[[1, 3], [9]],
                        source="b")
    u = constraints_from_dicts([{"nodes": [0, 1, 3], "weights": [2, -4, 2]}], int)
    sys_ = ConstraintSystem([a, b, *u], 4)
    assert sys_.n_duplicates == 2 and sys_.n_constraints == 2
    got = {tuple(sorted(bb.nodes[c].tolist())): (bb.records_of(c).tolist(), int(bb.user_index[c]))
           for bb in sys_.batches for c in range(bb.m)}
    assert got == {(0, 1, 2): ([1, 3], -1), (0, 1, 3): ([9], 0)}
    assert sys_.records_of_constraints(np.arange(2)).tolist() == [1, 3, 9]
    assert sys_.constraint_records.shape == (2, 10)
    # the inputs are not modified
    assert a.records_of(0).tolist() == [3] and b.records_ptr.tolist() == [0, 2, 3]


def test_dedupe_keeps_every_record_on_a_real_build():
    meas = simulate(random_network(14, degree=7, seed=3, localizable=False), SMALL, seed=4)
    res = displacement_constraints(meas, mode="combinations")
    sys_ = ConstraintSystem(res.batches, meas.network.n, n_records=meas.n_records)
    assert sys_.n_duplicates > 0
    every = np.unique(np.concatenate([b.records_idx for b in res.batches]))
    assert_array_equal(sys_.records_of_constraints(np.arange(sys_.n_constraints)), every)
    assert sys_.constraint_records.shape == (sys_.n_constraints, meas.n_records)
    # each kept constraint's records contain those of every copy
    kept = table(sys_.batches)
    for (key, _), (_, rec) in table(res.batches).items():
        assert any(rec <= r for (k2, _), (_, r) in kept.items() if set(k2[1]) == set(key[1]))


def test_system_with_unknown_and_shared_provenance():
    shared = ConstraintBatch([[0, 1], [1, 2], [2, 3]], weights=[[1.0, -1], [1, -1], [1, -1]], source="s",
                             records=(np.array([0, 2, 3]), np.array([4, 6, 1]), np.array([1, 0, 1])))
    unknown = ConstraintBatch([[0, 2], [0, 1]], weights=[[1.0, -1], [3, -3]], source="u")  # (0, 1) again
    sys_ = ConstraintSystem([shared, unknown], 4, n_records=8)
    assert sys_.n_duplicates == 1
    assert sys_.constraint_records.shape == (4, 8)
    known = sys_.provenance_known
    rec = sys_.constraint_records.toarray()
    for c in range(sys_.n_constraints):
        assert_array_equal(np.flatnonzero(rec[c]), sys_.records_of_constraints([c]))
    assert sorted(known.tolist()) == [False, True, True, True]
    assert not rec[~known].any()
    assert sys_.records_of_constraints(np.arange(4)).tolist() == [1, 4, 6]
    with pytest.raises(InputError):
        ConstraintSystem([shared], 4, n_records=3)  # record 6 needs at least 7

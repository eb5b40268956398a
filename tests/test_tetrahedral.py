"""Angle-induced tetrahedral constraints (chen2022-angle-tetrahedra)."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from known_answers import PROBLEMS

from optloc import (
    DegenerateNeighbourhoodError,
    InputError,
    MeasurementError,
    Measurements,
    Network,
    NotLocalizableError,
    ProblemFileError,
    load_problem,
    localize,
)
from optloc.constraints.tetrahedral import similar_tetrahedra, tetrahedral_blocks, tetrahedral_constraints
from optloc.exceptions import DegenerateGeometryWarning
from optloc.io import problem_from_dict
from optloc.measurements import simulate
from optloc.solvers.closed_form import solve_closed_form
from optloc.system import ConstraintSystem

# ---------------------------------------------------------------- Example 1
EX1_P = np.array([[3, 5, 8], [2.281, 5.678, 7.845], [2.199, 4.534, 7.580], [1.121, 11.170, -7.500]])
EX1_Q = np.array([[0, 0.899, 0.437], [-0.447, 0.666, -0.626], [-3.125, 0.172, 0.961]])  # printed q2'..q4'
EX1_A = np.array([[-11.09, -2.10, 0], [2.10, -11.09, 0], [0, 0, -9.45], [6.00, -4.03, 0], [4.03, 6.00, 0],
                  [0, 0, 10.16]])
EX1_B = np.array([[1.172, 0.777, 0], [-0.777, 1.172, 0], [0, 0, -0.271], [-7.133, 6.700, 0], [-6.700, -7.133, 0],
                  [0, 0, -9.996]])
EX1_C = np.array([[9.807, -0.029, 0], [0.029, 9.807, 0], [0, 0, 9.993], [0.505, -1.264, 0], [1.264, 0.505, 0],
                  [0, 0, -0.268]])
EX1_D = np.array([[0.112, 1.356, 0], [-1.356, 0.112, 0], [0, 0, -0.268], [0.633, -1.404, 0], [1.404, 0.633, 0],
                  [0, 0, 0.108]])


def angles_of(p):
    """The angle inputs of eqs. (3)-(9) computed from positions (vertex 1 first, Z = e_z)."""
    e = p[1:] - p[0]
    lens = np.linalg.norm(e, axis=1)
    b = e / lens[:, None]
    za = np.arccos(b[:, 2])
    ang = np.arccos([b[0] @ b[1], b[0] @ b[2], b[1] @ b[2]])
    return za, ang, lens[1:] / lens[0], np.sign(np.linalg.det(b))


def frame_coordinates(p):
    """q' directly: the frame 1'-X0Y0Z0 of Step 1 (reference for eqs. (3)-(9))."""
    e = p[1:] - p[0]
    z = np.array([0, 0, 1.0])
    y0 = e[0] - (e[0] @ z) * z
    y0 /= np.linalg.norm(y0)
    x0 = np.cross(y0, z)
    return e @ np.stack([x0, y0, z]).T / np.linalg.norm(e[0])


def test_example1_printed_q_disagrees_with_positions():
    q = similar_tetrahedra(*[[v] for v in angles_of(EX1_P)])[0]
    np.testing.assert_allclose(q[1:], frame_coordinates(EX1_P), atol=1e-12)  # eqs. (3)-(9) are right
    # Paper slip: the printed q2', q3', q4' are not the similar tetrahedron of the printed positions
    # (e.g. q2' = [0, 0.988, -0.155] from the positions, printed [0, 0.899, 0.437]).
    assert np.abs(q[1:] - EX1_Q).max() > 0.5
    np.testing.assert_allclose(q[1], [0, 0.9879, -0.1549], atol=1e-4)
    # The printed blocks fit the positions' q' (within rounding), not the printed q'.
    bcd = [EX1_B, EX1_C, EX1_D]
    assert np.abs(sum(m @ v for m, v in zip(bcd, q[1:]))).max() < 0.02
    assert np.abs(sum(m @ v for m, v in zip(bcd, EX1_Q))).max() > 5


def test_example1_printed_blocks_annihilate_printed_positions_within_rounding():
    blocks = [EX1_A, EX1_B, EX1_C, EX1_D]
    residual = sum(m @ p for m, p in zip(blocks, EX1_P))
    # entries of A are printed to 0.005, of B, C, D to 0.0005, positions to 0.0005
    step = [0.005, 0.0005, 0.0005, 0.0005]
    bound = sum(s * np.abs(p).sum() for s, p in zip(step, EX1_P)) + sum(0.0005 * np.abs(m).sum(axis=1) for m in blocks)
    assert (np.abs(residual) <= bound).all()
    assert np.abs(residual).max() > 1e-3  # and it is rounding: not zero
    assert np.abs(sum(blocks)).max() <= 0.005 * 4  # A = -(B + C + D) within rounding


def test_example1_same_row_space_and_rank_f():
    q = similar_tetrahedra(*[[v] for v in angles_of(EX1_P)])
    ours = tetrahedral_blocks(q)[0]
    np.testing.assert_allclose(np.einsum("krc,kc->r", ours, EX1_P), 0, atol=1e-12)
    # rows 1, 2, 4, 5 act on x, y only and rows 3, 6 on z only, like the printed blocks
    assert not ours[:, [2, 5], :2].any() and not ours[:, [0, 1, 3, 4], 2].any()
    for m in (EX1_A, EX1_B, EX1_C, EX1_D):
        assert not m[[2, 5], :2].any() and not m[[0, 1, 3, 4], 2].any()
    n_ours = np.hstack(ours[1:])  # [B C D], orthonormal rows
    np.testing.assert_allclose(n_ours @ n_ours.T, np.eye(6), atol=1e-12)
    n_printed = np.hstack([EX1_B, EX1_C, EX1_D])
    s = np.linalg.svd(n_printed, compute_uv=False)
    assert s.min() > 9  # rank 6
    dist = np.linalg.norm(n_printed - n_printed @ n_ours.T @ n_ours, 2) / s.min()
    assert dist < 5e-4  # sine of the largest principal angle: rounding level
    for f in (np.hstack(ours), np.hstack([EX1_A, EX1_B, EX1_C, EX1_D])):
        sv = np.linalg.svd(f, compute_uv=False)
        assert sv.size == 6 and sv.min() > 1e-3 * sv.max()  # Lemma 1: Rank(F) = 6


# --------------------------------------------------------- Fig. 2 / section VI
def test_chen2022_fig2_rank_and_exact_recovery():
    prob = load_problem(PROBLEMS / "chen2022_fig2.json")
    net = prob.network
    assert net.labels == [1, 2, 3, 4, 5, 6] and net.anchors.tolist() == [True, True] + [False] * 4
    assert net.tetrahedra.tolist() == [[5, 0, 2, 3], [5, 2, 3, 4], [5, 1, 2, 3]]
    np.testing.assert_allclose(prob.initial[2:], [[3.2, 3.3, -4.5], [1.4, -1.5, -2.1], [-1.8, 0.3, 7.9],
                                                  [-1.1, -3.2, 3.9]])
    loc = localize(prob)
    part = loc.system.partition(net.anchors)
    sv = np.linalg.svd(part.M_ff.toarray(), compute_uv=False)
    assert sv.min() > 1e-6 * sv.max()  # Rank(L_ff) = 12
    assert {b.source for b in loc.system.batches} == {"tetrahedral"}
    np.testing.assert_allclose(loc.solution.positions, net.positions, atol=1e-10)


def fig2_network(p):
    return Network(p, [], anchors=[0, 1], sensors=[None, None, "angle", "angle", "angle", "angle"],
                   knows_z=[False] * 5 + [True], tetrahedra=[[5, 0, 2, 3], [5, 2, 3, 4], [5, 1, 2, 3]], seed=0)


@pytest.mark.parametrize("case", ["same height", "one above the other"])
def test_rank_condition_is_not_enough(case):
    p = load_problem(PROBLEMS / "chen2022_fig2.json").network.positions.copy()
    if case == "same height":
        p[1, 2] = p[0, 2]
    else:
        p[1, :2] = p[0, :2]
    net = fig2_network(p)
    system = ConstraintSystem([tetrahedral_constraints(simulate(net, seed=0))], net.n)
    r = system.R.toarray()
    sv = np.linalg.svd(r, compute_uv=False)
    # Theorem 2's hypothesis holds: Rank(R_A) = 3n - 6 = 12 ...
    assert (sv > 1e-8 * sv.max()).sum() == 12
    # ... but L_ff is singular: the constraints are invariant under separate horizontal and vertical
    # scalings (Lemma 2's K_A), which two anchors at one height (or on one vertical) do not fix.
    m_ff = system.partition(net.anchors).M_ff.toarray()
    assert np.linalg.eigvalsh(m_ff)[0] < 1e-10 * np.abs(m_ff).max()
    with pytest.raises(NotLocalizableError, match="cannot be located"):
        solve_closed_form(system.anchored(net.anchors, p))


def chain_network(length, seed):
    """Theorem 3: n_a = 2, tetrahedra on consecutive nodes; the newest node knows Z."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-5, 5, (length, 3))
    tets = [[i + 3, i, i + 1, i + 2] for i in range(length - 3)]
    return Network(p, [], anchors=[0, 1], sensors=[None, None] + ["angle"] * (length - 2),
                   knows_z=[False] * 3 + [True] * (length - 3), tetrahedra=tets, seed=rng)


@settings(max_examples=12, deadline=None)
@given(length=st.integers(4, 40), seed=st.integers(0, 10_000))
def test_theorem3_chains_recovered_exactly(length, seed):
    net = chain_network(length, seed)
    batch = tetrahedral_constraints(simulate(net, seed=seed))
    sol = solve_closed_form(ConstraintSystem([batch], net.n).anchored(net.anchors, net.positions))
    scale = np.abs(net.positions).max()
    # chains amplify round-off: the worst of 300 random chains was 3e-8 of the scale
    np.testing.assert_allclose(sol.positions, net.positions, atol=1e-6 * scale)


def test_noise_gives_bounded_error():
    prob = load_problem(PROBLEMS / "chen2022_fig2.json")
    prob.noise = {"angle": 1e-3, "z_angle": 1e-3, "ray_plane_angle": 1e-3}
    err = np.abs(localize(prob).solution.positions - prob.network.positions).max()
    assert 1e-6 < err < 0.2


# --------------------------------------------------------------- invariance
def row_space_projectors(net, seed=0):
    b = tetrahedral_constraints(simulate(net, seed=seed))
    f = b.blocks.transpose(0, 2, 1, 3).reshape(b.m, 6, 12)
    return np.einsum("mri,mrj->mij", f, f)  # F has orthonormal-by-construction [B C D]: project with F^T F


def test_lemma2_invariances_and_general_rotations():
    net = fig2_network(load_problem(PROBLEMS / "chen2022_fig2.json").network.positions)
    base = row_space_projectors(net)
    c, s = np.cos(0.7), np.sin(0.7)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    for matrix, shift in [(rz, None), (None, [3.0, -2.0, 7.0]), (2.5 * np.eye(3), None),
                          (np.diag([1.0, 1.0, 3.0]), [0, 1, 0])]:  # the last: K_A's vertical scaling
        moved = net.transformed(matrix, shift)
        np.testing.assert_allclose(row_space_projectors(moved), base, atol=1e-10)
    rx = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])  # a rotation that moves the Z axis
    moved = net.transformed(rx)
    assert np.abs(row_space_projectors(moved) - base).max() > 1e-2
    old = tetrahedral_constraints(simulate(net, seed=0))
    assert np.abs(old.residuals(moved.positions)).max() > 1e-2  # the constraints do not hold any more


def test_vertex_two_on_the_z_line_is_replaced():
    p = np.array([[0, 0, 0], [0, 0, 2.0], [1, 0.2, 0.1], [0.3, 1, -0.4]])  # vertex 2 right above vertex 1
    net = Network(p, [], anchors=[0, 2], sensors="angle", knows_z=[True, False, False, False],
                  tetrahedra=[[0, 1, 2, 3]], seed=0)
    b = tetrahedral_constraints(simulate(net, seed=0))
    assert b.nodes.tolist() == [[0, 2, 1, 3]]
    np.testing.assert_allclose(b.residuals(p), 0, atol=1e-12)


# ---------------------------------------------------------------- bad input
def test_missing_z_aware_node():
    with pytest.raises(InputError, match=r"tetrahedra\[0\].*'c' does: put it first"):
        Network(np.eye(4)[:, :3], [], anchors=["a"], knows_z=[False, False, True, False], labels=list("abcd"),
                tetrahedra=[["a", "b", "c", "d"]])
    with pytest.raises(InputError, match=r"tetrahedra\[0\].*no node of it does"):
        Network(np.eye(4)[:, :3], [], anchors=[0], tetrahedra=[[0, 1, 2, 3]])
    doc = json.loads((PROBLEMS / "chen2022_fig2.json").read_text())
    doc["tetrahedra"][1] = [3, 6, 4, 5]
    with pytest.raises(ProblemFileError, match=r"tetrahedra\[1\].*Z-aware"):
        problem_from_dict(doc)
    doc["tetrahedra"][1] = [6, 3, 4, 99]
    with pytest.raises(ProblemFileError, match=r"tetrahedra\[1\].*unknown node id 99"):
        problem_from_dict(doc)
    doc["tetrahedra"][1] = [6, 3, 4]
    with pytest.raises(ProblemFileError, match=r"tetrahedra\[1\].*four node ids"):
        problem_from_dict(doc)


def fig2_records():
    net = load_problem(PROBLEMS / "chen2022_fig2.json").network
    return net, simulate(net, seed=0).to_records()


def test_nan_angles_and_missing_records():
    net, recs = fig2_records()
    k = next(i for i, r in enumerate(recs) if r["kind"] == "z_angle")
    bad = [dict(r) for r in recs]
    bad[k]["value"] = float("nan")
    with pytest.raises(MeasurementError, match=rf"measurements\[{k}\]\.value(\[\d\])?: NaN"):
        Measurements.from_records(net, bad)
    bad[k]["value"] = 4.0
    with pytest.raises(MeasurementError, match=r"z_angle at 6 to \d: expected an angle in \[0, pi\]"):
        Measurements.from_records(net, bad)
    with pytest.raises(MeasurementError, match="does not have knows_z"):
        Measurements.from_records(net, recs + [{"kind": "z_angle", "at": 3, "to": 4, "value": 1.0}])
    drop = [r for i, r in enumerate(recs) if i != k]
    with pytest.raises(MeasurementError, match=r"tetrahedra\[\d\] \(nodes \[6, .*missing z_angle at 6"):
        tetrahedral_constraints(Measurements.from_records(net, drop))
    drop = [r for r in recs if r["kind"] != "ray_plane_angle"]
    with pytest.raises(MeasurementError, match="missing ray_plane_angle at 6"):
        tetrahedral_constraints(Measurements.from_records(net, drop))
    drop = [r for r in recs if not (r["kind"] == "angle" and r["at"] == 6)]
    with pytest.raises(MeasurementError, match="missing angle at 6 between"):
        tetrahedral_constraints(Measurements.from_records(net, drop))
    with pytest.raises(InputError, match="z_angles: NaN"):
        similar_tetrahedra([[np.nan, 1, 1]], [[1, 1, 1]], [[1, 1]], [1])


def test_coplanar_tetrahedron():
    p = np.array([[0, 0, 0], [1, 0, 0.5], [0, 1, 0.2], [1, 1, 0.7]])  # all in the plane z = 0.5 x + 0.2 y
    net = Network(p, [], anchors=[0, 1], sensors="angle", knows_z=[True, False, False, False],
                  tetrahedra=[[0, 1, 2, 3]], seed=0)
    with pytest.raises(DegenerateNeighbourhoodError, match=r"tetrahedra\[0\].*coplanar"):
        tetrahedral_constraints(simulate(net, seed=0), degenerate="raise")
    for policy in ("skip", "weight"):  # no constraint exists: both leave it out, with a counted warning
        with pytest.warns(DegenerateGeometryWarning, match="1 degenerate"):
            out = tetrahedral_constraints(simulate(net, seed=0), degenerate=policy)
        assert out.m == 0 and out.skipped == [("tetrahedron", 0)]
    flat = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]])  # one horizontal plane: Rank(S) < 3
    net = Network(flat, [], anchors=[0, 1], sensors="angle", knows_z=[True, False, False, False],
                  tetrahedra=[[0, 1, 2, 3]], seed=0)
    with pytest.raises(DegenerateNeighbourhoodError, match=r"tetrahedra\[0\].*coplanar"):
        tetrahedral_constraints(simulate(net, seed=0), degenerate="raise")

"""Algorithm 3 branches, Algorithm 2 signs, and the slips of eqs. (21)-(22) and the sine rule."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from optloc.constraints.algorithm3 import algorithm3, barycentric_coplanar, coplanar_constraint
from optloc.exceptions import DegenerateNeighbourhoodError
from optloc.geometry import classical_mds, signed_volume


def d2(p):
    p = np.asarray(p, float)
    return ((p[:, None] - p[None]) ** 2).sum(-1)


RNG = np.random.default_rng(0)


def test_non_coplanar_branch():
    p = RNG.normal(size=(5, 3))
    w, branch = algorithm3(d2(p))
    assert branch == "non-coplanar"
    assert_allclose(w @ p, 0, atol=1e-10)
    assert_allclose(w.sum(), 0, atol=1e-12)
    assert w[0] == -1.0


def test_printed_eq21_swaps_mu_ih_and_mu_il():
    # (21) as printed: mu_ih = V_jkil / V_jklh and mu_il = V_jkli / V_jklh with
    # V_jkil = det(q_j, q_k, q_i, q_h), V_jkli = det(q_j, q_k, q_l, q_i) (22).
    p = RNG.normal(size=(5, 3))
    q, _ = classical_mds(d2(p))
    i, j, k, h, l = q
    v = signed_volume([j, k, l, h])
    printed = np.array([signed_volume([i, k, l, h]), signed_volume([j, i, l, h]),
                        signed_volume([j, k, i, h]), signed_volume([j, k, l, i])]) / v
    # printed order is (mu_ij, mu_ik, mu_ih, mu_il) against (p_j, p_k, p_h, p_l)
    assert np.linalg.norm(printed @ p[1:] - p[0]) > 1e-3
    swapped = printed[[0, 1, 3, 2]]
    assert_allclose(swapped @ p[1:], p[0], atol=1e-9)


def test_coplanar_branch_and_signs():
    # j, k, h, l in the plane z = 0, l outside triangle jkh (negative coordinate)
    p = np.array([[0.3, 0.2, 1.0], [0, 0, 0], [1, 0, 0], [0, 1, 0], [1.2, 1.1, 0]])
    w, branch = algorithm3(d2(p))
    assert branch == "coplanar"
    assert w[0] == 0.0
    assert_allclose(w @ p, 0, atol=1e-10)
    mu = barycentric_coplanar(d2(p), 4, (1, 2, 3))
    assert (np.sign(mu) == [-1, 1, 1]).all()


def test_colinear_branch_every_middle():
    for middle in range(3):
        line = np.array([0.0, 1.0, 3.0])
        order = [(0, 1, 2), (1, 0, 2), (0, 2, 1)][middle]
        pts = np.zeros((5, 3))
        pts[1:4, 0] = line[list(order)]
        pts[0] = [0.5, 2.0, 0.3]
        pts[4] = [0.2, -1.0, 2.0]
        w, branch = algorithm3(d2(pts))
        assert branch == "colinear"
        assert_allclose(w @ pts, 0, atol=1e-10)
        assert w[0] == 0 and w[4] == 0


def test_coplanar_four_node_constraint():
    p = np.array([[0.25, 0.25, 0], [0, 0, 0], [1, 0, 0], [0, 1, 0]])
    w, branch = coplanar_constraint(d2(p))
    assert branch == "coplanar"
    assert_allclose(w @ p, 0, atol=1e-12)
    w, branch = coplanar_constraint(d2(np.vstack([[0.2, 0.2, 1.0], p[1:]])))
    assert w is None and branch == "tetrahedron"


def test_scale_invariance():
    p = RNG.normal(size=(5, 3))
    w1, _ = algorithm3(d2(p))
    w2, _ = algorithm3(d2(p) / 7.3)
    assert_allclose(w1, w2, atol=1e-10)


def test_collocated_raises():
    p = RNG.normal(size=(5, 3))
    p[3] = p[2]
    with pytest.raises(DegenerateNeighbourhoodError, match="collocated"):
        algorithm3(d2(p), labels=list("ijkhl"))


def test_sine_rule_printed_slips():
    # triangle (i, j, l); fang2020 Case 2.2 (a1): d_jl / d_ij printed as
    # sin(t_ijl)/sin(t_ijl) = 1 and, in (b1), sin(t_jil)/sin(t_ijl); the sine rule
    # gives sin(t_jil)/sin(t_ilj).
    pi, pj, pl = np.array([0.0, 0, 0]), np.array([3.0, 0, 0]), np.array([0.5, 4.0, 0])

    def ang(a, b, c):
        u, v = b - a, c - a
        return np.arccos(u @ v / np.linalg.norm(u) / np.linalg.norm(v))

    t_i, t_j, t_l = ang(pi, pj, pl), ang(pj, pi, pl), ang(pl, pi, pj)
    d_ij, d_jl, d_il = np.linalg.norm(pj - pi), np.linalg.norm(pl - pj), np.linalg.norm(pl - pi)
    assert_allclose(d_il / d_ij, np.sin(t_j) / np.sin(t_l))  # printed correctly
    assert_allclose(d_jl / d_ij, np.sin(t_i) / np.sin(t_l))  # the correct form
    assert abs(d_jl / d_ij - 1.0) > 0.1  # printed (a1)/(b2)
    assert abs(d_jl / d_ij - np.sin(t_i) / np.sin(t_j)) > 0.1  # printed (b1)

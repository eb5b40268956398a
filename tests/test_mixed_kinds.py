"""Displacement, tetrahedral and gravity constraints in one ConstraintSystem."""

import numpy as np
import pytest

from optloc import NotLocalizableError, load_problem, localize, save_problem
from optloc.generators import random_network
from optloc.io import Problem
from optloc.network import Network


def mixed_network(seed=0):
    """Directed: a relative-position network (displacement; anchors measure nothing), two gravity nodes
    with two and three in-neighbours and no out-neighbours, and two angle nodes ``t1, t2`` that know Z,
    in tetrahedra ``[t1, t2, a, b]`` and ``[t2, t1, a, c]`` over anchors ``a, b, c``.  Only their own
    kind of constraint reaches the gravity and the angle nodes."""
    base = random_network(25, n_anchors=4, degree=10, sensors="relative_position", seed=seed)
    rng = np.random.default_rng(seed)
    n0 = base.n
    lo, hi = base.positions.min(axis=0), base.positions.max(axis=0)
    g1, g2, t1, t2 = range(n0, n0 + 4)
    d1, d2, d3, d4 = (int(v) for v in rng.choice(base.free, 4, replace=False))
    a, b, c = (int(v) for v in base.anchor_indices[:3])
    edges = [tuple(e) for e in base.edges.tolist()]
    edges += [e[::-1] for e in edges] + [(d1, g1), (d2, g1), (d4, g1), (d3, g2), (g1, g2)]
    sensors = [None if base.anchors[k] else s for k, s in enumerate(base.sensors)]
    sensors += ["relative_position", "relative_position", "angle", "angle"]
    net = Network(np.vstack([base.positions, rng.uniform(lo, hi, (4, 3))]), edges,
                  anchors=np.r_[base.anchors, [False] * 4], sensors=sensors, directed=True,
                  frames=np.concatenate([base.frames, np.stack([np.eye(3)] * 4)]),
                  knows_z=np.arange(n0 + 4) >= n0 + 2, knows_gravity=np.isin(np.arange(n0 + 4), [g1, g2]),
                  tetrahedra=[[t1, t2, a, b], [t2, t1, a, c]])
    return net, (g1, g2, t1, t2)


def test_mixed_network_exact_without_noise():
    net, (g1, g2, t1, t2) = mixed_network()
    assert net.degree()[g1] == 3 and net.degree()[g2] == 2  # too few in-neighbours for displacement
    loc = localize(Problem(net, seed=3))
    sources = {b.source for b in loc.system.batches}
    assert {"relative_position/nullspace", "tetrahedral", "gravity_xy", "gravity_z"} <= sources
    assert not loc.system.is_scalar
    np.testing.assert_allclose(loc.solution.positions, net.positions, atol=1e-8)


@pytest.mark.parametrize("drop, lost", [("tetrahedral", "t"), ("gravity", "g")])
def test_each_kind_is_needed(drop, lost):
    net, (g1, g2, t1, t2) = mixed_network()
    kinds = [k for k in ("displacement", "tetrahedral", "gravity") if k != drop]
    with pytest.raises(NotLocalizableError) as info:
        localize(Problem(net, seed=3), kinds=kinds)
    want = {t1, t2} if lost == "t" else {g1, g2}
    assert want <= set(info.value.nodes)


def test_mixed_problem_file_round_trip(tmp_path):
    net, _ = mixed_network(seed=1)
    prob = Problem(net, noise={"relative_position": 1e-3, "angle": 1e-3, "z_angle": 1e-3, "gravity": 1e-3},
                   seed=5)
    path = tmp_path / "mixed.json"
    save_problem(prob, path)
    again = load_problem(path)
    assert again.network.tetrahedra.tolist() == net.tetrahedra.tolist()
    assert again.network.knows_gravity.tolist() == net.knows_gravity.tolist()
    first, second = localize(prob).solution.positions, localize(again).solution.positions
    np.testing.assert_allclose(second, first, atol=1e-10)
    err = np.abs(first - net.positions).max() / np.ptp(net.positions)
    assert 1e-9 < err < 0.03  # bounded (the angle-only nodes amplify 1e-3 rad about tenfold)


def test_coordinate_blocks_are_solved_separately():
    # displacement (scalar), tetrahedral and gravity rows never couple x or y with z: the
    # closed form factors an x-y block and a z block, with the same answer as the whole M_ff
    import scipy.sparse.linalg as spla

    from optloc import ConstraintSystem
    from optloc.constraints import ConstraintBatch
    from optloc.solvers import solve_closed_form
    from optloc.solvers.closed_form import coordinate_blocks

    net, _ = mixed_network()
    loc = localize(Problem(net, seed=3))
    part = loc.system.partition(net.anchors)
    assert [g.tolist() for g in coordinate_blocks(part.M_ff)] == [[0, 1], [2]]
    assert loc.solution.info["coordinate_blocks"] == [[0, 1], [2]]
    pa = net.positions[net.anchors]
    whole = -spla.spsolve(part.M_ff.tocsc(), part.M_fa @ pa.reshape(-1)).reshape(-1, 3)
    np.testing.assert_allclose(loc.solution.positions[part.free], whole, atol=1e-9)
    # a user block that ties x to z of two free nodes joins all coordinates in one block
    i, j = (int(v) for v in part.free[:2])
    d = net.positions[j] - net.positions[i]
    w = np.zeros((1, 2, 1, 3))
    w[0, 0, 0], w[0, 1, 0] = [d[2], 0, -d[0]], [-d[2], 0, d[0]]  # (p_j - p_i) x-z cross term = 0
    tied = ConstraintSystem(list(loc.system.batches) + [ConstraintBatch([[i, j]], blocks=w, source="user")], net.n)
    assert [g.tolist() for g in coordinate_blocks(tied.partition(net.anchors).M_ff)] == [[0, 1, 2]]
    sol = solve_closed_form(tied.anchored(net.anchors, pa))
    assert "coordinate_blocks" not in sol.info
    np.testing.assert_allclose(sol.positions, net.positions, atol=1e-8)

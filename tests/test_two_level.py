"""Two-level CG: the spectral coarse space per METIS part and A-DEF2 (issue 16, item 1)."""

from __future__ import annotations

import numpy as np
import pytest
from known_answers import PROBLEMS

import optloc
from optloc.constraints import ConstraintBatch
from optloc.distributed.base import NeighbourStructure
from optloc.distributed.cg import solve_cg
from optloc.distributed.coarse import coarse_space
from optloc.distributed.engine import solve_partitioned
from optloc.exceptions import InputError, NotLocalizableError
from optloc.generators import random_network
from optloc.system import ConstraintSystem


@pytest.fixture(scope="module")
def relpos():
    net = random_network(400, n_anchors=6, degree=12, sensors="relative_position", seed=2)
    return net, optloc.build_system(optloc.Problem(net)).anchored


@pytest.fixture(scope="module")
def noisy_mixed():
    net = random_network(300, n_anchors=8, degree=12, seed=5, gravity=0.3)  # gravity rows: 3 x 3 blocks
    asm = optloc.build_system(optloc.Problem(net, noise={"relative_position": 0.02, "distance": 0.02,
                                                         "bearing": 0.01, "angle": 0.01, "ratio": 0.01,
                                                         "gravity": 0.01}, seed=1))
    return net, asm.anchored, optloc.solve_closed_form(asm.anchored)


def test_reaches_the_closed_form_on_scalar_and_noisy_block_systems(relpos, noisy_mixed):
    net, anchored = relpos
    sol = solve_cg(anchored, preconditioner="two_level", tolerance=1e-8)
    assert sol.status == "optimal"
    free = anchored.free
    np.testing.assert_allclose(sol.positions[free], net.positions[free], atol=1e-6 * np.abs(net.positions).max())
    net, anchored, ref = noisy_mixed
    assert not anchored.system.is_scalar
    sol = solve_cg(anchored, preconditioner="two_level", tolerance=1e-9, part_size=40)
    assert sol.status == "optimal"
    np.testing.assert_allclose(sol.positions, ref.positions, atol=1e-6 * np.abs(net.positions).max())


def test_one_product_and_one_reduction_a_step(relpos):
    _, anchored = relpos
    sol = solve_cg(anchored, preconditioner="two_level", tolerance=1e-8)
    info = sol.info
    # setup: two gathers (part constraints, E); start: the A-DEF2 correction and the first B r; then one a step
    assert info["reductions"] == 4 + sol.iterations + 2 * info["restarts"]
    s = NeighbourStructure(anchored)
    red, prod = s.reduction_cost(), s.product_cost()
    products = 1 + 2 + sol.iterations + 2 * info["restarts"]  # M Z rows, start (r0, M y), one a step
    assert info["rounds"] == s.setup_cost().rounds + products * prod.rounds + info["reductions"] * red.rounds


def test_far_fewer_steps_than_block_jacobi(relpos):
    _, anchored = relpos
    two = solve_cg(anchored, preconditioner="two_level", tolerance=1e-8)
    bj = solve_cg(anchored, tolerance=1e-8)
    assert two.iterations * 4 < bj.iterations
    assert two.info["rounds"] < bj.info["rounds"] / 2  # also in rounds, reductions paid for


def test_coarse_space_holds_each_parts_affine_maps(relpos):
    # the null space of a part's own constraints (relative positions): 1, x, y, z of its true positions,
    # in the parts no constraint ties to an anchor (anchors are fixed: there affine maps cost energy)
    net, anchored = relpos
    cs = coarse_space(anchored, part_size=50)
    pos = net.positions[anchored.free]
    z = cs.basis.toarray()
    c = anchored.system.C.tocsr()
    part_of = np.full(anchored.system.n, -1)
    part_of[anchored.free] = cs.labels
    checked = 0
    for p in range(cs.n_parts):
        own = cs.labels == p
        rows = [c.indices[c.indptr[r]:c.indptr[r + 1]] for r in range(c.shape[0])]
        internal = [m for m in rows if set(part_of[m]) - {-1} == {p}]
        if any((part_of[m] == -1).any() for m in internal):
            continue
        checked += 1
        basis = z[own][:, np.abs(z[own]).sum(axis=0) > 0]
        assert basis.shape[1] == cs.modes[p] >= 4 and not np.any(z[~own][:, np.abs(z[own]).sum(axis=0) > 0])
        aff = np.column_stack([np.ones(own.sum()), pos[own]])
        fit = basis @ np.linalg.lstsq(basis, aff, rcond=None)[0]
        np.testing.assert_allclose(fit, aff, atol=1e-7 * np.abs(aff).max())
    assert checked >= 2  # (seeded network: 2 of its 8 parts have no anchor in their own constraints)


def test_updates_read_only_neighbours_and_own_part(relpos):
    # node i's u_i = y_i + Z_i c, w_i = (M y)_i + (M Z)_i c: Z_i lives in i's part, (M Z)_i in the parts of
    # the nodes it shares constraints with; c comes from the counted reduction
    _, anchored = relpos
    cs = coarse_space(anchored, part_size=50)
    s = NeighbourStructure(anchored)
    free = anchored.free
    k = anchored.partition.K_ff.tocsr()
    part_of_col = np.repeat(np.arange(cs.n_parts), cs.modes)
    z, mz = cs.basis.tocsr(), cs.product.tocsr()
    share = (s.incidence.T @ s.incidence).tocsr()  # nodes sharing a constraint (a product reads them, relays counted)
    for i in range(free.size):
        members = share.indices[share.indptr[free[i]]:share.indptr[free[i] + 1]]
        nb = set(np.searchsorted(free, members[~anchored.mask[members]])) | {i}
        assert set(k.indices[k.indptr[i]:k.indptr[i + 1]]) <= nb
        assert set(part_of_col[z.indices[z.indptr[i]:z.indptr[i + 1]]]) <= {cs.labels[i]}
        assert set(part_of_col[mz.indices[mz.indptr[i]:mz.indptr[i + 1]]]) <= set(cs.labels[sorted(nb)])


def test_invariant_to_the_scale_of_the_constraints(relpos):
    # block Jacobi and the generalized eigenproblem make the steps independent of a global scale of M_ff
    net, anchored = relpos
    steps = solve_cg(anchored, preconditioner="two_level", tolerance=1e-8).iterations
    batches = [ConstraintBatch(b.nodes, weights=1e3 * b.weights, owner=b.owner) for b in anchored.system.batches]
    scaled = ConstraintSystem(batches, anchored.system.n).anchored(anchored.anchors, net.positions)
    sol = solve_cg(scaled, preconditioner="two_level", tolerance=1e-8)
    assert sol.status == "optimal" and abs(sol.iterations - steps) <= 1


def test_a_bundled_block_problem_and_bad_options():
    prob = optloc.load_problem(PROBLEMS / "wu_gravity_20.json")
    anchored = optloc.build_system(prob).anchored
    sol = solve_cg(anchored, preconditioner="two_level", tolerance=1e-10, part_size=5)
    ref = optloc.solve_closed_form(anchored)
    np.testing.assert_allclose(sol.positions, ref.positions, atol=1e-7 * np.abs(prob.network.positions).max())
    with pytest.raises(InputError, match="threshold"):
        coarse_space(anchored, threshold=0)
    with pytest.raises(InputError, match="part_size"):
        coarse_space(anchored, part_size=0)
    with pytest.raises(InputError, match="labels"):
        coarse_space(anchored, labels=np.zeros(3, int))
    with pytest.raises(InputError, match="part_size: expected an int in 1..1000"):
        coarse_space(anchored, part_size=5000)
    with pytest.raises(InputError, match="preconditioner"):
        solve_cg(anchored, preconditioner="multigrid")


def test_unlocalizable_is_refused():
    net = random_network(60, n_anchors=4, degree=3, min_degree=0, sensors="relative_position", seed=1,
                         localizable=False)
    anchored = optloc.build_system(optloc.Problem(net)).anchored
    with pytest.raises(NotLocalizableError):
        solve_cg(anchored, preconditioner="two_level", check=True)


def test_a_part_too_big_for_its_dense_eigenproblem_is_refused(monkeypatch):
    import optloc.distributed.coarse as coarse

    anchored = optloc.build_system(optloc.load_problem(PROBLEMS / "wu_gravity_20.json")).anchored
    monkeypatch.setattr(coarse, "MAX_PART_UNKNOWNS", 30)  # 20 free nodes x 3 unknowns in one part
    with pytest.raises(InputError, match=r"labels: part 0 has 20 free nodes; .* at most 10"):
        coarse.coarse_space(anchored, labels=np.zeros(anchored.n_free, int))


def test_reduction_trees_are_rooted_near_the_centre():
    # a chain 0 - 1 - ... - 8 (each constraint owned by its middle node): radius 4, so a reduction is 2 x 4
    # rounds, not the 2 x 8 of a tree rooted at an end
    b = ConstraintBatch([[i, i + 1, i + 2] for i in range(7)], weights=[[1.0, -2, 1]] * 7, owner=range(1, 8))
    s = NeighbourStructure(ConstraintSystem([b], 9).anchored([0, 8]))
    assert s.reduction_cost().rounds == 8 and s.reduction_cost().messages == 2 * 8


@pytest.mark.parametrize("name", sorted(p.name for p in PROBLEMS.glob("*.json")))
def test_every_bundled_problem_reaches_the_closed_form(name):
    prob = optloc.load_problem(PROBLEMS / name)
    anchored = optloc.build_system(prob).anchored
    ref = optloc.solve_closed_form(anchored)
    scale = np.abs(ref.positions).max()
    for sol in (solve_cg(anchored, preconditioner="two_level", tolerance=1e-9, part_size=8),
                solve_partitioned(anchored, method="cg", n_parts=2, tolerance=1e-9, part_size=8)):
        assert sol.status == "optimal", sol.stop_reason
        np.testing.assert_allclose(sol.positions, ref.positions, atol=1e-6 * scale)

"""The measurement Jacobian against central finite differences of Measurements.replay, for every kind."""

from __future__ import annotations

import numpy as np
import pytest
from known_answers import PROBLEMS
from scipy.spatial.transform import Rotation

from optloc.accuracy.jacobian import FRAME_KINDS, measurement_jacobian
from optloc.generators import random_network
from optloc.geometry import random_rotations
from optloc.io import load_problem
from optloc.measurements import NOISE_KINDS, simulate

NETS = [(p.stem, load_problem(p).network) for p in sorted(PROBLEMS.glob("*.json"))]
NETS = [(n, net) for n, net in NETS if len(simulate(net, seed=0))]  # fang2020_fig4 gives constraints, no records
NETS.append(("random_mixed", random_network(40, sensors="mixed", seed=7)))


def _stack(meas) -> np.ndarray:
    return np.concatenate([t.value.reshape(-1) for t in meas.tables.values()])


@pytest.mark.parametrize("name,net", NETS, ids=[n for n, _ in NETS])
def test_jacobian_matches_finite_differences(name, net):
    rng = np.random.default_rng(11)
    meas = simulate(net, {k: 0.01 for k in NOISE_KINDS}, seed=1)
    scale = float(np.ptp(net.positions, axis=0).max())
    pos = net.positions + rng.normal(scale=0.02 * scale, size=net.positions.shape)  # off the truth
    frames = random_rotations(net.n, 3)
    jac = measurement_jacobian(meas, pos, frames)
    assert jac.matrix.shape == (jac.record_rows[-1], 3 * (jac.free.size + jac.frame_nodes.size))
    np.testing.assert_allclose(jac.values, _stack(meas.replay(pos, frames)), atol=1e-14)
    kinds = np.concatenate([[k] * (len(t) * (3 if t.value.ndim == 2 else 1)) for k, t in meas.tables.items()])
    for _trial in range(3):
        dp = np.zeros_like(pos)
        dp[jac.free] = rng.normal(size=(jac.free.size, 3))
        w = np.zeros((net.n, 3))
        w[jac.frame_nodes] = rng.normal(size=(jac.frame_nodes.size, 3))
        h = 1e-6 * scale
        rot_p = Rotation.from_rotvec(1e-6 * w).as_matrix()
        rot_m = Rotation.from_rotvec(-1e-6 * w).as_matrix()
        plus = _stack(meas.replay(pos + h * dp, frames @ rot_p))
        minus = _stack(meas.replay(pos - h * dp, frames @ rot_m))
        fd = (plus - minus) / 2e-6  # per unit of the direction (dp scaled by `scale`, w in radians)
        x = np.concatenate([scale * dp[jac.free].ravel(), w[jac.frame_nodes].ravel()])
        lin = jac.matrix @ x
        for k in meas.tables:
            sel = kinds == k
            err = np.abs(lin[sel] - fd[sel]).max()
            assert err <= 1e-5 * max(1.0, np.abs(fd[sel]).max()), (k, err)


def test_every_kind_is_checked():
    kinds = set()
    for _, net in NETS:
        kinds |= set(simulate(net, seed=0).kinds)
    assert kinds == set(NOISE_KINDS)


def test_frame_columns_only_for_frame_kinds_and_tangent_rows():
    net = random_network(40, sensors="mixed", seed=7)
    meas = simulate(net, seed=0)
    jac = measurement_jacobian(meas)
    expect = np.unique(np.concatenate([meas.tables[k].at for k in FRAME_KINDS if k in meas.tables]))
    np.testing.assert_array_equal(jac.frame_nodes, expect)
    frame = jac.frame_part.tocsr()
    for k in meas.tables:
        ids = meas.record_ids(k)
        rows = np.concatenate([np.arange(jac.record_rows[i], jac.record_rows[i + 1]) for i in ids])
        nz = frame[rows].nnz
        assert (nz > 0) == (k in FRAME_KINDS), k
    # a bearing's rows are tangent to the bearing: g^T J = 0
    b = meas.tables["bearing"]
    ids = meas.record_ids("bearing")
    dense = jac.matrix[jac.record_rows[ids[0]]: jac.record_rows[ids[0]] + 3].toarray()
    np.testing.assert_allclose(b.value[0] @ dense, 0, atol=1e-12)

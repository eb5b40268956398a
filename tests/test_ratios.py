"""The batched ratio-matrix estimate equals the per-set one, with noise, for every kind."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from optloc import random_network, simulate
from optloc.constraints.displacement import _adjacency_sets, _cliques
from optloc.constraints.ratios import ratio_matrix
from optloc.constraints.ratios_batch import LocalFacts, ratio_matrices
from optloc.network import SENSOR_KINDS

NOISE = {"distance": 0.01, "angle": 0.01, "bearing": 0.01, "ratio": 0.01, "relative_position": 0.1}


@pytest.mark.parametrize("kind", ["mixed", *SENSOR_KINDS])
def test_batched_equals_scalar(kind):
    net = random_network(40, degree=16, sensors=kind, seed=1)
    meas = simulate(net, NOISE, seed=2)
    adj_sets = _adjacency_sets(net)
    sets = {}
    for i in range(net.n):
        for c in _cliques(adj_sets, net.neighbors(i).tolist()):
            if len(c) >= 3:
                sets.setdefault(len(c) + 1, []).append([i, *c])
    facts = LocalFacts(meas)
    compared = 0
    for rows in sets.values():
        d2, ok = ratio_matrices(facts, np.array(rows))
        for k, row in enumerate(rows):
            ref = ratio_matrix(meas, row)
            assert (ref is None) == (not ok[k])
            if ref is not None:
                assert_allclose(d2[k], ref, rtol=1e-9)
                compared += 1
    assert compared > 20


def test_undetermined_set_is_reported():
    # a triangle of bearing-free, distance-free nodes: only one angle per triangle
    from optloc.network import Network

    net = Network([[0, 0, 0], [3, 0, 0], [0, 4, 0]], [(0, 1), (1, 2), (0, 2)], anchors=[0],
                  sensors=["angle", None, None], seed=0)
    meas = simulate(net)
    assert ratio_matrix(meas, [0, 1, 2]) is None
    _, ok = ratio_matrices(LocalFacts(meas), np.array([[0, 1, 2]]))
    assert not ok[0]

"""random_network: radius graphs, gravity nodes, seeds and bad arguments."""

from __future__ import annotations

import numpy as np
import pytest

import optloc
from optloc.exceptions import InputError
from optloc.generators import random_network


def test_radius_gives_the_unit_disk_graph_plus_nearest_neighbours():
    net = random_network(60, seed=3, radius=20.0, min_degree=0, localizable=False)
    p, e = net.positions, net.edges
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    want = {(i, j) for i in range(net.n) for j in range(i + 1, net.n) if d[i, j] < 20.0}
    assert {tuple(sorted(x)) for x in e.tolist()} == want
    knn = random_network(60, seed=3, radius=20.0, min_degree=4, localizable=False)
    assert len(knn.edges) >= len(e) and np.bincount(knn.edges.ravel(), minlength=knn.n).min() >= 4


def test_localizable_radius_network_is_solved_exactly():
    net = random_network(80, seed=4, radius=30.0, sensors="relative_position")
    sol = optloc.localize(optloc.Problem(net)).solution
    assert sol.status == "optimal" and sol.rmse(net.positions) < 1e-8


def test_gravity_share_and_seed_stream():
    net = random_network(40, seed=5, gravity=0.25, localizable=False)
    assert int(net.knows_gravity.sum()) == round(0.25 * net.n)
    again = random_network(40, seed=5, gravity=0.25, localizable=False)
    assert np.array_equal(net.knows_gravity, again.knows_gravity)
    # the default draws nothing extra: a caller's generator continues as before the option existed
    a, b = np.random.default_rng(9), np.random.default_rng(9)
    random_network(20, seed=a, localizable=False)
    random_network(20, seed=b, localizable=False, gravity=0.0)
    assert a.random() == b.random()


@pytest.mark.parametrize("kw, match", [({"radius": -1.0}, "radius"), ({"radius": float("nan")}, "radius"),
                                       ({"gravity": 1.5}, "gravity"), ({"n_anchors": 3}, "n_anchors")])
def test_bad_arguments(kw, match):
    with pytest.raises(InputError, match=match):
        random_network(10, seed=0, **kw)

"""Identifiability to first order: hand-built cases and invariance under similarities."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from optloc.accuracy.identifiability import identifiability
from optloc.generators import random_network
from optloc.measurements import simulate
from optloc.network import Network

ANCHORS = [[0.0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]]
FREE = [3.0, 4.0, 2.5]


def _net(sensor, n_nb, **kw):
    """Free node 0 measuring ``n_nb`` anchors with ``sensor``; the anchors measure nothing."""
    pos = [FREE] + ANCHORS[:n_nb]
    return Network(pos, [(0, j) for j in range(1, n_nb + 1)], anchors=list(range(1, n_nb + 1)),
                   sensors={0: sensor}, seed=0, **kw)


def _verdict(net):
    return identifiability(simulate(net))


def test_distance_node_two_neighbours_is_not_determined():
    ident = _verdict(_net("distance", 2))
    assert ident.freedom.tolist() == [1] and ident.nullity == 1 and ident.rank == 2


def test_distance_node_three_neighbours_is_determined_to_first_order():
    ident = _verdict(_net("distance", 3))  # a flip ambiguity globally, none to first order
    assert ident.freedom.tolist() == [0] and ident.nullity == 0 and ident.rank == 3
    assert ident.determined.tolist() == [True]


def test_bearing_node_with_one_neighbour():
    ident = _verdict(_net("bearing", 1))
    # 3 positions + 3 frame angles, 2 informative rows: the node moves freely (range, and sideways with its frame)
    assert ident.freedom.tolist() == [3]
    assert ident.rank == 2 and ident.nullity == 4
    assert ident.jacobian.frame_nodes.tolist() == [0]


def test_bearing_node_two_neighbours_needs_gravity_for_its_frame():
    without = _verdict(_net("bearing", 2))
    assert without.freedom.tolist() != [0]
    ident = _verdict(_net("bearing", 2, knows_gravity={0: True}))
    assert ident.freedom.tolist() == [0] and ident.nullity == 0 and ident.rank == 6
    assert ident.frame_freedom.tolist() == [0]


def test_gravity_fixes_only_the_tilt_of_a_frame():
    # one relative position + gravity: the yaw about the vertical stays free, so the node turns about the anchor
    ident = _verdict(_net("relative_position", 1, knows_gravity={0: True}))
    assert ident.freedom.tolist() == [1] and ident.rank == 5
    # a second relative position fixes the yaw
    assert _verdict(_net("relative_position", 2, knows_gravity={0: True})).freedom.tolist() == [0]
    # without gravity one relative position leaves the frame and the node on a sphere
    assert _verdict(_net("relative_position", 1)).freedom.tolist() == [2]


def test_anchor_frames_are_nuisances_too():
    # anchors 1, 2 measure bearings to the free node 0 in their unknown frames: two rays fix 0 only with frames known
    pos = [FREE] + ANCHORS[:2]
    net = Network(pos, [(0, 1), (0, 2)], anchors=[1, 2], sensors={1: "bearing", 2: "bearing"}, seed=0)
    assert _verdict(net).freedom.tolist() == [3]
    net = Network(pos, [(0, 1), (0, 2)], anchors=[1, 2], sensors={1: "relative_position", 2: "relative_position"},
                  seed=0)
    assert _verdict(net).freedom.tolist() == [1]  # each anchor's vector fixes only its distance: a circle


@pytest.mark.parametrize("seed", [0, 1])
def test_verdict_is_invariant_under_similarities(seed):
    net = random_network(40, sensors="mixed", degree=6, min_degree=3, seed=seed, localizable=False)
    base = identifiability(simulate(net, seed=0))
    rot = Rotation.random(random_state=seed).as_matrix()
    for a, t in [(rot, np.zeros(3)), (np.eye(3), np.array([1e3, -5e2, 7.0])), (1e-3 * np.eye(3), np.zeros(3)),
                 (250.0 * rot, np.array([3.0, 1.0, -2.0]))]:
        moved = net.transformed(a, t)
        ident = identifiability(simulate(moved, seed=0))
        np.testing.assert_array_equal(ident.freedom, base.freedom)
        assert (ident.nullity, ident.rank) == (base.nullity, base.rank)


def test_mixed_random_network_has_some_verdicts():
    net = random_network(60, sensors="mixed", seed=3)
    ident = identifiability(simulate(net, seed=0))
    assert ident.freedom.shape == (60,)
    assert ident.determined.all()  # degree ~10: the measurements determine every node

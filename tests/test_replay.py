"""Measurements.replay: the records of a measurement set, re-evaluated exactly at a placement."""

from __future__ import annotations

import numpy as np
import pytest
from known_answers import PROBLEMS

from optloc.exceptions import InputError
from optloc.generators import random_network
from optloc.geometry import random_rotations
from optloc.io import load_problem
from optloc.measurements import NOISE_KINDS, simulate

NOISE = {k: 0.05 for k in NOISE_KINDS}


def _networks():
    nets = [(p.stem, load_problem(p).network) for p in sorted(PROBLEMS.glob("*.json"))]
    net = random_network(60, sensors="mixed", seed=4)
    nets.append(("random_mixed", net))
    return nets


NETWORKS = _networks()


def _same_structure(a, b) -> None:
    assert list(a.tables) == list(b.tables)
    for k, t in a.tables.items():
        u = b.tables[k]
        np.testing.assert_array_equal(t.at, u.at)
        np.testing.assert_array_equal(t.to, u.to)
        np.testing.assert_array_equal(t.sigma, u.sigma)
        np.testing.assert_array_equal(t.source_index, u.source_index)
    assert a.offsets == b.offsets


def test_bundled_problems_cover_every_kind():
    kinds = set()
    for _, net in NETWORKS:
        kinds |= set(simulate(net, seed=0).kinds)
    assert kinds == set(NOISE_KINDS)


@pytest.mark.parametrize("name,net", NETWORKS, ids=[n for n, _ in NETWORKS])
def test_replay_at_own_positions_is_exact(name, net):
    meas = simulate(net, seed=0)
    again = meas.replay(net.positions)
    _same_structure(meas, again)
    for k, t in meas.tables.items():
        np.testing.assert_array_equal(again.tables[k].value, t.value, err_msg=k)


@pytest.mark.parametrize("name,net", NETWORKS, ids=[n for n, _ in NETWORKS])
def test_replay_of_noisy_simulation_at_truth_is_noise_free(name, net):
    noisy = simulate(net, {k: v for k, v in NOISE.items()}, seed=1)
    clean = simulate(net, seed=0)
    again = noisy.replay(net.positions, net.frames)
    _same_structure(noisy, again)
    for k, t in clean.tables.items():
        np.testing.assert_allclose(again.tables[k].value, t.value, rtol=0, atol=1e-12, err_msg=k)
        assert not np.allclose(noisy.tables[k].value, t.value) or k not in NOISE


def test_replay_network_keeps_everything_but_placement():
    name, net = NETWORKS[-1]
    rng = np.random.default_rng(3)
    pos = net.positions + rng.normal(scale=0.5, size=net.positions.shape)
    frames = random_rotations(net.n, 5)
    meas = simulate(net, NOISE, seed=2)
    other = meas.replay(pos, frames).network
    np.testing.assert_array_equal(other.positions, pos)
    np.testing.assert_array_equal(other.frames, frames)
    np.testing.assert_array_equal(other.edges, net.edges)
    np.testing.assert_array_equal(other.anchors, net.anchors)
    np.testing.assert_array_equal(other.knows_z, net.knows_z)
    np.testing.assert_array_equal(other.knows_gravity, net.knows_gravity)
    np.testing.assert_array_equal(other.tetrahedra, net.tetrahedra)
    assert other.sensors == net.sensors and other.labels == net.labels and other.directed == net.directed
    # and the values are those of a fresh noise-free simulation of that network
    fresh = simulate(other, seed=0)
    for k, t in fresh.tables.items():
        np.testing.assert_allclose(meas.replay(pos, frames).tables[k].value, t.value, atol=1e-12)


def test_replay_of_loaded_records_keeps_ids_and_source_index():
    name, net = NETWORKS[-1]
    meas = simulate(net, NOISE, seed=2)
    recs = meas.to_records()[::-1]
    from optloc.measurements import Measurements

    loaded = Measurements.from_records(net, recs)
    again = loaded.replay(net.positions)
    _same_structure(loaded, again)
    assert again.source_indices().tolist() == loaded.source_indices().tolist()


def test_replay_rejects_bad_placements():
    _, net = NETWORKS[-1]
    meas = simulate(net, seed=0)
    with pytest.raises(InputError):
        meas.replay(net.positions[:-1])
    bad = net.positions.copy()
    bad[0] = np.nan
    with pytest.raises(InputError):
        meas.replay(bad)
    with pytest.raises(InputError):
        meas.replay(net.positions, np.ones((net.n, 3, 3)))


@pytest.mark.parametrize("kind", ["bearing", "gravity"])
def test_direction_noise_is_tangent_gaussian_with_rms_sigma(kind):
    """sigma is the RMS angle; each tangent component has variance sigma^2 / 2 (issue 12)."""
    from optloc.measurements import _perturb_directions

    rng = np.random.default_rng(0)
    m, sigma = 200_000, 0.02
    g = rng.normal(size=(m, 3))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    out = _perturb_directions(g, sigma, np.random.default_rng(1))
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-14)
    ang = np.arccos(np.clip(np.einsum("ij,ij->i", out, g), -1, 1))
    # angle^2 is sigma^2/2 * chi^2_2 (exponential): mean sigma^2, sd sigma^2, so se = sigma^2 / sqrt(m)
    assert abs(np.mean(ang**2) / sigma**2 - 1) < 4 / np.sqrt(m)
    # one tangent component (along a fixed perpendicular) has variance sigma^2 / 2
    u = np.cross(g, [0.0, 0.0, 1.0])
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    comp = np.einsum("ij,ij->i", out, u)
    assert abs(np.var(comp) / (sigma**2 / 2) - 1) < 4 * np.sqrt(2 / m)
    # and a whole simulation draws it: the RMS angle of simulated records is sigma
    if kind == "bearing":
        net = random_network(80, sensors="bearing", seed=2)
    else:
        from optloc.network import Network

        net = Network(rng.uniform(size=(3000, 3)), [(0, 1)], anchors=[0], knows_gravity=True, seed=2)
    noise = {kind: sigma}
    meas, clean = simulate(net, noise, seed=3), simulate(net, seed=0)
    a, b = meas.tables[kind].value, clean.tables[kind].value
    rms = np.sqrt(np.mean(np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1, 1)) ** 2))
    assert abs(rms / sigma - 1) < 5 / np.sqrt(len(a))

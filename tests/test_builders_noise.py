"""Builders tolerate noise (issue 11): no failure on good noisy data, valid output, replayable skips, policies."""

import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from known_answers import PROBLEMS

from optloc import Network, load_problem
from optloc.constraints import displacement_constraints, gravity_constraints, tetrahedral_constraints
from optloc.exceptions import DegenerateGeometryError, DegenerateGeometryWarning
from optloc.generators import random_network
from optloc.measurements import simulate
from optloc.solvers.closed_form import solve_closed_form
from optloc.system import ConstraintSystem


def noise(level: float) -> dict:
    """Relative noise ``level``: angles in radians, lengths as a fraction of the scale."""
    return {"distance": level, "relative_position": level, "bearing": level, "angle": level, "ratio": level,
            "z_angle": level, "ray_plane_angle": level, "gravity": level}


def scaled(net: Network, level: float) -> dict:
    """``noise(level)`` with lengths in units of the network's extent."""
    ext = float(np.ptp(net.positions, axis=0).max())
    out = noise(level)
    out["distance"] = out["relative_position"] = level * ext
    return out


def valid(batches, net) -> int:
    for b in batches:
        b.validate(net.n, labels=net.labels)  # never raises on a builder's own output
    return sum(b.m for b in batches)


def structure(batches) -> list:
    return sorted((b.source, tuple(r)) for b in batches for r in b.nodes.tolist())


@pytest.mark.parametrize("level", [1e-3, 1e-2, 1e-1])
@pytest.mark.parametrize("mode", ["nullspace", pytest.param("combinations", marks=pytest.mark.slow)])
def test_displacement_on_fig5_never_fails(level, mode):
    prob = load_problem(PROBLEMS / "fang2020_fig5.json")
    net = prob.network
    for seed in range(2):
        meas = simulate(net, scaled(net, level), seed=seed)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DegenerateGeometryWarning)
            res = displacement_constraints(meas, mode=mode)
        assert valid(res.batches, net) > 0


@pytest.mark.slow
def test_issue_item3_combinations_on_noisy_fig5_solves():
    prob = load_problem(PROBLEMS / "fang2020_fig5.json")
    net = prob.network
    meas = simulate(net, {"distance": 0.1, "angle": 0.001}, seed=prob.seed)
    res = displacement_constraints(meas, mode="combinations")
    sol = solve_closed_form(ConstraintSystem(res.batches, net.n).anchored(net.anchors, net.positions[net.anchors]))
    assert sol.rmse(net.positions) < 50  # side 400; it raised a ConstraintError before


@pytest.mark.parametrize("policy", ["skip", "weight"])
def test_displacement_skip_replay_same_structure(policy):
    net = random_network(14, degree=7, seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DegenerateGeometryWarning)
        first = displacement_constraints(simulate(net, noise(0.02), seed=3), mode="combinations", degenerate=policy)
        # same records, exact values: the same structure once the skips are replayed
        again = displacement_constraints(simulate(net, {}, seed=3), mode="combinations", degenerate=policy,
                                         skip=first.skipped)
    assert first.weighted if policy == "weight" else first.skipped  # near-degenerate sets at this noise
    assert set(first.skipped) <= set(again.skipped)
    exact = set(first.degenerate) | set(again.degenerate)  # degenerate branches may differ (documented)

    def generic(res):
        rows = [(b.source, int(o), tuple(r)) for b in res.batches for o, r in zip(b.owner.tolist(), b.nodes.tolist())]
        return sorted(x for x in rows if ("displacement", x[1], tuple(sorted(set(x[2]) - {x[1]}))) not in exact)

    assert generic(first) == generic(again)


def test_forced_skip_removes_exactly_those_elements():
    net = random_network(30, degree=9, seed=4)
    meas = simulate(net, {}, seed=0)
    full = displacement_constraints(meas)
    owners = [b.owner for b in full.batches]
    rp = meas.tables["relative_position"]
    i = int(rp.at[0])
    key = ("displacement", i, tuple(sorted(rp.to[rp.at == i].tolist())))
    part = displacement_constraints(meas, skip=[key])
    assert part.skipped == [key]
    lost = sum(int((o == i).sum()) for o, b in zip(owners, full.batches) if b.source == "relative_position/nullspace")
    assert full.n_constraints - part.n_constraints == lost > 0


def test_degenerate_policies_displacement():
    net = random_network(14, degree=7, seed=3)
    noisy = simulate(net, noise(0.02), seed=3)
    with pytest.raises(DegenerateGeometryError) as err:
        displacement_constraints(noisy, mode="combinations", degenerate="raise")
    assert all(lab in net.labels for lab in err.value.nodes) and err.value.element[0] == "displacement"
    with pytest.warns(DegenerateGeometryWarning, match="skipped"):
        skipped = displacement_constraints(noisy, mode="combinations", degenerate="skip")
    weighted = displacement_constraints(noisy, mode="combinations", degenerate="weight")
    assert skipped.skipped and not skipped.weighted
    assert weighted.weighted and not weighted.skipped
    assert set(weighted.weighted) == set(skipped.skipped)
    assert all(0 <= f < 1 for f in weighted.weighted.values())
    # nullspace elements are never near degenerate: "raise" builds the same as the default
    a = displacement_constraints(noisy, degenerate="raise")
    b = displacement_constraints(noisy)
    assert a.n_constraints == b.n_constraints and not a.skipped


def test_messages_name_labels():
    net = random_network(14, degree=7, seed=3)
    labels = [f"n{k}" for k in range(net.n)]
    net = Network(net.positions, [(labels[a], labels[b]) for a, b in net.edges], anchors=[labels[k] for k in
                  np.flatnonzero(net.anchors)], sensors=net.sensors, labels=labels, seed=0)
    noisy = simulate(net, noise(0.02), seed=3)
    with pytest.raises(DegenerateGeometryError, match=r"nodes \['n\d+'"):
        displacement_constraints(noisy, mode="combinations", degenerate="raise")


def fig4_measured() -> Network:
    """fang2020 Fig. 4 with its constraints measured: f1 sees three coplanar anchors, f2 two colinear nodes."""
    prob = load_problem(PROBLEMS / "fang2020_fig4.json")
    lab = prob.network.labels
    edges = [("a2", "f1"), ("a3", "f1"), ("a4", "f1"), ("a3", "f2"), ("f1", "f2"), ("a1", "f3"), ("a4", "f3"),
             ("f1", "f3"), ("f2", "f3")]
    return Network(prob.network.positions, edges, anchors=["a1", "a2", "a3", "a4"], directed=True, labels=lab,
                   sensors=[None] * 4 + ["relative_position"] * 3, seed=0)


@pytest.mark.parametrize("policy", ["raise", "skip", "weight"])
def test_fig4_noise_free_stays_exact(policy):
    net = fig4_measured()
    res = displacement_constraints(simulate(net, {}, seed=0), degenerate=policy)
    assert {k[1] for k in res.degenerate} == {4, 5}  # f1 coplanar, f2 colinear: the exact branches
    sol = solve_closed_form(ConstraintSystem(res.batches, net.n).anchored(net.anchors, net.positions[net.anchors]))
    np.testing.assert_allclose(sol.positions, net.positions, atol=1e-9)


@pytest.mark.parametrize("seed", range(6))
def test_issue_item4_flat_tetrahedron_kept(seed):
    prob = load_problem(PROBLEMS / "chen2022_fig2.json")
    net = prob.network
    meas = simulate(net, {"angle": 0.01, "z_angle": 0.01, "ray_plane_angle": 0.01}, seed=seed)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DegenerateGeometryWarning)
        batch = tetrahedral_constraints(meas)
        raised = tetrahedral_constraints(meas, degenerate="raise")  # 7 % of a regular one's volume is not flat
    assert batch.m == raised.m == 3 and not batch.skipped and not batch.weighted
    valid(batch.batches, net)
    sol = solve_closed_form(ConstraintSystem(batch.batches, net.n).anchored(net.anchors, net.positions[net.anchors]))
    assert sol.rmse(net.positions) < 1.5


@pytest.mark.parametrize("level", [1e-3, 3e-2, 1e-1])
def test_tetrahedral_policies_and_replay(level):
    prob = load_problem(PROBLEMS / "chen2022_fig2.json")
    net = prob.network
    meas = simulate(net, noise(level), seed=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DegenerateGeometryWarning)
        w = tetrahedral_constraints(meas, near_tol=0.2)  # 6234 (nu 0.086) is near degenerate at 0.2
        s = tetrahedral_constraints(meas, near_tol=0.2, degenerate="skip")
        again = tetrahedral_constraints(simulate(net, {}, seed=5), near_tol=0.2, degenerate="skip", skip=s.skipped)
    assert ("tetrahedron", 2) in w.weighted and ("tetrahedron", 2) in s.skipped
    assert w.m == 3 and s.m == 2 and again.m == 2 and again.skipped == s.skipped
    assert structure([s]) == structure([again])
    valid(w.batches + s.batches, net)
    with pytest.raises(DegenerateGeometryError, match=r"tetrahedra\[2\] .*nodes \[6, 2, 3, 4\]"):
        tetrahedral_constraints(meas, near_tol=0.2, degenerate="raise")


@pytest.mark.parametrize("weights", ["nullspace", "paper"])
@pytest.mark.parametrize("level", [1e-3, 1e-2, 1e-1])
def test_gravity_never_fails_and_replays(weights, level):
    prob = load_problem(PROBLEMS / "wu_gravity_20.json")
    net = prob.network
    meas = simulate(net, scaled(net, level), seed=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DegenerateGeometryWarning)
        res = gravity_constraints(meas, weights=weights, degenerate="skip", near_tol=0.3)
        assert valid(res, net) > 0
        again = gravity_constraints(simulate(net, {}, seed=0), weights=weights, degenerate="skip", near_tol=0.3,
                                    skip=res.skipped)
    if weights == "nullspace":
        assert not res.skipped  # orthonormal weights: never near degenerate
    assert set(res.skipped) <= set(again.skipped)
    node = int(np.flatnonzero(~net.anchors)[0])
    forced = gravity_constraints(meas, weights=weights, skip=[("gravity", node)])
    assert {("gravity", node, "xy"), ("gravity", node, "z")} <= set(forced.skipped)
    assert all(node not in b.owner for b in forced)


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), level=st.floats(1e-3, 1e-1), mode=st.sampled_from(["nullspace", "combinations"]))
def test_random_networks_never_fail(seed, level, mode):
    net = random_network(14, degree=6, seed=seed)
    meas = simulate(net, scaled(net, level), seed=seed + 1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DegenerateGeometryWarning)
        res = displacement_constraints(meas, mode=mode)
        valid(res.batches, net)
        again = displacement_constraints(meas, mode=mode, skip=res.skipped)
    assert structure(again.batches) == structure(res.batches)

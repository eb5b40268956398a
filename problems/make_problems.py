"""Regenerate the bundled problem files (run from anywhere: python problems/make_problems.py).

fang2020_fig4.json  the 7-node network of Fig. 4 with its three displacement
                    constraints given directly (no sensors, no measurements).
fang2020_fig5.json  4 anchors, 23 free nodes, mixed kinds.  Nodes 1, 2, 3, 5, 6,
                    7 sit at the coordinates of eqs. (66) and (68) with the kinds
                    the paper names (1: R, 2: RoD, 3: B, 5: R, 6: A, 7: D); node
                    5 measures exactly nodes 1, 2, 6, 7, so its constraint is
                    (67), e_51 + e_52 = 0.  Anchor 4 (the paper gives no
                    coordinates) is at (-100, 100, 180), off the plane z = 0 of
                    anchors 1-3.  Nodes 8-27: uniform in [-200, 200]^2 x [0, 200]
                    from seed 5, kinds cycling R, D, B, A, RoD, joined within
                    radius 210 (node 5 excepted).
random_mixed_100.json  100 free + 8 anchors, random geometric, mean degree 16,
                    mixed kinds (random_network(100, n_anchors=8, degree=16, seed=5)).
chen2022_fig2.json  Fig. 2 / section VI of chen2022-angle-tetrahedra: anchors 1, 2,
                    free nodes 3-6 at the printed coordinates with the printed
                    initial estimates, tetrahedra 6134, 6345, 6234 (node 6 knows Z);
                    free nodes measure angles, the anchors nothing.
wu_gravity_20.json  directed, 3 anchors + 20 free nodes in [0, 10]^3 (seed 20); each free
                    node measures two earlier nodes (2-reachable from the anchors) and two
                    random others by relative position, and the gravity direction.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from optloc.generators import random_network
from optloc.geometry import random_rotations
from optloc.io import Problem, problem_to_dict
from optloc.network import Network

HERE = Path(__file__).resolve().parent


def fig4() -> dict:
    labels = ["a1", "a2", "a3", "a4", "f1", "f2", "f3"]
    pos = [[0, 0, 20], [0, 0, 0], [10, -10, 0], [0, 20, 0], [10, 20, 0], [10, 40, 0], [2.5, 30, 30]]
    # e_{a2 f1} - 2/3 e_{a3 f1} - e_{a4 f1} = 0, with e_ij = p_j - p_i, etc.
    cons = [
        {"nodes": ["f1", "a2", "a3", "a4"], "weights": [-2 / 3, -1.0, 2 / 3, 1.0]},
        {"nodes": ["f2", "a3", "f1"], "weights": [-1.5, -1.0, 2.5]},
        {"nodes": ["f3", "a1", "a4", "f1", "f2"], "weights": [-0.5, 0.75, -0.375, -0.875, 1.0]},
    ]
    edges = [["a2", "f1"], ["a3", "f1"], ["a4", "f1"], ["a3", "f2"], ["f1", "f2"],
             ["a1", "f3"], ["a4", "f3"], ["f1", "f3"], ["f2", "f3"]]
    nodes = [{"id": lab, "position": p, "anchor": lab.startswith("a"), "sensor": None}
             for lab, p in zip(labels, pos)]
    return {"format": "optloc-problem", "version": 1, "name": "fang2020 Fig. 4",
            "description": "Fig. 4 of fang2020-mixed-measurements: three displacement constraints given directly.",
            "nodes": nodes, "edges": edges, "noise": {}, "constraints": cons}


def fig5() -> dict:
    rng = np.random.default_rng(5)
    fixed = {1: [-200, -200, 0], 2: [200, -200, 0], 3: [200, 200, 0], 4: [-100, 100, 180],
             5: [0, -200, 0], 6: [0, -200, 100], 7: [0, 0, 100]}
    kinds = {1: "relative_position", 2: "ratio", 3: "bearing", 4: "distance", 5: "relative_position",
             6: "angle", 7: "distance"}
    cycle = ["relative_position", "distance", "bearing", "angle", "ratio"]
    pos = np.zeros((27, 3))
    for k, v in fixed.items():
        pos[k - 1] = v
    pos[7:] = rng.uniform([-200, -200, 0], [200, 200, 200], (20, 3))
    for k in range(8, 28):
        kinds[k] = cycle[(k - 8) % 5]
    pairs = {tuple(sorted(p)) for p in cKDTree(pos).query_pairs(210.0)}
    pairs = {p for p in pairs if 4 not in p}  # node 5 (index 4) measures only 1, 2, 6, 7
    pairs |= {(0, 4), (1, 4), (4, 5), (4, 6)}
    edges = [(a + 1, b + 1) for a, b in sorted(pairs)]  # labels are 1..27
    net = Network(pos, edges, anchors=[1, 2, 3, 4], sensors=[kinds[k] for k in range(1, 28)],
                  frames=random_rotations(27, rng), labels=list(range(1, 28)))
    doc = problem_to_dict(Problem(net, seed=7, name="fang2020 Fig. 5 (reconstructed)"), include_measurements=False)
    doc["description"] = ("Fig. 5 of fang2020-mixed-measurements: nodes 1,2,3,5,6,7 at eqs. (66), (68); "
                          "the rest chosen as documented in problems/make_problems.py.")
    return doc


def random100() -> dict:
    net = random_network(100, n_anchors=8, degree=16, seed=5)
    doc = problem_to_dict(Problem(net, seed=11, name="random mixed network, 100 free nodes"),
                          include_measurements=False)
    doc["description"] = "random_network(100, n_anchors=8, degree=16, seed=5); measurements simulated from seed 11."
    return doc


def chen2022_fig2() -> dict:
    pos = {1: [0.1, 0.1, -0.1], 2: [0.2, 4.8, 0.6], 3: [-0.5, 1.0, -2.3], 4: [1.2, 3.0, -2.8],
           5: [-2.2, 4.0, 1.0], 6: [-1.1, 2.4, 0.5]}
    initial = {3: [3.2, 3.3, -4.5], 4: [1.4, -1.5, -2.1], 5: [-1.8, 0.3, 7.9], 6: [-1.1, -3.2, 3.9]}
    frames = random_rotations(6, np.random.default_rng(2022))
    nodes = []
    for k in range(1, 7):
        nd = {"id": k, "position": pos[k], "anchor": k <= 2, "sensor": None if k <= 2 else "angle"}
        if k == 6:
            nd["knows_z"] = True
        nd["frame"] = frames[k - 1].tolist()
        if k in initial:
            nd["initial"] = initial[k]
        nodes.append(nd)
    return {"format": "optloc-problem", "version": 1, "name": "chen2022 Fig. 2",
            "description": ("Section VI of chen2022-angle-tetrahedra: 2 anchors, 4 free nodes, tetrahedra "
                            "6134, 6345, 6234, node 6 knows the global Z axis; angles simulated."),
            "nodes": nodes, "edges": [], "tetrahedra": [[6, 1, 3, 4], [6, 3, 4, 5], [6, 2, 3, 4]],
            "noise": {}, "seed": 6}


def wu_gravity_20() -> dict:
    rng = np.random.default_rng(20)
    n_anchors, n = 3, 23
    p = rng.uniform(0, 10, (n, 3))
    edges = []
    for t in range(n_anchors, n):
        edges += [(int(j), t) for j in rng.choice(t, 2, replace=False)]
        edges += [(int(j), t) for j in rng.choice(n, 2, replace=False) if j != t]
    net = Network(p, edges, anchors=np.arange(n) < n_anchors, directed=True,
                  sensors=[None] * n_anchors + ["relative_position"] * (n - n_anchors),
                  knows_gravity=np.arange(n) >= n_anchors, frames=random_rotations(n, rng))
    doc = problem_to_dict(Problem(net, seed=21, name="wu gravity, directed, 20 free nodes"),
                          include_measurements=False)
    doc["description"] = ("Gravity-projected relative positions (wu-gravity-relative-position) on a random "
                          "2-reachable directed network; see problems/make_problems.py.")
    return doc


if __name__ == "__main__":
    for name, doc in [("fang2020_fig4", fig4()), ("fang2020_fig5", fig5()), ("random_mixed_100", random100()),
                      ("chen2022_fig2", chen2022_fig2()), ("wu_gravity_20", wu_gravity_20())]:
        (HERE / f"{name}.json").write_text(json.dumps(doc, indent=1) + "\n")
        print("wrote", name)

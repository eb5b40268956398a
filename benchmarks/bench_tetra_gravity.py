"""Construction + solve times of the tetrahedral and the gravity constraints, 1e3..1e5 free nodes.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_tetra_gravity.py [--sizes 1000 10000 100000]
        [--solve-max 30000] [--noise-compare]

Networks are geometric (k nearest neighbours in a unit-density cube, so the
factorization stays sparse):

* tetrahedral: every node knows Z and measures angles; each free node is the
  Z-aware vertex of two tetrahedra over its six nearest neighbours; the
  records are exactly the angles these tetrahedra need (12 interior angles, 3
  Z angles and 1 ray-plane angle each), built as user data would be;
* gravity: directed, nodes swept along x; each free node has two in-neighbours
  among its 12 nearest that come earlier in the sweep (so it is 2-reachable
  from the anchors at the start) and two more among its nearest (cycles).

Times: ``build`` = constraint construction from measurements, ``system`` =
ConstraintSystem + partition (sparse R and M_ff), ``solve`` = closed form
(SuperLU of M_ff, Lanczos lambda_min check).  ``err`` is the largest
position error without noise, relative to the network extent.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial import cKDTree

from optloc.constraints.gravity import gravity_constraints
from optloc.constraints.tetrahedral import tetrahedral_constraints
from optloc.exceptions import NotLocalizableError
from optloc.measurements import Measurements, MeasurementTable, simulate
from optloc.network import Network
from optloc.solvers.closed_form import solve_closed_form
from optloc.system import ConstraintSystem


def tetra_problem(n_free: int, seed: int = 0) -> tuple[Network, Measurements]:
    rng = np.random.default_rng(seed)
    n_anchors = 8
    n = n_free + n_anchors
    side = n ** (1 / 3)
    p = rng.uniform(0, side, (n, 3))
    _, nb = cKDTree(p).query(p, 7)
    free = np.arange(n_anchors, n)
    tets = np.concatenate([np.column_stack([free, nb[free, 1:4]]), np.column_stack([free, nb[free, 4:7]])])
    net = Network(p, [], anchors=np.arange(n) < n_anchors, sensors="angle", knows_z=True, tetrahedra=tets,
                  seed=rng)
    return net, Measurements(net, _tetra_tables(net))  # a near-coplanar tetrahedron is skipped in run()


def _tetra_tables(net: Network) -> dict:
    p, tet = net.positions, net.tetrahedra
    at, pairs = [], []
    for v in range(4):  # interior angles at every vertex, between the other three
        rest = np.delete(tet, v, axis=1)
        for a, b in ((0, 1), (0, 2), (1, 2)):
            at.append(tet[:, v])
            pairs.append(np.sort(rest[:, [a, b]], axis=1))
    key = np.unique(np.column_stack([np.concatenate(at), np.concatenate(pairs)]), axis=0)
    e1, e2 = p[key[:, 1]] - p[key[:, 0]], p[key[:, 2]] - p[key[:, 0]]
    cos = np.einsum("ij,ij->i", e1, e2) / np.linalg.norm(e1, axis=1) / np.linalg.norm(e2, axis=1)
    tables = {"angle": MeasurementTable("angle", key[:, 0], key[:, 1:], np.arccos(np.clip(cos, -1, 1)),
                                        np.zeros(len(key)))}
    zk = np.unique(np.column_stack([np.repeat(tet[:, 0], 3), tet[:, 1:].ravel()]), axis=0)
    e = p[zk[:, 1]] - p[zk[:, 0]]
    tables["z_angle"] = MeasurementTable("z_angle", zk[:, 0], zk[:, 1],
                                         np.arccos(e[:, 2] / np.linalg.norm(e, axis=1)), np.zeros(len(zk)))
    b = p[tet[:, 1:]] - p[tet[:, :1]]
    b /= np.linalg.norm(b, axis=2, keepdims=True)
    nrm = np.cross(b[:, 0], b[:, 1])
    cos = np.einsum("ij,ij->i", b[:, 2], nrm) / np.linalg.norm(nrm, axis=1)
    tables["ray_plane_angle"] = MeasurementTable("ray_plane_angle", tet[:, 0], tet[:, [3, 1, 2]],
                                                 np.arccos(np.clip(cos, -1, 1)), np.zeros(len(tet)))
    return tables


def gravity_problem(n_free: int, seed: int = 0, k: int = 12) -> Network:
    rng = np.random.default_rng(seed)
    n_anchors = 8
    n = n_free + n_anchors
    side = n ** (1 / 3)
    p = rng.uniform(0, side, (n, 3))
    p[:n_anchors, 0] = rng.uniform(0, 1, n_anchors)  # anchors at the start of the sweep
    p = p[np.argsort(p[:, 0], kind="stable")]
    anchors = np.zeros(n, bool)
    anchors[np.argsort(p[:, 0])[:n_anchors]] = True
    _, nb = cKDTree(p).query(p, k + 1)
    nb = nb[:, 1:]
    earlier = np.where(nb < np.arange(n)[:, None], nb, n)  # sweep order = index order
    first2 = np.sort(earlier, axis=1)[:, :2]
    edges = []
    for t in np.flatnonzero(~anchors):
        src = first2[t][first2[t] < n]
        if src.size < 2:  # too few earlier among the nearest: the two nearest earlier nodes
            src = np.argsort(np.linalg.norm(p[:t] - p[t], axis=1))[:2]
        others = rng.choice(np.setdiff1d(nb[t], src), 2, replace=False)
        edges += [(int(j), int(t)) for j in np.concatenate([src, others])]
    return Network(p, edges, anchors=anchors, sensors=np.where(anchors, None, "relative_position").tolist(),
                   knows_gravity=~anchors, directed=True, seed=rng)


def run(kind: str, n_free: int, solve: bool = True) -> dict:
    t0 = time.perf_counter()
    if kind == "tetrahedral":
        net, meas = tetra_problem(n_free)
    else:
        net = gravity_problem(n_free)
        meas = simulate(net, seed=0)
    t1 = time.perf_counter()
    if kind == "tetrahedral":
        batches = [tetrahedral_constraints(meas, degenerate="skip")]
    else:
        batches = gravity_constraints(meas)
    t2 = time.perf_counter()
    system = ConstraintSystem(batches, net.n)
    system.partition(net.anchors)
    t3 = time.perf_counter()
    if not solve:
        return {"kind": kind, "n_free": n_free, "build": t2 - t1, "system": t3 - t2, "solve": float("nan"),
                "rows": system.n_rows, "err": float("nan"), "fill": "-"}
    sol = solve_closed_form(system.anchored(net.anchors, net.positions))
    t4 = time.perf_counter()
    err = float(np.abs(sol.positions - net.positions).max() / np.ptp(net.positions))
    return {"kind": kind, "n_free": n_free, "setup": t1 - t0, "build": t2 - t1, "system": t3 - t2,
            "solve": t4 - t3, "rows": system.n_rows, "err": err, "fill": sol.info.get("fill_nnz")}


def noise_compare(sizes=(200, 2000), seeds: int = 5) -> None:
    """RMSE of the gravity weights 'nullspace' vs 'paper' under noise (0.01 per component, 1e-3 rad)."""
    print("\n| free nodes | weights | RMSE / extent, median of seeds | seeds refused as singular |")
    print("| --- | --- | --- | --- |")
    for n_free in sizes:
        for mode in ("nullspace", "paper"):
            errs, refused = [], 0
            for seed in range(seeds):
                net = gravity_problem(n_free, seed=seed)
                meas = simulate(net, {"relative_position": 0.01, "gravity": 1e-3}, seed=seed)
                try:
                    sol = solve_closed_form(ConstraintSystem(gravity_constraints(meas, weights=mode), net.n).anchored(net.anchors, net.positions))
                except NotLocalizableError:  # lambda_min(M_ff) below 1e-10 ||M_ff||: numerically singular
                    refused += 1
                    continue
                d = (sol.positions - net.positions)[net.free]
                errs.append(np.sqrt(np.mean(d**2)) / np.ptp(net.positions))
            med = f"{np.median(errs):.2e}" if errs else "-"
            print(f"| {n_free} | {mode} | {med} | {refused} of {seeds} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--kinds", nargs="+", default=["tetrahedral", "gravity"])
    ap.add_argument("--noise-compare", action="store_true")
    ap.add_argument("--solve-max", type=int, default=30000,
                    help="skip the closed-form solve above this many free nodes (SuperLU fill of the 3n_f x 3n_f "
                         "M_ff grows like n^(4/3) in 3-D: ~2e7 nonzeros at 1e4)")
    args = ap.parse_args()
    print("| kind | free nodes | rows of R | build (s) | system (s) | solve (s) | LU fill nnz | max error / extent |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for n in args.sizes:
        for kind in args.kinds:
            r = run(kind, n, solve=n <= args.solve_max)
            print(f"| {kind} | {n} | {r['rows']} | {r['build']:.2f} | {r['system']:.2f} | {r['solve']:.2f} | "
                  f"{r['fill']} | {r['err']:.1e} |", flush=True)
    if args.noise_compare:
        noise_compare()


if __name__ == "__main__":
    main()

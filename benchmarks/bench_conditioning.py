"""Conditioning of the displacement systems and the weighted linear estimate (issue 12, items 2 and 3).

Part 1: ``kappa`` (largest over smallest *nonzero* eigenvalue, dense
``eigvalsh``; eigenvalues below 1e-11 of the largest are the exact null
space of the unlocalizable nodes) of ``K_ff`` (unweighted, scalar) and of
``M_ff`` after the noise-propagated whitening
(:func:`optloc.constraints.weighting.propagated_weights` at the truth,
realistic sigmas), on the graph of issue 12:
``random_network(300, n_anchors=8, degree=14, sensors=KIND, seed=3,
localizable=False)``.  Also where the softest modes live (participation
number and the nodes they move most).

Part 2: linear-estimate RMSE, unweighted closed form vs
:func:`optloc.solvers.weighted.solve_weighted` (two re-weighting rounds),
realistic noise (relative_position 0.05 per component, distance 0.05,
bearing and angle 0.01 rad, ratio 0.005), each kind alone and mixed, N =
200 and 1000 (``random_network(N, degree=12, seed=s)``, densified until
localizable), ``partial=True`` (RMSE over the located nodes), mean over
``--draws`` noise draws.

Run: ``python benchmarks/bench_conditioning.py [--part 1|2|3|all] [--draws D] [--sizes 200 1000]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import optloc
from optloc.constraints.weighting import propagated_weights
from optloc.solvers.weighted import solve_weighted

KINDS = ("relative_position", "distance", "bearing", "angle", "ratio", "mixed")
NOISE = {"relative_position": 0.05, "distance": 0.05, "bearing": 0.01, "angle": 0.01, "ratio": 0.005}


def kappa(a) -> tuple[float, int, np.ndarray, np.ndarray]:
    dense = a.toarray()
    w, v = np.linalg.eigh(0.5 * (dense + dense.T))
    nz = w > 1e-11 * w[-1]
    return float(w[-1] / w[nz][0]), int((~nz).sum()), w[nz], v[:, nz]


def part1() -> None:
    print("| kind | null dim | kappa(K_ff) unweighted | kappa(M_ff) weighted (full) | kappa(M_ff) weighted (kron) "
          "| softest mode: participation, top nodes |")
    print("|---|---|---|---|---|---|")
    for kind in KINDS:
        net = optloc.random_network(300, n_anchors=8, degree=14, sensors=kind, seed=3, localizable=False)
        exact = optloc.simulate(net, seed=0)
        system = optloc.ConstraintSystem(optloc.displacement_constraints(exact).batches, net.n)
        k0, null, _, vec = kappa(system.partition(net.anchors).K_ff)
        x = vec[:, 0] ** 2
        part = 1.0 / np.sum(x**2)
        free = np.flatnonzero(~np.isin(np.arange(net.n), net.anchors))
        top = free[np.argsort(-x)[:3]].tolist()
        # the weights of the noisy records (their sigmas) at the truth, on the noise-free constraints
        sys_w = optloc.ConstraintSystem(optloc.displacement_constraints(exact).batches, net.n)
        meas_sig = exact.with_values([], [])
        for k, t in meas_sig.tables.items():
            t.sigma = np.full(len(t), NOISE.get(k, 0.0))
        kf = kappa(propagated_weights(sys_w, meas_sig, net.positions).system.partition(net.anchors).M_ff)[0]
        kk = kappa(propagated_weights(sys_w, meas_sig, net.positions, structure="kron").system
                   .partition(net.anchors).K_ff)[0]
        print(f"| {kind} | {null} | {k0:.3g} | {kf:.3g} | {kk:.3g} | {part:.0f}, {top} |", flush=True)


def part2(sizes, draws: int) -> None:
    print("| N | kind | located | RMSE unweighted | RMSE weighted | ratio | weighting s | total s |")
    print("|---|---|---|---|---|---|---|---|")
    for n in sizes:
        for kind in KINDS:
            r0, r1, tw, tt, loc = [], [], [], [], []
            for d in range(draws):
                net = optloc.random_network(n, degree=12, sensors=kind, seed=100 + d)
                meas = optloc.simulate(net, NOISE, seed=200 + d)
                system = optloc.ConstraintSystem(optloc.displacement_constraints(meas).batches, net.n)
                anchored = system.anchored(net.anchors, net.positions[net.anchors])
                s0 = optloc.solve_closed_form(anchored, partial=True)
                t = time.perf_counter()
                s1 = solve_weighted(anchored, meas, partial=True)
                tt.append(time.perf_counter() - t)
                tw.append(s1.info["weighting_seconds"])
                r0.append(s0.rmse(net.positions))
                r1.append(s1.rmse(net.positions))
                loc.append(np.isfinite(s1.positions[s1.free]).all(axis=1).mean())
            a, b = float(np.mean(r0)), float(np.mean(r1))
            print(f"| {n} | {kind} | {100 * np.mean(loc):.0f} % | {a:.4g} | {b:.4g} | {b / a:.3f} | "
                  f"{np.mean(tw):.2f} | {np.mean(tt):.2f} |", flush=True)


def part3() -> None:
    """kappa of the stitching least squares (optloc.accuracy.stitch) on the graph of part 1."""
    from optloc.accuracy import stitch

    print("| kind | patches | free nodes in a patch | kappa(stitching normal matrix) |")
    print("|---|---|---|---|")
    for kind in ("distance", "ratio"):
        net = optloc.random_network(300, n_anchors=8, degree=14, sensors=kind, seed=3, localizable=False)
        patches = stitch.range_patches(optloc.simulate(net, seed=0))
        an = net.anchor_indices
        ls = stitch._Stitch(patches, np.ones(len(patches), bool), net.n, an, net.positions[an])
        k = kappa((ls.au.T @ ls.au).tocsr())[0]
        print(f"| {kind} | {len(patches)} | {ls.unk.size} of {net.free.size} | {k:.3g} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", default="all", choices=("1", "2", "3", "all"))
    ap.add_argument("--draws", type=int, default=3)
    ap.add_argument("--sizes", type=int, nargs="+", default=[200, 1000])
    args = ap.parse_args()
    if args.part in ("1", "all"):
        part1()
    if args.part in ("2", "all"):
        part2(args.sizes, args.draws)
    if args.part in ("3", "all"):
        part3()


if __name__ == "__main__":
    main()

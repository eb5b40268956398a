"""Maximum-likelihood refinement against the linear estimate and the Cramér-Rao bound (issue 12, items 4-5).

    python benchmarks/bench_refine.py --sizes 200 1000 --seeds 3 4 5
    python benchmarks/bench_refine.py --sizes 200 --noise-factor 0.1
    python benchmarks/bench_refine.py --engines --sizes 200 1000

Networks: ``random_network(N, n_anchors=8, degree=12, localizable=False)``
(cube of side 100, the plain geometric graph of mean degree about 12, so
the linear constraints may leave nodes unlocated), each kind alone and
mixed, realistic noise (below).  Per row: the closed form's estimate
(``build_system`` + ``solve_closed_form(partial=True)``), its RMSE over the
nodes it locates, :func:`optloc.accuracy.refine.refine` from it (default
options: Huber loss, LM engine), the refined RMSE over all free nodes it
locates, the CRB RMSE at the truth over the determined nodes, their ratio,
and times.  ``--engines`` instead times the two engines from the same start
(the truth perturbed by N(0, 0.5^2) per coordinate, quadratic loss).
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import scipy

import optloc
from optloc.accuracy import crb
from optloc.accuracy.refine import refine, refinement_start
from optloc.generators import random_network
from optloc.measurements import simulate

NOISE = {"relative_position": 0.05, "distance": 0.05, "bearing": 0.01, "angle": 0.01, "ratio": 0.005}
KINDS = ("relative_position", "distance", "bearing", "angle", "ratio", "mixed")


def run(n: int, kind: str, seed: int, factor: float = 1.0) -> dict:
    net = random_network(n, n_anchors=8, degree=12, sensors=kind, seed=seed, localizable=False)
    noise = {k: v * factor for k, v in NOISE.items()}
    t0 = time.perf_counter()
    asm = optloc.build_system(optloc.Problem(net, noise=noise, seed=seed + 1))
    lin = optloc.solve_closed_form(asm.anchored, partial=True)
    t_lin = time.perf_counter() - t0
    t0 = time.perf_counter()
    with np.errstate(invalid="ignore", divide="ignore"):
        start, name = refinement_start(asm.measurements, lin.positions)
    t_start = time.perf_counter() - t0
    t0 = time.perf_counter()
    with np.errstate(invalid="ignore", divide="ignore"):
        sol = refine(asm.measurements, start)
    t_ref = time.perf_counter() - t0
    truth = refine(asm.measurements, net.positions, frames=net.frames, loss="linear", compute_std=False,
                   locate_undetermined=False)
    bound = crb(asm.measurements)
    located = np.isfinite(lin.positions[net.free]).all(axis=1)
    err = sol.errors(net.positions)
    st_err = np.linalg.norm(start[net.free] - net.positions[net.free], axis=1)
    return {"N": n, "kind": kind, "seed": seed, "degree": 2 * len(net.edges) / net.n,
            "records": asm.measurements.n_records, "lin_located": int(located.sum()),
            "lin_rmse": lin.rmse(net.positions) or float("nan"), "start": name,
            "start_located": int(np.isfinite(st_err).sum()), "start_rmse": float(np.sqrt(np.nanmean(st_err**2))),
            "ref_located": int(np.isfinite(err).sum()), "ref_rmse": sol.rmse(net.positions) or float("nan"),
            "ml_truth": truth.rmse(net.positions), "crb": bound.rmse_determined,
            "determined": int(bound.determined.sum()), "t_lin": t_lin, "t_start": t_start, "t_ref": t_ref,
            "status": sol.status, "iterations": sol.iterations, "init": len(sol.info["initialized"]),
            "outliers": len(sol.info["outliers"]), "p_chi2": sol.info["chi2"]["p_value"],
            "far": int((err > 1.0).sum())}


def engines(n: int, seed: int) -> list:
    net = random_network(n, n_anchors=8, degree=12, sensors="mixed", seed=seed, localizable=False)
    meas = simulate(net, NOISE, seed=seed + 1)
    start = net.positions + 0.5 * np.random.default_rng(seed).standard_normal(net.positions.shape)
    start[net.anchors] = net.positions[net.anchors]
    rows = []
    for engine in ("lm", "scipy"):
        t0 = time.perf_counter()
        sol = refine(meas, start, loss="linear", engine=engine, compute_std=False, max_iterations=200)
        rows.append({"N": n, "engine": engine, "time": time.perf_counter() - t0, "fit": sol.info["timings"]["fit"],
                     "iterations": sol.iterations, "rmse": sol.rmse(net.positions), "cost": sol.info["cost"],
                     "status": sol.status})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[200, 1000])
    ap.add_argument("--kinds", nargs="+", default=list(KINDS))
    ap.add_argument("--seed", type=int, default=3, help="network seed of --engines")
    ap.add_argument("--seeds", type=int, nargs="+", default=[3], help="network seeds (noise seed + 1)")
    ap.add_argument("--noise-factor", type=float, default=1.0, help="multiplies every realistic sigma")
    ap.add_argument("--engines", action="store_true", help="time the lm and scipy engines instead")
    args = ap.parse_args()
    print(f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
          f"{platform.machine()}, {platform.processor() or 'cpu'}")
    if args.engines:
        print("| N | engine | total s | fit s | iterations | RMSE | cost | status |")
        print("|---|---|---|---|---|---|---|---|")
        for n in args.sizes:
            for r in engines(n, args.seed):
                print(f"| {r['N']} | {r['engine']} | {r['time']:.2f} | {r['fit']:.2f} | {r['iterations']} | "
                      f"{r['rmse']:.4f} | {r['cost']:.1f} | {r['status']} |", flush=True)
        return
    print(f"noise = realistic x {args.noise_factor}")
    print("| N | kind | seed | records | linear located | linear RMSE | start | start located | start RMSE "
          "| refined located | refined RMSE | ML from truth | CRB RMSE | ratio | nodes off > 1 | linear s | start s "
          "| refine s | status (iter) | outliers | chi2 p |")
    print("|" + "---|" * 21)
    for n in args.sizes:
        for kind in args.kinds:
            for seed in args.seeds:
                r = run(n, kind, seed, args.noise_factor)
                ratio = r["ref_rmse"] / max(r["ml_truth"], r["crb"])
                print(f"| {r['N']} | {r['kind']} | {r['seed']} | {r['records']} | {r['lin_located']} | "
                      f"{r['lin_rmse']:.3g} | {r['start']} | {r['start_located']} | {r['start_rmse']:.3g} | "
                      f"{r['ref_located']} | {r['ref_rmse']:.3g} | {r['ml_truth']:.3g} | {r['crb']:.3g} | "
                      f"{ratio:.3f} | {r['far']} | {r['t_lin']:.1f} | {r['t_start']:.1f} | {r['t_ref']:.1f} | "
                      f"{r['status']} ({r['iterations']}) | {r['outliers']} | {r['p_chi2']:.2g} |", flush=True)


if __name__ == "__main__":
    main()

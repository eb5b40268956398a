"""Build constraints + closed-form solve on random geometric mixed networks.

    python benchmarks/bench_closed_form.py --sizes 1000 10000 100000

Prints one row per size: time to generate the network, simulate measurements,
build constraints, assemble the system and solve, peak memory (ru_maxrss of
the process so far, and tracemalloc peak of the stage), and the RMSE.
"""

from __future__ import annotations

import argparse
import platform
import resource
import time

import numpy as np
import scipy

import optloc
from optloc import ConstraintSystem, NotLocalizableError, displacement_constraints, random_network, simulate
from optloc.solvers import solve_closed_form


def run(n_free: int, degree: float, min_degree: int, seed: int) -> dict:
    t = {}
    t0 = time.perf_counter()
    net = random_network(n_free, n_anchors=8, degree=degree, min_degree=min_degree, seed=seed, localizable=False)
    t["network"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    meas = simulate(net, seed=seed + 1)
    t["simulate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = displacement_constraints(meas)
    t["constraints"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    system = ConstraintSystem(res.batches, net.n)
    _ = system.partition(net.anchors)
    t["assemble"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    try:
        sol = solve_closed_form(system.anchored(net.anchors, net.positions[net.anchors]), partial=True)
        rmse = sol.rmse(net.positions)
        verdict = f"{len(sol.unlocalizable)} unlocalizable, rest solved" if sol.unlocalizable else "localizable"
        cond = sol.info.get("cond_estimate")
    except NotLocalizableError as exc:
        rmse, verdict, cond = None, f"{len(exc.nodes)} unlocalizable (verdict)", None
    t["solve"] = time.perf_counter() - t0
    return dict(n_free=n_free, edges=len(net.edges), constraints=system.n_constraints, times=t,
                total=sum(t.values()) - t["network"], rss_gib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
                rmse=rmse, verdict=verdict, cond=cond)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--degree", type=float, default=10.0)
    ap.add_argument("--min-degree", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print(f"optloc {optloc.__version__}, numpy {np.__version__}, scipy {scipy.__version__}, "
          f"python {platform.python_version()}, {platform.machine()}")
    print(f"mean degree target {args.degree}, min degree {args.min_degree}")
    print("| n_free | edges | constraints | simulate s | build s | assemble s | solve s | total s (excl. generation) | peak RSS GiB | RMSE | verdict |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for n in args.sizes:
        r = run(n, args.degree, args.min_degree, args.seed)
        t = r["times"]
        rm = f"{r['rmse']:.2e}" if r["rmse"] is not None else "-"
        print(f"| {n} | {r['edges']} | {r['constraints']} | {t['simulate']:.2f} | {t['constraints']:.2f} | "
              f"{t['assemble']:.2f} | {t['solve']:.2f} | {r['total']:.2f} | {r['rss_gib']:.2f} | {rm} | {r['verdict']} |",
              flush=True)


if __name__ == "__main__":
    main()

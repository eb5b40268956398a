"""Localizability check on random geometric mixed networks (issue 4).

    python benchmarks/bench_check.py --sizes 1000 10000 100000

Per size: build the constraints (not part of the check), then time the
verdict (`rf_nullspace`: structural split, pinned factorizations, Schur
complement), the per-node freedom and the partial solve, and report the
nullity, the unlocalizable nodes, the pins, the factorization rounds, the
smallest eigenvalue and peak memory.  `--compare-dense N` also runs the
dense eigendecomposition up to N unknowns and checks that the verdicts agree.
No dense n x n matrix is formed on the sparse path.
"""

from __future__ import annotations

import argparse
import platform
import resource
import time

import numpy as np
import scipy

from optloc import ConstraintSystem, displacement_constraints, random_network, simulate
from optloc.linalg import rf_nullspace
from optloc.solvers import localize_partial


def run(n_free: int, degree: float, min_degree: int, seed: int, compare_dense: int) -> dict:
    net = random_network(n_free, n_anchors=8, degree=degree, min_degree=min_degree, seed=seed, localizable=False)
    t0 = time.perf_counter()
    system = ConstraintSystem(displacement_constraints(simulate(net, seed=seed + 1)).batches, net.n)
    system.partition(net.anchors)
    build = time.perf_counter() - t0
    t0 = time.perf_counter()
    ns = rf_nullspace(system.anchored(net.anchors), dense_limit=0)
    verdict = time.perf_counter() - t0
    t0 = time.perf_counter()
    freedom = ns.freedom()
    t_free = time.perf_counter() - t0
    t0 = time.perf_counter()
    sol = localize_partial(system.anchored(net.anchors, net.positions[net.anchors]), nullspace=ns)
    t_solve = time.perf_counter() - t0
    err = sol.errors(net.positions)
    agree = None
    if compare_dense and n_free <= compare_dense:
        dense = rf_nullspace(system.anchored(net.anchors), dense_limit=10**9)
        agree = bool((dense.freedom() == freedom).all() and dense.nullity == ns.nullity)
    return dict(n_free=n_free, edges=len(net.edges), constraints=system.n_constraints, build=build,
                verdict=verdict, freedom=t_free, solve=t_solve, nullity=ns.nullity, rank=ns.rank,
                unloc=int((freedom > 0).sum()), dead=ns.stats.get("dead_unknowns"), pinned=ns.stats.get("pinned"),
                rounds=ns.stats.get("rounds"), lam=(ns.lambda_min or 0.0) / max(ns.norm1, 1e-300),
                max_err=float(np.nanmax(err)) if np.isfinite(err).any() else None, agree=agree,
                rss=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--degree", type=float, default=10.0)
    ap.add_argument("--min-degree", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--compare-dense", type=int, default=0)
    args = ap.parse_args()
    print(f"# {platform.processor() or platform.machine()}, Python {platform.python_version()}, "
          f"numpy {np.__version__}, scipy {scipy.__version__}")
    print("| n_free | edges | constraints | build s | verdict s | freedom s | partial solve s | rank / 3n_f | "
          "unlocalizable | dead unknowns | pins | rounds | lambda_min/norm | max error located | dense agrees | "
          "peak RSS GiB |")
    print("|" + "---|" * 16)
    for n in args.sizes:
        r = run(n, args.degree, args.min_degree, args.seed, args.compare_dense)
        err = "-" if r["max_err"] is None else f"{r['max_err']:.1e}"
        agree = "-" if r["agree"] is None else ("yes" if r["agree"] else "NO")
        print(f"| {r['n_free']} | {r['edges']} | {r['constraints']} | {r['build']:.2f} | {r['verdict']:.2f} | "
              f"{r['freedom']:.2f} | {r['solve']:.2f} | {r['rank']} / {3 * n} | {r['unloc']} | {r['dead']} | "
              f"{r['pinned']} | {r['rounds']} | {r['lam']:.1e} | {err} | {agree} | {r['rss']:.2f} |", flush=True)


if __name__ == "__main__":
    main()

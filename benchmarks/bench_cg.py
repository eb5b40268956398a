"""Neighbour-only CG (block Jacobi / none) against Chebyshev: steps, rounds, reductions, seconds (issue 16, item 1).

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_cg.py --sizes 900 3000 --tolerance 1e-10

Networks: ``random_network(N, n_anchors=8, degree=12, sensors="relative_position", seed=1)`` (densified
until localizable), noise-free; every method to ``tolerance`` on the shared error bound; "max |p - p_cf|"
against the closed form; kappa of K_ff and of its block-Jacobi scaling by dense eigenvalues (N <= 3000).
"""

from __future__ import annotations

import argparse
import platform
import time
import warnings

import networkx as nx
import numpy as np
import scipy

import optloc
from optloc.distributed import solve_chebyshev
from optloc.distributed.base import NeighbourStructure
from optloc.distributed.cg import solve_cg


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[900, 3000])
    ap.add_argument("--tolerance", type=float, default=1e-10)
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    print(f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
          f"{platform.machine()}")
    print("| N | diameter | kappa(K_ff) | kappa block Jacobi | method | steps | rounds | reductions | rounds per "
          "reduction | s | max abs(p - p_cf) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for n in args.sizes:
        net = optloc.random_network(n, n_anchors=8, degree=12, sensors="relative_position", seed=1)
        anchored = optloc.build_system(optloc.Problem(net)).anchored
        ref = optloc.solve_closed_form(anchored)
        k = anchored.partition.K_ff.toarray()
        d = np.sqrt(np.diag(k))
        ev, evj = np.linalg.eigvalsh(k), np.linalg.eigvalsh(k / d[:, None] / d[None, :])
        diameter = nx.diameter(nx.Graph(net.edges.tolist()))
        per = NeighbourStructure(anchored).reduction_cost().rounds
        runs = {"cg, block Jacobi": (solve_cg, {}), "cg, none": (solve_cg, {"preconditioner": "none"}),
                "chebyshev": (solve_chebyshev, {})}
        for name, (run, kw) in runs.items():
            t0 = time.perf_counter()
            sol = run(anchored, tolerance=args.tolerance, **kw)
            t = time.perf_counter() - t0
            err = float(np.abs(sol.positions[ref.free] - ref.positions[ref.free]).max())
            print(f"| {n} | {diameter} | {ev[-1] / ev[0]:.3g} | {evj[-1] / evj[0]:.3g} | {name} | {sol.iterations} | "
                  f"{sol.info['rounds']} | {sol.info.get('reductions', 0)} | {per} | {t:.2f} | {err:.1e} |",
                  flush=True)


if __name__ == "__main__":
    main()

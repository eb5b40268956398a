"""Every neighbour-only method to 1e-6 beside the graph diameter (issue 16 benchmark table).

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_neighbour.py --sizes 1000 10000 --kinds relative_position mixed

Networks: ``random_network(N, n_anchors=8, degree=12, sensors=kind, seed=1)`` (densified until localizable),
noise-free.  Every method stops at ``tolerance`` (default 1e-6) on the shared error bound
(``||M_ff x + M_fa p_a|| / (lambda_lower extent)``, an upper bound on the error relative to the anchors'
extent); "err" is the actual max ``|p - p_cf|`` over the free nodes divided by the extent.  Rounds are
counted by ``NeighbourStructure``: a product is one round (two with relays), a reduction ``2 depth`` of a
BFS tree rooted near the centre.  "rounds (red. = D)" recounts every reduction as one diameter, the
issue's convention.  Goal column: that count over ``D ln(10^6)``.  One-level methods stop at ``--cap``
steps (status ``max_iterations``).  The diameter is exact (all BFS floods) up to 2*10^4 nodes, else the
double-sweep lower bound (marked ``>=``).
"""

from __future__ import annotations

import argparse
import platform
import time
import warnings

import numpy as np
import scipy
import scipy.sparse.csgraph as csgraph

import optloc
from optloc.distributed import solve_chebyshev
from optloc.distributed.admm import solve_admm
from optloc.distributed.base import NeighbourStructure
from optloc.distributed.cg import solve_cg
from optloc.distributed.engine import solve_partitioned
from optloc.distributed.laws import gradient_descent
from optloc.distributed.spectral import anchor_extent


def diameter(adj) -> tuple[int, bool]:
    n = adj.shape[0]
    if n <= 20_000:
        d = csgraph.shortest_path(adj, unweighted=True)
        return int(d[np.isfinite(d)].max()), True
    d0 = csgraph.shortest_path(adj, unweighted=True, indices=0)
    u = int(np.argmax(np.where(np.isfinite(d0), d0, -1)))
    du = csgraph.shortest_path(adj, unweighted=True, indices=u)
    return int(du[np.isfinite(du)].max()), False


METHODS = {
    "cg, two-level": lambda a, tol, cap: solve_cg(a, preconditioner="two_level", tolerance=tol),
    "cg, two-level, threshold 0.2": lambda a, tol, cap: solve_cg(a, preconditioner="two_level", tolerance=tol,
                                                                 threshold=0.2),
    "cg, two-level, parts 200, threshold 0.05": lambda a, tol, cap: solve_cg(a, preconditioner="two_level",
                                                                             tolerance=tol, part_size=200,
                                                                             threshold=0.05),
    "engine cg, 2 partitions": lambda a, tol, cap: solve_partitioned(a, method="cg", n_parts=2, tolerance=tol),
    "cg, block Jacobi": lambda a, tol, cap: solve_cg(a, tolerance=tol, max_iterations=cap),
    "chebyshev, block Jacobi": lambda a, tol, cap: solve_chebyshev(a, preconditioner="block_jacobi", tolerance=tol,
                                                                   max_iterations=cap),
    "chebyshev": lambda a, tol, cap: solve_chebyshev(a, tolerance=tol, max_iterations=cap),
    "gradient, block Jacobi": lambda a, tol, cap: gradient_descent(a, preconditioner="block_jacobi", tolerance=tol,
                                                                   max_iterations=cap),
    "admm, scaled, alpha 1.8": lambda a, tol, cap: solve_admm(a, penalty="scaled", relaxation=1.8, tolerance=tol,
                                                              max_iterations=cap),
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000])
    ap.add_argument("--kinds", nargs="+", default=["relative_position", "mixed"])
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS), metavar="METHOD")
    ap.add_argument("--tolerance", type=float, default=1e-6)
    ap.add_argument("--cap", type=int, default=20_000)
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    print(f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
          f"{platform.machine()}", flush=True)
    print("| N | kind | D | method | status | steps | rounds | reductions | rounds per reduction | rounds (red. = D) "
          "| / (D ln 1e6) | coarse dim | s | err / extent |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for n in args.sizes:
        for kind in args.kinds:
            net = optloc.random_network(n, n_anchors=8, degree=12, sensors=kind, seed=1)
            anchored = optloc.build_system(optloc.Problem(net)).anchored
            ref = optloc.solve_closed_form(anchored)
            s = NeighbourStructure(anchored)
            d, exact = diameter(s.adjacency)
            per = s.reduction_cost().rounds
            extent = anchor_extent(anchored)
            free = anchored.free
            for name in args.methods:
                t0 = time.perf_counter()
                sol = METHODS[name](anchored, args.tolerance, args.cap)
                t = time.perf_counter() - t0
                red = int(sol.info.get("reductions", 0))
                as_d = sol.info["rounds"] - red * per + red * d
                err = float(np.abs(sol.positions[free] - ref.positions[free]).max()) / extent
                print(f"| {n} | {kind} | {'' if exact else '>='}{d} | {name} | {sol.status} | {sol.iterations} | "
                      f"{sol.info['rounds']} | {red} | {per} | {as_d} | {as_d / (d * np.log(1e6)):.2f} | "
                      f"{sol.info.get('coarse_dim', '')} | {t:.1f} | {err:.1e} |", flush=True)


if __name__ == "__main__":
    main()

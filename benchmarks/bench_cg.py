"""Neighbour-only CG, Chebyshev and the gradient law, block Jacobi / none: steps, rounds, seconds (issue 16, item 1).

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_cg.py --sizes 900 3000 --tolerance 1e-10

Networks: ``random_network(N, n_anchors=8, degree=12, sensors="relative_position", seed=1)`` (densified
until localizable), noise-free; every method from zeros to ``tolerance`` on the shared error bound;
"max |p - p_cf|" against the closed form; kappa of K_ff and of its block-Jacobi scaling
``S = D^{-1/2} K_ff D^{-1/2}`` by dense eigenvalues (N <= 3000); ``--gravity 0.5``: the five sensor kinds
with half the nodes gravity-aware (3 x 3 block rows), kappa of M_ff and of S.  The gradient law runs at most
``--gradient-cap`` steps ("cap" when it did not reach the tolerance).

"chebyshev" restarts its recurrence every cycle (its unpreconditioned default), "restart=update" only
when the cycle check lowers the interval's lower end (the default with block Jacobi).

"ideal": the steps the method's own rate needs, for the kappa of the operator it iterates on (K_ff, or S
with block Jacobi), to cut the initial error bound ``b0`` (at zeros) to ``tolerance``, i.e. by
``eps = tolerance / b0``: ``ceil(ln(2 / eps) / ln((sqrt(k) + 1) / (sqrt(k) - 1)))`` for Chebyshev and CG,
``ceil(ln(1 / eps) / ln((k + 1) / (k - 1)))`` for the best fixed gradient step.  "ratio" = steps / ideal.
"""

from __future__ import annotations

import argparse
import math
import platform
import time
import warnings

import networkx as nx
import numpy as np
import scipy

import optloc
from optloc.distributed import gradient_descent, solve_chebyshev
from optloc.distributed._schedules import LocalGradient
from optloc.distributed.accelerated import jacobi_scaling
from optloc.distributed.base import NeighbourStructure
from optloc.distributed.cg import solve_cg
from optloc.distributed.spectral import anchor_extent, checked_bounds


def ideal_steps(kappa: float, eps: float, *, accelerated: bool) -> int:
    """Steps of the method's worst-case rate for condition number ``kappa`` to reduce an error by ``eps``."""
    if accelerated:
        s = math.sqrt(kappa)
        return math.ceil(math.log(2.0 / eps) / math.log((s + 1.0) / (s - 1.0)))
    return math.ceil(math.log(1.0 / eps) / math.log((kappa + 1.0) / (kappa - 1.0)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[900, 3000])
    ap.add_argument("--tolerance", type=float, default=1e-10)
    ap.add_argument("--gradient-cap", type=int, default=200_000)
    ap.add_argument("--methods", nargs="+", default=None, help="row names to run (default: all)")
    ap.add_argument("--gravity", type=float, default=0.0,
                    help="share of gravity-aware nodes (3 x 3 block rows; the five sensor kinds instead of "
                         "relative positions only)")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    print(f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
          f"{platform.machine()}")
    print("| N | diameter | kappa(M_ff) | kappa(S) | method | steps | ideal | ratio | rounds | reductions | "
          "rounds per reduction | s | max abs(p - p_cf) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    cap = args.gradient_cap
    for n in args.sizes:
        kinds = {"gravity": args.gravity} if args.gravity else {"sensors": "relative_position"}
        net = optloc.random_network(n, n_anchors=8, degree=12, seed=1, **kinds)
        anchored = optloc.build_system(optloc.Problem(net)).anchored
        ref = optloc.solve_closed_form(anchored)
        part = anchored.partition
        a = (part.K_ff if anchored.system.is_scalar else part.M_ff).toarray()
        ev, evj = np.linalg.eigvalsh(a), np.linalg.eigvalsh(jacobi_scaling(anchored).scaled.toarray())
        kappa, kappa_s = ev[-1] / ev[0], evj[-1] / evj[0]
        diameter = nx.diameter(nx.Graph(net.edges.tolist()))
        per = NeighbourStructure(anchored).reduction_cost().rounds
        bounds = checked_bounds(anchored)
        g0 = float(np.linalg.norm(LocalGradient(anchored)(np.zeros((anchored.n_free, 3)))))
        eps = args.tolerance / (g0 / (bounds.lower * anchor_extent(anchored)))  # error bound at zeros -> tol
        bj = {"preconditioner": "block_jacobi"}
        none = {"preconditioner": "none"}
        runs = {"cg, block Jacobi": (solve_cg, bj, True), "cg, none": (solve_cg, none, True),
                "chebyshev": (solve_chebyshev, {}, True),
                "chebyshev, none, restart=update": (solve_chebyshev, {"restart": "update"}, True),
                "chebyshev, block Jacobi": (solve_chebyshev, bj, True),
                "gradient, none": (gradient_descent, {**none, "max_iterations": cap, "bounds": bounds}, False),
                "gradient, block Jacobi": (gradient_descent, {**bj, "max_iterations": cap, "bounds": bounds}, False)}
        for name, (run, kw, accelerated) in runs.items():
            if args.methods is not None and name not in args.methods:
                continue
            t0 = time.perf_counter()
            sol = run(anchored, tolerance=args.tolerance, **kw)
            t = time.perf_counter() - t0
            err = float(np.abs(sol.positions[ref.free] - ref.positions[ref.free]).max())
            ideal = ideal_steps(kappa_s if "block Jacobi" in name else kappa, eps, accelerated=accelerated)
            steps = sol.iterations if sol.status == "optimal" else f"cap ({sol.iterations})"
            ratio = f"{sol.iterations / ideal:.2f}" if sol.status == "optimal" else f"> {sol.iterations / ideal:.2f}"
            print(f"| {n} | {diameter} | {kappa:.3g} | {kappa_s:.3g} | {name} | {steps} | {ideal} | {ratio} | "
                  f"{sol.info['rounds']} | {sol.info.get('reductions', 0)} | {per} | {t:.2f} | {err:.1e} |",
                  flush=True)
        print(f"<!-- N={n}: initial error bound {g0 / (bounds.lower * anchor_extent(anchored)):.3g}, "
              f"eps = tolerance / bound0 = {eps:.3g} -->", flush=True)


if __name__ == "__main__":
    main()

"""CVXPY formulation: formulation and solve time per solver beside the closed form.

    python benchmarks/bench_convex.py --sizes 100 1000 10000
    python benchmarks/bench_convex.py --robust

Per size: one random geometric mixed network (8 anchors, every node joined to
its 12 nearest), noise-free; free nodes the constraints cannot locate (a few
in 10^4) are made anchors first, so both methods solve one localizable problem.
"formulate" is :func:`optloc.solvers.convex.formulate` including its
localizability check (one closed-form solve); "compile" is cvxpy's
canonicalization, "solver" the back-end's own time, "err" the largest
coordinate difference from the closed form over the largest coordinate.
``--robust`` prints the RMSE table of the robust losses (the setup of
``tests/test_convex.py::test_robust_losses_resist_gross_errors``).
"""

from __future__ import annotations

import argparse
import platform
import time

import cvxpy as cp
import numpy as np

from optloc import ConstraintSystem, NotLocalizableError, displacement_constraints, random_network, simulate
from optloc.exceptions import SolverError
from optloc.generators import corrupt_constraints
from optloc.solvers import solve_closed_form
from optloc.solvers.convex import SOLVERS, formulate

NOISE = {"relative_position": 0.01, "distance": 0.01, "bearing": 1e-4, "angle": 1e-4, "ratio": 1e-4}


def localizable_network(n_free: int, min_degree: int, seed: int, tries: int = 4):
    """Network, system, closed-form reference, its time, and the number of promoted nodes.

    At 10^4 free nodes a few (3 in 10^4) are never localizable by these
    constraints; they are made anchors (at their true positions) so that the
    problem is localizable and both methods solve the same problem.
    """
    net = random_network(n_free, n_anchors=8, min_degree=min_degree, seed=seed, localizable=False)
    system = ConstraintSystem(displacement_constraints(simulate(net, seed=seed)).batches, net.n)
    anchors = net.anchors.copy()
    for _ in range(tries):
        try:
            t0 = time.perf_counter()
            ref = solve_closed_form(system.anchored(anchors, net.positions[anchors]))
            return net, system, anchors, ref, time.perf_counter() - t0, int(anchors.sum() - net.anchors.sum())
        except NotLocalizableError as exc:
            anchors[np.asarray(exc.nodes, dtype=int)] = True
    raise RuntimeError(f"still not localizable after promoting {int(anchors.sum() - net.anchors.sum())} nodes")


def run_size(n_free: int, solvers, min_degree: int, seed: int) -> None:
    net, system, anchors, ref, t_cf, promoted = localizable_network(n_free, min_degree, seed)
    scale = np.abs(ref.positions).max()
    note = f" ({promoted} unlocalizable nodes made anchors)" if promoted else ""
    print(f"| {n_free} | {system.n_constraints} | {system.n_rows} | closed form{note} | - | - | - | {t_cf:.2f} | - | - "
          "| 1.0 |", flush=True)
    for solver in solvers:
        t0 = time.perf_counter()
        f = formulate(system.anchored(anchors, net.positions[anchors]))
        t_form = time.perf_counter() - t0
        try:
            sol = f.solve(solver)
        except SolverError as exc:
            print(f"| {n_free} | | | {solver} | {t_form:.2f} | - | - | - | - | {type(exc).__name__}: "
                  f"{str(exc)[:60]} | - |", flush=True)
            continue
        err = np.abs(sol.positions - ref.positions).max() / scale
        total = t_form + sol.solve_time
        print(f"| {n_free} | | | {solver} ({sol.info['form']}) | {t_form:.2f} | {sol.info['compile_time']:.2f} | "
              f"{sol.info['solver_time']:.2f} | {total:.2f} | {sol.iterations} | {err:.1e} | {total / t_cf:.0f} |",
              flush=True)


def robust_table(seeds=(0, 1)) -> None:
    print("| seed | clean LS | corrupted LS | Huber M=0.05 | Huber M=auto (M) | L1 | L1 time s (clarabel) |")
    print("|---|---|---|---|---|---|---|")
    for seed in seeds:
        net = random_network(60, n_anchors=6, degree=14, seed=seed, localizable=False)
        clean = ConstraintSystem(displacement_constraints(simulate(net, NOISE, seed=seed)).batches, net.n)
        bad = corrupt_constraints(clean, 0.05, seed=seed)
        a, pa, truth = net.anchors, net.positions[net.anchors], net.positions
        r = [solve_closed_form(clean.anchored(a, pa)).rmse(truth), solve_closed_form(bad.anchored(a, pa)).rmse(truth),
             formulate(bad.anchored(a, pa), loss="huber", huber_threshold=0.05).solve().rmse(truth)]
        fa = formulate(bad.anchored(a, pa), loss="huber")
        l1 = formulate(bad.anchored(a, pa), loss="l1").solve()
        print(f"| {seed} | {r[0]:.4f} | {r[1]:.3f} | {r[2]:.4f} | {fa.solve().rmse(truth):.3f} ({fa.huber_threshold:.2f}) "
              f"| {l1.rmse(truth):.4f} | {l1.solve_time:.2f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 10000])
    ap.add_argument("--solvers", nargs="+", default=list(SOLVERS))
    ap.add_argument("--min-degree", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--robust", action="store_true", help="print the robust-loss RMSE table instead")
    args = ap.parse_args()
    print(f"cvxpy {cp.__version__}, numpy {np.__version__}, python {platform.python_version()}")
    if args.robust:
        robust_table()
        return
    print("| n_free | constraints | rows of R | solver (form) | formulate s | compile s | solver s | total s | "
          "iterations | err vs closed form | total / closed form |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for n in args.sizes:
        run_size(n, args.solvers, args.min_degree, args.seed)


if __name__ == "__main__":
    main()

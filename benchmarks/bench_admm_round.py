"""ADMM against Chebyshev: milliseconds per round, rounds to 1e-6 per penalty and relaxation, warm starts.

Three tables (figures and machine notes in ``benchmarks/ADMM.md``):

1. **ms per iteration** of :func:`~optloc.distributed.admm.solve_admm`
   (uniform penalty: the ``"rows"`` form, two products with ``C`` per
   iteration; ``penalty="scaled"``: the ``"nodes"`` form, one product with
   ``K_ff``) and :func:`~optloc.distributed.accelerated.solve_chebyshev` on
   ``random_network(n, n_anchors=8, degree=12, sensors=...)``, relative
   position and mixed, noise-free.  Timed between the first and the last
   callback of a fixed run (``tolerance=0``; setup excluded), best of
   ``--repeats``; ``lambda_lower=1`` skips the error bound's spectral setup
   (it only scales the bound).  An ADMM iteration is two rounds (members to
   owners and back), a Chebyshev step one product (one or two rounds).
2. **rounds to 1e-6**: the first iteration whose RMS distance to the closed
   form over the free nodes is at most ``1e-6`` of the anchors' extent
   (``info["errors"]``, run with ``tolerance=1e-6`` on the error bound, which
   bounds that distance), for ``rho`` in multiples of the default and
   ``alpha`` (relaxation) in 1.0-1.8, both penalties; Chebyshev beside.
3. **warm start**: the network measured with noise, solved, measured again
   (another noise draw: new measurements, another minimizer); the second
   solve cold, from the first solution (``initial``), and from it with
   fitted duals (``dual_start="fitted"``).

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_admm_round.py            # everything
    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_admm_round.py --only time --sizes 1000
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from optloc.distributed.accelerated import solve_chebyshev
from optloc.distributed.admm import RHO_SCALE, SCALED_RHO, solve_admm
from optloc.distributed.spectral import anchor_extent
from optloc.generators import random_network
from optloc.io import Problem
from optloc.pipeline import build_system
from optloc.solvers import solve_closed_form

SENSORS = ("relative_position", "mixed")


def network_system(n: int, sensors: str, seed: int = 1, noise: dict | None = None, noise_seed: int | None = None):
    """``(anchored, network)`` of the benchmark networks."""
    net = random_network(n, n_anchors=8, degree=12, sensors=sensors, seed=seed)
    system = build_system(Problem(net, noise=noise or {}, seed=noise_seed)).system
    return system.anchored(net.anchors, net.positions[net.anchors]), net


def ms_per_iteration(solve, anchored, iterations: int, repeats: int, **kw) -> float:
    """Best over ``repeats`` of the time between the first and last callback, per iteration."""
    best = np.inf
    for _ in range(repeats):
        stamps: list[float] = []
        solve(anchored, tolerance=0, max_iterations=iterations, check=False, lambda_lower=1.0,
              callback=lambda it, x, m, stamps=stamps: stamps.append(time.perf_counter()), **kw)
        best = min(best, (stamps[-1] - stamps[0]) / (len(stamps) - 1))
    return 1e3 * best


def table_time(sizes, repeats: int) -> None:
    print("| free nodes | sensors | constraints | nnz C_f | nnz K_ff or M_ff | ADMM uniform (rows) ms | "
          "ADMM scaled (nodes) ms | Chebyshev ms | ratio rows / Cheb | ratio nodes / Cheb |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for n in sizes:
        for sensors in SENSORS:
            anchored, _ = network_system(n, sensors)
            its = 400 if n <= 2000 else 60
            rows = ms_per_iteration(solve_admm, anchored, its, repeats)
            nodes = ms_per_iteration(solve_admm, anchored, its, repeats, penalty="scaled")
            cheb = ms_per_iteration(solve_chebyshev, anchored, 4 * its, repeats)
            part = anchored.partition
            k = part.K_ff if anchored.system.is_scalar else part.M_ff
            c = anchored.system.C.tocsc()[:, part.free]
            print(f"| {part.free.size} | {sensors} | {sum(b.m for b in anchored.system.batches)} | {c.nnz} | "
                  f"{k.nnz} | {rows:.3f} | {nodes:.3f} | {cheb:.3f} | {rows / cheb:.2f} | {nodes / cheb:.2f} |",
                  flush=True)


def rounds_to(sol, extent: float, level: float = 1e-6) -> tuple[int | None, int | None]:
    """First iteration (and its round count) with RMS error at most ``level * extent``."""
    err = np.asarray(sol.info["errors"])
    hit = np.flatnonzero(err <= level * extent)
    if not hit.size:
        return None, None
    return int(hit[0]), int(sol.info["cum_rounds"][hit[0]])


def _cell(it: int | None) -> str:
    return "-" if it is None else f"{it:,}"


def table_rounds(n: int, sensors: str, cap: int) -> None:
    anchored, _ = network_system(n, sensors)
    ref = solve_closed_form(anchored)
    extent = anchor_extent(anchored)
    kw = {"truth": ref.positions, "tolerance": 1e-6, "max_iterations": cap, "check": False}
    cheb = solve_chebyshev(anchored, **kw)
    it, rounds = rounds_to(cheb, extent)
    print(f"\n{n} free nodes, {sensors}: Chebyshev {_cell(it)} steps ({_cell(rounds)} rounds); ADMM iterations "
          f"to 1e-6 of the extent (rounds: twice that), cap {cap:,}")
    alphas = (1.0, 1.2, 1.4, 1.6, 1.8)
    print("| penalty | rho | " + " | ".join(f"alpha {a}" for a in alphas) + " |")
    print("|---|---|" + "---|" * len(alphas))
    default = solve_admm(anchored, max_iterations=1, tolerance=0, check=False).info["rho"]
    for penalty, base, name in (("uniform", default, f"x default ({RHO_SCALE} median)"),
                                ("scaled", SCALED_RHO, "x row norm")):
        for mult in (0.1, 0.3, 1.0, 3.0, 10.0):
            cells = []
            for a in alphas:
                sol = solve_admm(anchored, rho=mult * base, penalty=penalty, relaxation=a, **kw)
                cells.append(_cell(rounds_to(sol, extent)[0]))
            label = f"{mult:g} {name}" if penalty == "uniform" else f"{mult * base:g} {name}"
            print(f"| {penalty} | {label} | " + " | ".join(cells) + " |", flush=True)


def table_warm(n: int, sensors: str, sigma: float, cap: int, **admm) -> None:
    first, _ = network_system(n, sensors, noise={k: sigma for k in ("relative_position", "distance", "angle")},
                              noise_seed=0)
    second, _ = network_system(n, sensors, noise={k: sigma for k in ("relative_position", "distance", "angle")},
                               noise_seed=1)
    old = solve_admm(first, tolerance=1e-8, max_iterations=cap, check=False, **admm)
    ref = solve_closed_form(second)
    extent = anchor_extent(second)
    kw = {"truth": ref.positions, "tolerance": 1e-6, "max_iterations": cap, "check": False, **admm}
    cells = []
    for start in ({}, {"initial": old.positions}, {"initial": old.positions, "dual_start": "fitted"}):
        cells.append(_cell(rounds_to(solve_admm(second, **start, **kw), extent)[0]))
    shift = np.sqrt(np.mean(np.sum((old.positions - ref.positions)[ref.free] ** 2, axis=1))) / extent
    print(f"| {n} | {sensors} | {sigma:g} | {admm or 'default'} | {shift:.2e} | " + " | ".join(cells) + " |",
          flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000], help="free nodes of the timing table")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cap", type=int, default=60_000, help="iteration cap of the rounds tables")
    ap.add_argument("--only", choices=("time", "rounds", "warm"), nargs="+", default=("time", "rounds", "warm"))
    args = ap.parse_args()
    if "time" in args.only:
        table_time(args.sizes, args.repeats)
    if "rounds" in args.only:
        table_rounds(1000, "relative_position", args.cap)
    if "warm" in args.only:
        print("\n| free nodes | sensors | sigma | ADMM | RMS change of the minimizer / extent | cold | "
              "initial | initial + fitted duals |")
        print("|---|---|---|---|---|---|---|---|")
        for sigma in (0.01, 0.1):
            for admm in ({}, {"penalty": "scaled", "relaxation": 1.6}):
                table_warm(1000, "relative_position", sigma, args.cap, **admm)


if __name__ == "__main__":
    main()

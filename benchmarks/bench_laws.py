"""Rounds and messages of the gradient laws to reach 1e-3 and 1e-6 of the initial error.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_laws.py --sizes 1000 10000 --budget 200000

Problems: chen2022 Fig. 2 (problems/chen2022_fig2.json, the paper's initial
estimates) and random mixed networks (``random_network(n, n_anchors=8,
degree=14, min_degree=8, seed=0, localizable=False)``, initial estimate zero).  Free nodes that
no constraint couples to an anchor (a few in the random networks) are set
aside exactly as ``solve_closed_form(partial=True)`` does: their constraints
touch only each other, so dropping them leaves the rest unchanged.

Methods: the best constant step ``2 / (lambda_min + lambda_max)``; the
aperiodic law (37) on chen2022's pattern of instants ``3iT, (3i+2)T`` (on the
random networks with the ``T`` that minimizes the period's contraction);
tuned (43) and partial communication (44) on Fig. 2 (the printed link
schedule); wu's primal-dual with the max-consensus step.  A run that does not
reach a level within the budget reports the upper bound
``ln(level) / ln(rate)`` from the verified contraction rate, marked ``<=``.
Output: a markdown table on stdout.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from optloc import (
    ConstraintSystem,
    NotLocalizableError,
    Problem,
    build_system,
    load_problem,
    random_network,
    solve_closed_form,
)
from optloc.distributed import cycle_contraction, pattern_from_instants
from optloc.distributed.laws import aperiodic_sampling, gradient_descent, partial_communication
from optloc.distributed.primal_dual import primal_dual
from optloc.distributed.spectral import checked_bounds

ROOT = Path(__file__).resolve().parent.parent
LEVELS = (1e-3, 1e-6)
FIG2_INITIAL = [[3.2, 3.3, -4.5], [1.4, -1.5, -2.1], [-1.8, 0.3, 7.9], [-1.1, -3.2, 3.9]]
FIG2_LINKS = [[(3, 4), (3, 6), (5, 6), (4, 5)], [(3, 5), (4, 6)]]


def localizable_part(system: ConstraintSystem, net):
    """Set aside unlocalizable free nodes; return (system, anchors mask, number set aside).

    Components no constraint ties to an anchor are dropped exactly (as
    ``partial=True`` does).  Nodes that a numerically singular remainder
    moves (``NotLocalizableError.nodes``) are dropped with their constraints
    and the test repeated -- a benchmark-only heuristic that slightly changes
    the remaining system.
    """
    index = {lab: i for i, lab in enumerate(system.labels)}
    dead = np.zeros(system.n, bool)
    for _ in range(10):
        try:
            ref = solve_closed_form(system.anchored(net.anchors | dead, net.positions[net.anchors | dead]), partial=True)
            dead[[index[lab] for lab in ref.unlocalizable]] = True
            system = _drop(system, dead)
            break
        except NotLocalizableError as exc:
            dead[[index[lab] for lab in exc.nodes]] = True
            system = _drop(system, dead)
    return system, net.anchors | dead, int(dead.sum())  # the dead are inert: in no constraint any more


def _drop(system, dead):
    batches = [b.select(np.flatnonzero(~dead[b.nodes].any(axis=1))) for b in system.batches]
    return ConstraintSystem([b for b in batches if b.m], system.n, labels=system.labels, dedupe=False)


def reach(sol, level):
    """(iterations, rounds, messages) at the first iteration with error <= level * initial error."""
    e = np.asarray(sol.info["errors"])
    hit = np.flatnonzero(e <= level * e[0])
    if not hit.size:
        return None
    k = int(hit[0])
    return k, sol.info["cum_rounds"][k], sol.info["cum_messages"][k]


def row(name, problem, sol, secs):
    cells = [problem, name]
    for level in LEVELS:
        got = reach(sol, level)
        if got is None:
            rate = sol.info.get("rate", float("nan"))
            k = math.ceil(math.log(level) / math.log(rate)) if 0 < rate < 1 else float("nan")
            rps = sol.info["rounds_per_step"] or (sol.info["rounds"] / max(sol.iterations, 1))
            mps = sol.info["messages_per_step"] or (sol.info["messages"] / max(sol.iterations, 1))
            cells += [f"<= {k}", f"<= {int(k * rps)}", f"<= {int(k * mps):.3g}"]
        else:
            cells += [str(got[0]), str(got[1]), f"{got[2]:.3g}"]
    cells.append(f"{secs:.1f}")
    return "| " + " | ".join(cells) + " |"


def best_pattern_period(bounds, pattern_units=(2.0, 1.0)):
    """``T`` minimizing the contraction of intervals ``(2T, T)`` over one period, per unit time step."""
    best = None
    for t in np.linspace(0.05, 1.0, 400) * (2.0 / bounds.lam_max):
        rho = cycle_contraction(np.array(pattern_units) * t, bounds) ** (1 / len(pattern_units))
        if best is None or rho < best[0]:
            best = (rho, t)
    return best[1]


def run_fig2(budget: int) -> list[str]:
    problem = load_problem(ROOT / "problems" / "chen2022_fig2.json")
    system = build_system(problem).system
    net = problem.network
    init = net.positions.copy()
    init[~net.anchors] = FIG2_INITIAL
    # nodes of a tetrahedron are neighbours of one another (chen2022 section IV): direct links
    tet = np.asarray(net.tetrahedra)
    edges = np.concatenate([tet[:, [a, b]] for a in range(4) for b in range(a + 1, 4)])
    kw = dict(truth=net.positions, initial=init, tolerance=1e-13, max_iterations=budget, edges=edges)
    t37 = pattern_from_instants([0.0, 0.2], 0.3)
    t43 = pattern_from_instants([0.0, 0.02], 0.03)
    runs = [
        ("gradient, best step", lambda: gradient_descent(system.anchored(net.anchors, net.positions), **kw)),
        ("aperiodic (37), T = 0.1", lambda: aperiodic_sampling(system.anchored(net.anchors, net.positions), intervals=t37, **kw)),
        ("aperiodic (43), k_c = 17, T = 0.01", lambda: aperiodic_sampling(system.anchored(net.anchors, net.positions), intervals=t43, gain=17.0, **kw)),
        ("partial (44), T = 0.1", lambda: partial_communication(system.anchored(net.anchors, net.positions), intervals=t37, links=FIG2_LINKS, **kw)),
        ("primal-dual (wu), consensus step", lambda: primal_dual(system.anchored(net.anchors, net.positions), **kw)),
    ]
    return [_timed(name, "chen2022 Fig. 2", f) for name, f in runs]


def run_random(n_free: int, budget: int) -> list[str]:
    t0 = time.perf_counter()
    problem = Problem(random_network(n_free, n_anchors=8, degree=14, min_degree=8, seed=0, localizable=False))
    system = build_system(problem).system
    net = problem.network
    system, anchors, dead = localizable_part(system, net)
    b = checked_bounds(system.anchored(anchors, net.positions))
    label = f"random mixed {n_free} (kappa {b.condition:.3g}, {dead} set aside)"
    print(f"<!-- {label}: setup {time.perf_counter() - t0:.1f} s -->", flush=True)
    kw = dict(truth=net.positions, tolerance=1e-13, max_iterations=budget, bounds=b, edges=net.edges)
    t = best_pattern_period(b)
    runs = [
        ("gradient, best step", lambda: gradient_descent(system.anchored(anchors, net.positions), **kw)),
        (f"aperiodic (37), intervals (2T, T), T = {t:.3g}",
         lambda: aperiodic_sampling(system.anchored(anchors, net.positions), intervals=[2 * t, t], **kw)),
        ("primal-dual (wu), consensus step", lambda: primal_dual(system.anchored(anchors, net.positions), **kw)),
    ]
    return [_timed(name, label, f) for name, f in runs]


def _timed(name, problem, f) -> str:
    t0 = time.perf_counter()
    sol = f()
    line = row(name, problem, sol, time.perf_counter() - t0)
    print(line, flush=True)
    return line


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[1000])
    ap.add_argument("--budget", type=int, default=200_000, help="iteration budget per run")
    args = ap.parse_args()
    head = ("| problem | method | steps to 1e-3 | rounds to 1e-3 | messages to 1e-3 | steps to 1e-6 "
            "| rounds to 1e-6 | messages to 1e-6 | seconds |")
    print(head)
    print("|" + "---|" * 9)
    run_fig2(args.budget)
    for n in args.sizes:
        run_random(n, args.budget)


if __name__ == "__main__":
    main()

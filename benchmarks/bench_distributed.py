"""Rounds and messages to 1e-3 and 1e-6 of the initial error: Chebyshev, ADMM, best-step gradient.

Error = RMS distance to the closed-form solution over the free nodes, from
the zero start.  The best-step gradient law (step 2 / (lambda_min +
lambda_max) with exact eigenvalues, its best case) is run up to
``--grad-cap`` steps; beyond that its count is the worst-case prediction
``ceil(ln(1/f) / ln((kappa + 1) / (kappa - 1)))`` steps (marked "pred.").
Random mixed networks: ``random_network(n, n_anchors=8, min_degree=12)``;
free nodes the closed form reports unlocalizable (a handful at 1e4, no
constraint ties them to an anchor) are made anchors.

    python benchmarks/bench_distributed.py --sizes 1000 10000
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import scipy.sparse.linalg as spla

from optloc.distributed import IterativeMethod, NeighbourStructure
from optloc.distributed.accelerated import solve_chebyshev
from optloc.distributed.admm import solve_admm
from optloc.generators import random_network
from optloc.io import Problem, load_problem
from optloc.pipeline import build_system
from optloc.solvers import solve_closed_form

ROOT = Path(__file__).resolve().parent.parent


class _Gradient(IterativeMethod):
    method = "gradient"

    def start(self, x0):
        self.x = x0
        sysm = self.system
        self.k = self.part.K_ff if sysm.is_scalar else self.part.M_ff
        self.c = self.part.K_fa @ self.pa if sysm.is_scalar else (self.part.M_fa @ self.pa.reshape(-1)).reshape(-1, 3)
        self.alpha = 2.0 / (self.lam[0] + self.lam[1])

    def step(self):
        g = (self.k @ self.x.reshape(self.k.shape[0], -1)).reshape(-1, 3) + self.c
        self.x = self.x - self.alpha * g
        return 1.0

    def estimate(self):
        return self.x


def _extremes(system, anchors):
    part = system.partition(anchors)
    k = (part.K_ff if system.is_scalar else part.M_ff).tocsc()
    lmax = spla.eigsh(k, 1, which="LA", return_eigenvectors=False, tol=1e-6)[0]
    lu = spla.splu(k)
    op = spla.LinearOperator(k.shape, matvec=lu.solve, dtype=float)
    lmin = 1.0 / spla.eigsh(op, 1, which="LA", return_eigenvectors=False, tol=1e-6)[0]
    return float(lmin), float(lmax)


def _reach(sol, fractions):
    e = np.asarray(sol.info["errors"])
    out = []
    for f in fractions:
        hit = np.flatnonzero(e <= f * e[0])
        out.append(None if not hit.size else (int(sol.info["cum_rounds"][hit[0]]), int(sol.info["cum_messages"][hit[0]])))
    return out


def case(name, system, anchors, positions, grad_cap, admm_cap):
    ref = solve_closed_form(system.anchored(anchors, positions[anchors]))
    lam = _extremes(system, anchors)
    kappa = lam[1] / lam[0]
    fr = (1e-3, 1e-6)
    rows = []
    t = time.perf_counter()
    cheb = solve_chebyshev(system.anchored(anchors, positions), truth=ref.positions, check=False, tolerance=1e-13)
    rows.append(("Chebyshev (adaptive bounds)", _reach(cheb, fr), cheb.iterations, time.perf_counter() - t))
    t = time.perf_counter()
    admm = solve_admm(system.anchored(anchors, positions), truth=ref.positions, check=False, tolerance=1e-12, max_iterations=admm_cap)
    rows.append(("ADMM (default rho)", _reach(admm, fr), admm.iterations, time.perf_counter() - t))
    g = _Gradient(system.anchored(anchors, positions), truth=ref.positions, max_iterations=grad_cap, tolerance=0)
    g.lam = lam
    t = time.perf_counter()
    grad = g.solve()
    reach = _reach(grad, fr)
    st = NeighbourStructure(system.anchored(anchors))
    per, setup = st.product_cost(), st.setup_cost()
    rate = np.log((kappa + 1) / (kappa - 1))
    for i, f in enumerate(fr):
        if reach[i] is None:
            steps = int(np.ceil(np.log(1 / f) / rate))
            reach[i] = (f"pred. {setup.rounds + steps * per.rounds:d}", f"pred. {setup.messages + steps * per.messages:.3g}")
    rows.append(("best-step gradient", reach, grad.iterations, time.perf_counter() - t))
    print(f"\n### {name}: n_free={ref.free.size}, constraints={system.n_constraints}, "
          f"lambda_min={lam[0]:.3g}, lambda_max={lam[1]:.3g}, kappa={kappa:.3g}, "
          f"per product: {per.messages} messages / {per.rounds} rounds\n")
    print("| method | rounds to 1e-3 | messages to 1e-3 | rounds to 1e-6 | messages to 1e-6 | iterations run | wall s |")
    print("|---|---|---|---|---|---|---|")
    for label, (r3, r6), its, wall in rows:
        c3 = ("-", "-") if r3 is None else r3
        c6 = ("-", "-") if r6 is None else r6
        print(f"| {label} | {c3[0]} | {c3[1]} | {c6[0]} | {c6[1]} | {its} | {wall:.1f} |")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="*", default=[1000, 10000])
    ap.add_argument("--grad-cap", type=int, default=20000)
    ap.add_argument("--admm-cap", type=int, default=20000)
    args = ap.parse_args()
    f = ROOT / "problems" / "chen2022_fig2.json"
    if f.exists():
        prob = load_problem(f)
        system = build_system(prob).system
        case("chen2022 Fig. 2", system, prob.network.anchors, prob.network.positions, args.grad_cap, args.admm_cap)
    for n in args.sizes:
        net = random_network(n, n_anchors=8, min_degree=12, seed=0, localizable=False)
        system = build_system(Problem(net)).system
        anchors = net.anchors.copy()
        part = solve_closed_form(system.anchored(anchors, net.positions[anchors]), partial=True)
        anchors[[net.labels.index(lab) for lab in part.unlocalizable]] = True
        case(f"random mixed {n} (seed 0, {len(part.unlocalizable)} unlocalizable made anchors)", system, anchors,
             net.positions, args.grad_cap, args.admm_cap)


if __name__ == "__main__":
    main()

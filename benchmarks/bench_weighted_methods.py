"""Every neighbour-only method on the unweighted and the noise-weighted constraint systems (issue 16, item 3).

    OPENBLAS_NUM_THREADS=1 nice -n 10 python benchmarks/bench_weighted_methods.py --sizes 1000 \
        --kinds relative_position mixed

Networks: ``random_network(N, n_anchors=8, degree=12, sensors=kind, seed=1)``, measurements simulated by
``Problem(net, noise={kind: --sigma for every kind}, seed=2)``.  Two systems per network:

* **unweighted**: ``build_system(problem).anchored`` (scalar ``K_ff``);
* **weighted**: the unweighted closed form, then
  ``propagated_weights(anchored.system, measurements, closed_form.positions, structure=--structure)``
  (:mod:`optloc.constraints.weighting`), anchored like the unweighted one -- one round of
  :func:`optloc.solvers.weighted.solve_weighted` (``--reweight`` rounds in all).  With ``structure="full"``
  the whitened constraints are block constraints, so the system is ``M_ff`` (``3 n_f`` unknowns).

System table: ``kappa`` of ``K_ff`` / ``M_ff`` and of the block-Jacobi-scaled ``S = D^{-1/2} M_ff D^{-1/2}``
(:func:`~optloc.distributed.spectral.spectral_bounds`: dense eigenvalues up to 1500 unknowns, else Lanczos on
the matrix and on its SuperLU inverse), the spread of the whitened constraints' squared row norms, and the
RMSE of the system's closed form to the truth ``net.positions`` over the free nodes.

Method table: every method at ``tolerance`` (default 1e-6) on the shared error bound
(``||M_ff x + M_fa p_a|| / (lambda_lower extent)``, :mod:`optloc.distributed.base`), every one capped at
``--cap`` steps (status ``max_iterations``).  The spectral bounds of ``M_ff`` behind the stopping bound are
computed once per system and passed in (``spectral=`` / ``bounds=``), so "s" is the method's own time
(setup included; block-Jacobi gradient descent still computes the spectrum of ``S`` itself).  "err" is the
max ``|p - p_cf|`` over the free nodes divided by the anchors' extent, ``p_cf`` the closed form of the *same*
system.  A method that raises is reported with the exception class; warnings raised are listed by class.
"""

from __future__ import annotations

import argparse
import platform
import time
import warnings

import numpy as np
import scipy
import scipy.sparse as sp

import optloc
from optloc.constraints.weighting import propagated_weights
from optloc.distributed import solve_chebyshev
from optloc.distributed.accelerated import jacobi_scaling
from optloc.distributed.admm import solve_admm
from optloc.distributed.cg import solve_cg
from optloc.distributed.laws import gradient_descent
from optloc.distributed.spectral import anchor_extent, spectral_bounds

NOISE_KINDS = ("relative_position", "distance", "bearing", "angle", "ratio")

METHODS = {
    "cg, none": lambda a, tol, cap, sb: solve_cg(a, preconditioner="none", tolerance=tol, max_iterations=cap,
                                                 spectral=sb),
    "cg, block Jacobi": lambda a, tol, cap, sb: solve_cg(a, preconditioner="block_jacobi", tolerance=tol,
                                                         max_iterations=cap, spectral=sb),
    "cg, two-level": lambda a, tol, cap, sb: solve_cg(a, preconditioner="two_level", tolerance=tol,
                                                      max_iterations=cap, spectral=sb),
    "chebyshev, none": lambda a, tol, cap, sb: solve_chebyshev(a, preconditioner="none", tolerance=tol,
                                                               max_iterations=cap, spectral=sb),
    "chebyshev, block Jacobi": lambda a, tol, cap, sb: solve_chebyshev(a, preconditioner="block_jacobi",
                                                                       tolerance=tol, max_iterations=cap,
                                                                       spectral=sb),
    "gradient, block Jacobi": lambda a, tol, cap, sb: gradient_descent(a, preconditioner="block_jacobi",
                                                                       tolerance=tol, max_iterations=cap,
                                                                       bounds=sb),
    "admm, scaled, alpha 1.8": lambda a, tol, cap, sb: solve_admm(a, penalty="scaled", relaxation=1.8,
                                                                  tolerance=tol, max_iterations=cap, spectral=sb),
}


def system_matrix(anchored: optloc.AnchoredSystem) -> sp.spmatrix:
    """``K_ff`` of a scalar system, else ``M_ff`` (same spectrum as ``K_ff (x) I_3`` when scalar)."""
    part = anchored.partition
    return part.K_ff if part.K_ff is not None else part.M_ff


def row_norm_spread(anchored: optloc.AnchoredSystem) -> float:
    """Max over min of the squared row norms ``sum_j |row of W_cj|^2`` of all constraint rows (the weights' spread).

    A scalar constraint ``w (x) I_3`` has three rows of squared norm ``sum_j w_j^2``; a block constraint's
    rows are counted one by one, so the two systems are compared row for row.
    """
    norms = []
    for b in anchored.system.batches:
        if b.is_scalar:
            norms.append(np.sum(b.weights**2, axis=1))
        else:
            norms.append(np.sum(b.blocks**2, axis=(1, 3)).reshape(-1))  # (m, k, r, 3) -> (m, r)
    v = np.concatenate(norms)
    v = v[v > 0]
    return float(v.max() / v.min()) if v.size else float("nan")


def covariance_stats(anchored: optloc.AnchoredSystem, measurements: optloc.Measurements,
                     positions: np.ndarray) -> list[str]:
    """Per source, the propagated block covariances behind the whitening (private helpers of the module).

    The mean variance of a block (``tr C / rows``) sets its weight, ``lambda_min / lambda_max`` of ``C`` the
    spread of weights inside it (a singular ``C`` is floored at ``min(mean variance) / EXACT_WEIGHT``).
    """
    from optloc.constraints import weighting as w

    sig = w.filled_sigmas(measurements, None)
    rel = w.relative_sigma_filled(measurements, sig)
    med = float(np.median(rel[rel > 0]))
    facts = None
    level, ratio = {}, {}
    for b in anchored.system.batches:
        if b.source in w._CASE1:
            _, _, covs = w._case1(b, measurements, sig, positions)
        elif b.source in w._CASE22:
            facts = facts or w.LocalFacts(measurements)
            _, _, covs = w._case22(b, facts, sig, positions)
        else:
            _, _, covs = w._scale_rule(b, rel, med, positions)
        for c in covs:
            c = c[np.isfinite(c).all(axis=(1, 2))]
            if c.size:
                e = np.linalg.eigvalsh(c)
                level.setdefault(b.source, []).append(np.einsum("bii->b", c) / c.shape[1])
                ratio.setdefault(b.source, []).append(e[:, 0] / e[:, -1])
    floor = min(float(np.concatenate(v).min()) for v in level.values()) / w.EXACT_WEIGHT
    out = []
    for src in level:
        lv, r = np.concatenate(level[src]), np.concatenate(ratio[src])
        out.append(f"{src}: {lv.size} blocks, mean variance {lv.min():.2g} / {np.median(lv):.2g} / {lv.max():.2g} "
                   f"(min / median / max), lambda_min / lambda_max of C median {np.median(r):.2g}, "
                   f"1 % quantile {np.quantile(r, 0.01):.2g}, min {r.min():.2g}, "
                   f"{int(np.sum(r < 1e-8))} blocks below 1e-8 (floor {floor:.2g})")
    return out


def rmse(positions: np.ndarray, truth: np.ndarray, free: np.ndarray) -> float:
    d = positions[free] - truth[free]
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1))))


def systems(n: int, kind: str, sigma: float, structure: str, reweight: int) -> tuple:
    """The network, and (name, anchored, closed form, seconds to build) for both systems."""
    net = optloc.random_network(n, n_anchors=8, degree=12, sensors=kind, seed=1)
    t0 = time.perf_counter()
    asm = optloc.build_system(optloc.Problem(net, noise={k: sigma for k in NOISE_KINDS}, seed=2))
    anchored = asm.anchored
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cf = optloc.solve_closed_form(anchored)
    out = [("unweighted", anchored, cf, time.perf_counter() - t0, caught)]
    t0 = time.perf_counter()
    sol = cf
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(reweight):
            ws = propagated_weights(anchored.system, asm.measurements, sol.positions, structure=structure)
            weighted = ws.system.anchored(anchored.anchors, anchored.anchor_positions)
            sol = optloc.solve_closed_form(weighted)
    out.append(("weighted", weighted, sol, time.perf_counter() - t0, caught))
    return net, asm.measurements, cf.positions, out


def warning_names(caught: list) -> str:
    return ", ".join(sorted({w.category.__name__ for w in caught}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000])
    ap.add_argument("--kinds", nargs="+", default=["relative_position", "mixed"])
    ap.add_argument("--methods", nargs="*", default=list(METHODS), choices=list(METHODS), metavar="METHOD")
    ap.add_argument("--sigma", type=float, default=0.01, help="noise sigma of every measurement kind")
    ap.add_argument("--structure", default="full", choices=("full", "kron"))
    ap.add_argument("--reweight", type=int, default=1, help="propagated_weights rounds (solve_weighted's rounds)")
    ap.add_argument("--tolerance", type=float, default=1e-6)
    ap.add_argument("--cap", type=int, default=20_000)
    ap.add_argument("--covariances", action="store_true",
                    help="also print the statistics of the propagated block covariances (why kappa moves)")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    print(f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
          f"{platform.machine()}; sigma {args.sigma:g}, structure {args.structure!r}, reweight {args.reweight}, "
          f"tolerance {args.tolerance:g}, cap {args.cap}", flush=True)
    sys_rows, method_rows, notes = [], [], []
    for n in args.sizes:
        for kind in args.kinds:
            net, meas, first, built = systems(n, kind, args.sigma, args.structure, args.reweight)
            if args.covariances:
                for line in covariance_stats(built[0][1], meas, first):
                    notes.append(f"* N {n}, {kind}, at the unweighted estimate: {line}")
                    print(notes[-1], flush=True)
            for name, anchored, cf, t_build, caught in built:
                t0 = time.perf_counter()
                a = system_matrix(anchored)
                sb = spectral_bounds(a)
                sj = spectral_bounds(jacobi_scaling(anchored).scaled)
                t_spec = time.perf_counter() - t0
                extent = anchor_extent(anchored)
                free = anchored.free
                row = (f"| {n} | {kind} | {name} | {a.shape[0]} | {sb.condition:.3g} | {sj.condition:.3g} | "
                       f"{row_norm_spread(anchored):.3g} | {rmse(cf.positions, net.positions, free):.4g} | "
                       f"{t_build:.1f} | {t_spec:.1f} | {warning_names(caught)} |")
                sys_rows.append(row)
                print(row, flush=True)
                for method in args.methods:
                    t0 = time.perf_counter()
                    with warnings.catch_warnings(record=True) as caught_m:
                        warnings.simplefilter("always")
                        try:
                            sol = METHODS[method](anchored, args.tolerance, args.cap, sb)
                        except Exception as exc:  # a divergence or a refusal is a result of the benchmark
                            sol, error = None, type(exc).__name__
                    t = time.perf_counter() - t0
                    if sol is None:
                        row = (f"| {n} | {kind} | {name} | {method} | {error} | | | | {t:.1f} | | "
                               f"{warning_names(caught_m)} |")
                    else:
                        err = float(np.abs(sol.positions[free] - cf.positions[free]).max()) / extent
                        row = (f"| {n} | {kind} | {name} | {method} | {sol.status} | {sol.iterations} | "
                               f"{sol.info['rounds']} | {int(sol.info.get('reductions', 0))} | {t:.1f} | "
                               f"{err:.1e} | {warning_names(caught_m)} |")
                    method_rows.append(row)
                    print(row, flush=True)
    print()
    print("| N | kind | system | unknowns | kappa | kappa (block Jacobi) | row-norm spread | RMSE of closed form "
          "| build s | spectrum s | warnings |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    print("\n".join(sys_rows))
    print()
    if notes:
        print("\n".join(notes))
        print()
    if not method_rows:
        return
    print("| N | kind | system | method | status | steps | rounds | reductions | s | err / extent | warnings |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    print("\n".join(method_rows))


if __name__ == "__main__":
    main()

"""Peer comparison with GTSAM on range-only networks (issue 12, item 7).

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_gtsam.py --sizes 1000 10000 --seeds 0 1 2

GTSAM is an optional benchmark dependency only (``pip install gtsam``); without it the
script exits with a message.  ``--seeds-large`` (default: the first seed) are the seeds
used for sizes of 5000 and more.  An untimed warm-up run at N=100 comes first
(``--no-warmup`` skips it).  Progress goes to stderr, the markdown tables to stdout.

Networks: ``random_network(N, n_anchors=8, degree=12, sensors="distance", localizable=False)``
(cube of side 100), ranges simulated with sigma 0.1 (``simulate(net, {"distance": 0.1})``).
Per network and method: nodes located (of the free ones), nodes within 1 of the truth,
the RMSE over the located free nodes and over the free nodes the measurements determine
(the Cramér-Rao bound's set), the median error, iterations, the final quadratic cost
``0.5 sum ((|p_i - p_j| - d) / sigma)^2`` over the records between located nodes (GTSAM's
objective, without the anchor priors), CPU and wall seconds.

* ``optloc``: ``build_system`` + ``solve_closed_form(partial=True)`` + ``refinement_start``
  ("start" time), then ``refine(compute_std=False)`` (default options: Huber loss, LM
  engine, at most 300 linear solves; "refine" time).  No initial guess.
* ``gtsam truth`` / ``gtsam random`` / ``gtsam optloc-start``: a ``NonlinearFactorGraph`` of
  ``RangeFactor3`` (Point3-Point3 range; ``RangeFactor3D`` is Pose3-Point3) with
  ``noiseModel.Isotropic.Sigma(1, sigma)`` per record, anchors held by
  ``PriorFactorPoint3`` with sigma 1e-6, optimized by ``LevenbergMarquardtOptimizer``
  (default parameters but ``maxIterations`` 300), started from the truth (its best case),
  from a uniform random point in the cube, and from optloc's start.  Timed: the optimization
  only (graph building is in ``build s``).  Free nodes without any record are left out of
  the graph and count as not located; ``optloc-start`` fills the nodes that start leaves
  unlocated with random points.
* ``gtsam optloc-start huber`` (only with ``--methods``): the same from optloc's start, each
  range's noise model wrapped in ``noiseModel.Robust`` with ``mEstimator.Huber`` at 3 sigma
  (optloc's default loss and threshold); "final cost" stays the quadratic one.
* ``CRB``: ``optloc.accuracy.crb(meas).rmse_determined``.
"""

from __future__ import annotations

import argparse
import os
import platform
import signal
import sys
import time

import numpy as np
import scipy

import optloc
from optloc.accuracy import crb
from optloc.accuracy.refine import refine

try:
    from optloc.accuracy.refine import refinement_start
except ImportError:  # before commit 1427360 it lived in stitch
    from optloc.accuracy.stitch import refinement_start
from optloc.generators import random_network
from optloc.measurements import simulate

try:
    import gtsam
except ImportError:  # pragma: no cover - depends on the environment
    gtsam = None

SIDE = 100.0
SIGMA = 0.1
ANCHOR_SIGMA = 1e-6
MAX_ITERATIONS = 300
HUBER = 3.0  # optloc's DEFAULT_F_SCALE, in sigmas


class Clock:
    """Wall and CPU seconds of a block."""

    def __enter__(self) -> Clock:
        self.w0, self.c0 = time.perf_counter(), time.process_time()
        return self

    wall = cpu = None

    def __exit__(self, *exc: object) -> None:
        self.wall = time.perf_counter() - self.w0
        self.cpu = time.process_time() - self.c0


def cost(positions: np.ndarray, at: np.ndarray, to: np.ndarray, value: np.ndarray, sigma: np.ndarray) -> float:
    """``0.5 sum r^2`` of the normalized range residuals over records between located nodes."""
    d = np.linalg.norm(positions[at] - positions[to], axis=1)
    r = (d - value) / sigma
    return float(0.5 * np.sum(r[np.isfinite(r)] ** 2))


def scores(positions: np.ndarray, truth: np.ndarray, free: np.ndarray, determined: np.ndarray) -> dict:
    err = np.linalg.norm(positions[free] - truth[free], axis=1)
    ok = np.isfinite(err)
    det = err[determined & ok]
    return {"located": int(ok.sum()), "within1": int((err[ok] < 1.0).sum()),
            "rmse": float(np.sqrt(np.mean(err[ok] ** 2))) if ok.any() else float("nan"),
            "rmse_det": float(np.sqrt(np.mean(det ** 2))) if det.size else float("nan"),
            "median": float(np.median(err[ok])) if ok.any() else float("nan"),
            "det_missing": int((determined & ~ok).sum())}


def gtsam_graph(net, table, huber: float | None = None) -> tuple:
    graph = gtsam.NonlinearFactorGraph()
    noise = {}
    for i, j, d, s in zip(table.at.tolist(), table.to.tolist(), table.value.tolist(), table.sigma.tolist()):
        s = SIGMA if not np.isfinite(s) else s
        if s not in noise:
            noise[s] = gtsam.noiseModel.Isotropic.Sigma(1, s)
            if huber is not None:
                noise[s] = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber), noise[s])
        graph.add(gtsam.RangeFactor3(i, j, d, noise[s]))
    prior = gtsam.noiseModel.Isotropic.Sigma(3, ANCHOR_SIGMA)
    for a in net.anchor_indices.tolist():
        graph.add(gtsam.PriorFactorPoint3(a, net.positions[a], prior))
    used = np.zeros(net.n, bool)
    used[table.at] = used[table.to] = True
    used[net.anchor_indices] = True
    return graph, np.flatnonzero(used)


class Deadline:
    """Raise :class:`TimeoutError` in the main thread after ``seconds`` of wall time (SIGALRM)."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds

    def _fire(self, *_: object) -> None:
        raise TimeoutError(f"over {self.seconds:g} s")

    def __enter__(self) -> Deadline:
        self.old = signal.signal(signal.SIGALRM, self._fire)
        signal.setitimer(signal.ITIMER_REAL, self.seconds)
        return self

    def __exit__(self, *exc: object) -> None:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, self.old)


def run_gtsam(graph, keys: np.ndarray, initial: np.ndarray, timeout: float) -> tuple[np.ndarray, dict]:
    values = gtsam.Values()
    for k in keys.tolist():
        values.insert(k, gtsam.Point3(*initial[k]))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(MAX_ITERATIONS)
    t0 = time.perf_counter()

    def hook(iteration: int, before: float, after: float) -> None:  # C++ code does not see SIGALRM
        if time.perf_counter() - t0 > timeout:
            raise TimeoutError(f"over {timeout:g} s")

    params.iterationHook = hook
    note = ""
    with Clock() as c:
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        try:
            opt.optimize()
        except TimeoutError as e:
            note = f"stopped: {e}, "
    result = opt.values()
    out = np.full_like(initial, np.nan)
    for k in keys.tolist():
        out[k] = result.atPoint3(k)
    return out, {"iterations": opt.iterations(), "gtsam_error": opt.error(), "cpu": c.cpu, "wall": c.wall,
                 "note": note}


def run(n: int, seed: int, methods: tuple, timeout: float = 600.0) -> tuple[dict, list[dict]]:
    net = random_network(n, n_anchors=8, degree=12, sensors="distance", seed=seed, localizable=False)
    meas = simulate(net, {"distance": SIGMA}, seed=seed + 1)
    table = meas.tables["distance"]
    truth = net.positions
    sig = np.where(np.isfinite(table.sigma), table.sigma, SIGMA)
    with Clock() as cb, np.errstate(invalid="ignore", divide="ignore"):
        bound = crb(meas)
    determined = np.asarray(bound.determined, bool)
    info = {"N": n, "seed": seed, "n_free": int(net.free.size), "records": len(table),
            "determined": int(determined.sum()), "crb": bound.rmse_determined, "crb_s": cb.wall,
            "truth_cost": cost(truth, table.at, table.to, table.value, sig)}
    rows = []

    def row(name: str, pos: np.ndarray, **kw) -> None:
        r = {"method": name, **scores(pos, truth, net.free, determined),
             "cost": cost(pos, table.at, table.to, table.value, sig), **kw}
        rows.append(r)
        print(f"  N={n} seed={seed} {name}: " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                                       for k, v in r.items() if k != "method"),
              file=sys.stderr, flush=True)

    start = None
    if "optloc" in methods:
        cs = cr = None
        try:
            with Deadline(timeout), np.errstate(invalid="ignore", divide="ignore"):
                with Clock() as cs:
                    asm = optloc.build_system(optloc.Problem(net, measurements=meas))
                    lin = optloc.solve_closed_form(asm.anchored, partial=True)
                    start, start_name = refinement_start(asm.measurements, lin.positions)
                with Clock() as cr:
                    sol = refine(asm.measurements, start, compute_std=False)
        except TimeoutError:
            phase = "start" if start is None else "refine"
            print(f"  N={n} seed={seed} optloc: {phase} stopped after {timeout:g} s", file=sys.stderr, flush=True)
            rows.append({"method": "optloc", "timeout": f"{phase} stopped after {timeout:g} s"
                         + (f" (start took {cs.wall:.1f} s)" if start is not None else "")})
        if start is not None:
            st = scores(start, truth, net.free, determined)
            info.update(start_name=start_name, start_located=st["located"], start_within1=st["within1"],
                        start_rmse=st["rmse"])
        if cr is not None and cr.wall is not None and not (rows and "timeout" in rows[-1]):
            row("optloc", sol.positions, iterations=sol.iterations, cpu=cs.cpu + cr.cpu, wall=cs.wall + cr.wall,
                detail=f"start {cs.wall:.2f} s ({start_name}) + refine {cr.wall:.2f} s")
    if any(m.startswith("gtsam") for m in methods):
        with Clock() as cg:
            graph, keys = gtsam_graph(net, table)
        info["build_s"] = cg.wall
        rng = np.random.default_rng(seed + 1000)
        rand = rng.uniform(0.0, SIDE, truth.shape)
        rand[net.anchor_indices] = truth[net.anchor_indices]
        starts = {"gtsam truth": truth, "gtsam random": rand}
        if start is not None:
            s = np.where(np.isfinite(start).all(axis=1)[:, None], start, rand)
            s[net.anchor_indices] = truth[net.anchor_indices]
            starts["gtsam optloc-start"] = s
        if start is not None and "gtsam optloc-start huber" in methods:
            starts["gtsam optloc-start huber"] = starts["gtsam optloc-start"]
            huber_graph, _ = gtsam_graph(net, table, huber=HUBER)
        for name, init in starts.items():
            if name not in methods:
                continue
            pos, g = run_gtsam(huber_graph if name.endswith("huber") else graph, keys, init, timeout)
            row(name, pos, iterations=g["iterations"], cpu=g["cpu"], wall=g["wall"],
                detail=f"{g['note']}GTSAM error {g['gtsam_error']:.6g}")
    return info, rows


def fmt(x: float, spec: str = ".3g") -> str:
    return "—" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--seeds-large", type=int, nargs="+", default=None,
                    help="seeds for sizes >= 5000 (default: the first of --seeds)")
    ap.add_argument("--methods", nargs="+", default=["optloc", "gtsam truth", "gtsam random", "gtsam optloc-start"],
                    help='any of "optloc", "gtsam truth", "gtsam random", "gtsam optloc-start", '
                         '"gtsam optloc-start huber" (the last two need "optloc")')
    ap.add_argument("--timeout", type=float, default=600.0,
                    help="wall seconds per optloc run (start + refine) and per GTSAM optimization")
    ap.add_argument("--no-warmup", action="store_true", help="skip the untimed warm-up run at N=100")
    args = ap.parse_args()
    if gtsam is None:
        sys.exit("bench_gtsam.py needs GTSAM, an optional benchmark dependency: pip install gtsam")
    methods = tuple(args.methods)
    large = args.seeds_large if args.seeds_large is not None else args.seeds[:1]
    print(f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
          f"gtsam {_gtsam_version()}, OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}, "
          f"{os.cpu_count()} cores, load average at start {os.getloadavg()[0]:.2f}\n")
    if not args.no_warmup:  # one-time costs (imports, caches) out of the timings
        with np.errstate(invalid="ignore", divide="ignore"):
            _quiet(run, 100, 12345, methods)
    infos, table = [], []
    for n in args.sizes:
        for seed in (large if n >= 5000 else args.seeds):
            info, rows = run(n, seed, methods, args.timeout)
            infos.append(info)
            table += [(info, r) for r in rows]
    print("| N | seed | free | determined | records | CRB RMSE (det.) | cost at truth | optloc start "
          "(located / within 1 / RMSE) |")
    print("|---|---|---|---|---|---|---|---|")
    for i in infos:
        st = (f"{i['start_name']}: {i['start_located']} / {i['start_within1']} / {fmt(i['start_rmse'])}"
              if "start_name" in i else "—")
        print(f"| {i['N']} | {i['seed']} | {i['n_free']} | {i['determined']} | {i['records']} | {fmt(i['crb'], '.4f')}"
              f" | {fmt(i['truth_cost'], '.1f')} | {st} |")
    print()
    print("| N | seed | method | located | within 1 | RMSE (located) | RMSE (determined) | median err | iters "
          "| final cost | CPU s | wall s | notes |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for i, r in table:
        if "timeout" in r:
            print(f"| {i['N']} | {i['seed']} | {r['method']} | — | — | — | — | — | — | — | — | — | {r['timeout']} |")
            continue
        print(f"| {i['N']} | {i['seed']} | {r['method']} | {r['located']} | {r['within1']} | {fmt(r['rmse'], '.4f')} "
              f"| {fmt(r['rmse_det'], '.4f')}{'*' if r['det_missing'] else ''} | {fmt(r['median'], '.4f')} "
              f"| {r['iterations']} | {fmt(r['cost'], '.1f')} | {r['cpu']:.2f} | {r['wall']:.2f} | {r['detail']} |")
    print("\n(*: some determined nodes not located, left out of that RMSE.)  GTSAM graph building: "
          + ", ".join(f"N={i['N']} seed={i['seed']} {i['build_s']:.2f} s" for i in infos if "build_s" in i) + ".")


def _quiet(f, *a):
    err, sys.stderr = sys.stderr, open(os.devnull, "w")  # noqa: SIM115
    try:
        return f(*a)
    finally:
        sys.stderr.close()
        sys.stderr = err


def _gtsam_version() -> str:
    try:
        from importlib.metadata import version

        return version("gtsam")
    except Exception:  # noqa: BLE001 - metadata may be missing
        return getattr(gtsam, "__version__", "?")


if __name__ == "__main__":
    main()

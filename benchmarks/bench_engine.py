"""Partitioned engine: time per round, exchange latency vs compute, in-process vs MPI.

The network is synthetic so that 1e5-1e6 nodes build in seconds to a minute:
random points in a cube, and for every free node two scalar constraints over
itself and its 6 nearest neighbours with weights from the null space of
``[p_j^T; 1]`` (displacement constraints as the builders make, without the
measurement simulation; one per node, ``--per-node 1``, is singular).  ADMM
(or ``--method gradient``) rounds with ``tolerance=0`` (a fixed count) unless
``--tolerance`` is given.

    python benchmarks/bench_engine.py --n 100000 --rounds 30 --ranks 2 4
    (runs itself under ``mpiexec -n R`` for each R; prints a Markdown table)
    python benchmarks/bench_engine.py --n 1000000 --rounds 5 --ranks 2 --engines mpi --bounds given
    (no centralized spectral bounds: infeasible at 1e6 here; no error bound either)
    python benchmarks/bench_engine.py --n 100000 --rounds 500 --chunks 20 --ranks 2 --engines mpi \
        --tolerance 1e-6   (a convergence run: the error bound after every 500 rounds)

Peak RSS is reported for every rank (``ru_maxrss``), setup by stage
(``Solution.info["setup_time"]``), ``build`` being the synthetic network.
See ``benchmarks/ENGINE_SCALE.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import warnings

import numpy as np
from scipy.spatial import cKDTree

from optloc.constraints import ConstraintBatch
from optloc.distributed.engine import mpi_allgather, solve_partitioned
from optloc.distributed.spectral import SpectralBounds
from optloc.exceptions import OptlocWarning
from optloc.system import ConstraintSystem


def synthetic(n_free: int, seed: int = 0, k: int = 7, per_node: int = 2):
    """Random points, ``per_node`` scalar constraints per free node over it and its ``k - 1`` nearest neighbours.

    The weights of a node's constraints are the last ``per_node`` right singular vectors of ``[p_j^T; 1]``
    (independent displacement constraints: ``sum w p = 0``, ``sum w = 0``).  One constraint per node
    (``per_node=1``) gives a singular ``M_ff`` (a few exact null vectors at k = 7): the engine refuses it.
    """
    rng = np.random.default_rng(seed)
    n = n_free + 8
    pos = rng.uniform(0, 100, (n, 3))
    pos[:8] = 100 * np.array([[0, 0, 0], [1, 1, 0], [1, 0, 1], [0, 1, 1], [1, 1, 1], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    _, nodes = cKDTree(pos).query(pos[8:], k=k)
    a = np.concatenate([pos[nodes].transpose(0, 2, 1), np.ones((n_free, 1, k))], axis=1)
    vt = np.linalg.svd(a)[2]  # rows 4..k-1 span the null space: sum w p = 0, sum w = 0
    w = np.concatenate([vt[:, k - 1 - i] for i in range(per_node)])
    nodes = np.concatenate([nodes] * per_node)
    anchors = np.zeros(n, bool)
    anchors[:8] = True
    b = ConstraintBatch(nodes, weights=w, source="synthetic", owner=nodes[:, 0])
    return ConstraintSystem([b], n, dedupe=False), anchors, pos


def _bounds(args, n_free: int):
    """The ``bounds`` argument: None (computed by rank 0), or by hand from ``--lam-lower`` (NaN: no error bound)."""
    if args.bounds == "central":
        return None
    lam = float("nan") if args.lam_lower is None else args.lam_lower
    return SpectralBounds(lam, float("inf"), float("nan"), None, lam)


def _gather(obj, mpi: bool) -> list:
    return mpi_allgather(obj) if mpi else [obj]


def one(args) -> dict:
    t0 = time.perf_counter()
    system, anchors, pos = synthetic(args.n, per_node=args.per_node)
    anchored = system.anchored(anchors, pos[anchors])
    build = time.perf_counter() - t0
    engine = "mpi" if args.mpi else "inprocess"
    kw = {}
    if args.checkpoint_dir:
        kw = {"checkpoint_dir": args.checkpoint_dir, "checkpoint_every": args.rounds, "resume": args.resume}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", OptlocWarning)  # resume with nothing saved yet: round 0
        sol = solve_partitioned(anchored, method=args.method, engine=engine, n_parts=args.parts,
                                tolerance=args.tolerance, max_iterations=args.rounds, bounds=_bounds(args, args.n),
                                **kw)
    rss = _gather(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, args.mpi)
    halo = _gather(sol.info["cut_halo"], args.mpi)
    done = sol.info["rounds"] - (sol.info["resumed_from"] or 0)
    return {"engine": engine, "method": args.method, "n": args.n, "parts": sol.info["n_parts"],
            "rounds": sol.info["rounds"], "rounds_run": done, "status": sol.status,
            "error_bound": sol.error_bound, "lambda_lower": sol.info["lambda_lower"],
            "build_s": build, "setup_s": sol.info["setup_time"], "total_s": sol.solve_time,
            "round_s": sol.info["round_time"] / max(done, 1), "round_cpu_s": sol.info["round_cpu_time"] / max(done, 1),
            "exchange_s": sol.info["exchange_time"] / max(done, 1),
            "halo": [h for lst in halo for h in lst], "rss_gib": rss}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, nargs="+", default=[100_000])
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--ranks", type=int, nargs="+", default=[2, 4])
    ap.add_argument("--parts", type=int, default=1)
    ap.add_argument("--per-node", type=int, default=2, help="constraints per free node (1: singular M_ff)")
    ap.add_argument("--method", choices=("admm", "gradient"), default="admm")
    ap.add_argument("--engines", nargs="+", choices=("inprocess", "mpi"), default=["inprocess", "mpi"])
    ap.add_argument("--tolerance", type=float, default=0.0, help="on the error bound (0: a fixed round count)")
    ap.add_argument("--bounds", choices=("central", "given"), default="central",
                    help="central: rank 0 computes lambda_lower (a factorization of K_ff); given: --lam-lower "
                         "by hand (default NaN: no error bound, nothing spectral computed)")
    ap.add_argument("--lam-lower", type=float, default=None)
    ap.add_argument("--checkpoint-dir", default=None, help="(internal) checkpoint every --rounds, for --chunks")
    ap.add_argument("--resume", action="store_true", help="(internal)")
    ap.add_argument("--chunks", type=int, default=1,
                    help="run --rounds this many times, resuming from checkpoints (the error bound after each)")
    ap.add_argument("--mpi", action="store_true", help="(internal) run as one MPI rank")
    args = ap.parse_args()
    if args.mpi or len(args.n) == 1 and args.parts != 1:
        args.n = args.n[0]
        res = one(args)
        if not args.mpi or int(os.environ.get("OMPI_COMM_WORLD_RANK", "0")) == 0:
            print("RESULT " + json.dumps(res), flush=True)
        return
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMPI_MCA_mpi_yield_when_idle="1", OPENBLAS_NUM_THREADS="1")
    rows = []
    for n in args.n:
        for r in args.ranks:
            for engine in args.engines:
                ckdir = tempfile.mkdtemp(prefix="bench_engine_") if args.chunks > 1 else None
                lam = args.lam_lower
                for chunk in range(args.chunks):
                    cmd = [sys.executable, __file__, "--n", str(n), "--rounds", str(args.rounds * (chunk + 1)),
                           "--parts", str(r), "--per-node", str(args.per_node), "--method", args.method,
                           "--tolerance", repr(args.tolerance), "--bounds", args.bounds]
                    if chunk:  # the certified lambda_lower of the first chunk, not recomputed
                        cmd[-1] = "given"
                    if lam is not None:
                        cmd += ["--lam-lower", repr(lam)]
                    if ckdir:
                        cmd += ["--checkpoint-dir", ckdir, "--resume"]
                    if engine == "mpi":
                        cmd = ["mpiexec", "-n", str(r), "--oversubscribe"] + cmd + ["--mpi"]
                    out = subprocess.run(cmd, env=env, capture_output=True, text=True)
                    line = [x for x in out.stdout.splitlines() if x.startswith("RESULT ")]
                    if not line:
                        print(out.stderr[-2000:], file=sys.stderr)
                        break
                    rows.append(json.loads(line[0][7:]))
                    print(rows[-1], flush=True)
                    lam = rows[-1]["lambda_lower"]
                    if rows[-1]["status"] == "optimal":
                        break
                if ckdir:
                    shutil.rmtree(ckdir, ignore_errors=True)
    print("| n_free | ranks/parts | engine | ms per round (CPU ms) | exchange+allreduce ms | compute ms | network build s | "
          "setup s: labels / rho+step / bounds / parts | total s (rounds) | halo nodes per part | "
          "peak RSS GiB per rank | error bound |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        comp = (r["round_s"] - r["exchange_s"]) * 1e3
        st = r["setup_s"]
        print(f"| {r['n']} | {r['parts']} | {r['engine']} | {r['round_s'] * 1e3:.1f} ({r['round_cpu_s'] * 1e3:.0f}) | {r['exchange_s'] * 1e3:.1f} | "
              f"{comp:.1f} | {r['build_s']:.1f} | {st['labels']:.1f} / {st['rho_step']:.1f} / {st['bounds']:.1f} / "
              f"{st['parts']:.1f} | {r['total_s']:.1f} ({r['rounds']}) | {', '.join(map(str, r['halo']))} | "
              f"{', '.join(f'{x:.2f}' for x in r['rss_gib'])} | {r['error_bound']:.3g} |")


if __name__ == "__main__":
    main()

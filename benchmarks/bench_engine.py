"""Partitioned engine: time per round, exchange latency vs compute, in-process vs MPI.

The network is synthetic so that 1e5-1e6 nodes build in seconds: random
points in a cube, and for every free node one scalar constraint over itself
and its 6 nearest neighbours with weights from the null space of
``[p_j^T; 1]`` (a displacement constraint as the builders make, without the
measurement simulation).  ADMM rounds with ``tolerance=0`` (a fixed count).

    python benchmarks/bench_engine.py --n 100000 --rounds 30 --ranks 2 4
    (runs itself under ``mpiexec -n R`` for each R; prints a Markdown table)
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np
from scipy.spatial import cKDTree

from optloc.constraints import ConstraintBatch
from optloc.distributed.engine import solve_partitioned
from optloc.system import ConstraintSystem


def synthetic(n_free: int, seed: int = 0, k: int = 7):
    rng = np.random.default_rng(seed)
    n = n_free + 8
    pos = rng.uniform(0, 100, (n, 3))
    pos[:8] = 100 * np.array([[0, 0, 0], [1, 1, 0], [1, 0, 1], [0, 1, 1], [1, 1, 1], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    _, nodes = cKDTree(pos).query(pos[8:], k=k)
    a = np.concatenate([pos[nodes].transpose(0, 2, 1), np.ones((n_free, 1, k))], axis=1)
    w = np.linalg.svd(a)[2][:, -1]  # last right singular vector: sum w p = 0, sum w = 0
    anchors = np.zeros(n, bool)
    anchors[:8] = True
    b = ConstraintBatch(nodes, weights=w, source="synthetic", owner=nodes[:, 0])
    return ConstraintSystem([b], n, dedupe=False), anchors, pos


def one(args) -> dict:
    t0 = time.perf_counter()
    system, anchors, pos = synthetic(args.n)
    build = time.perf_counter() - t0
    engine = "mpi" if args.mpi else "inprocess"
    sol = solve_partitioned(system.anchored(anchors, pos[anchors]), engine=engine, n_parts=args.parts, tolerance=0.0, max_iterations=args.rounds)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    return {"engine": engine, "n": args.n, "parts": sol.info["n_parts"], "rounds": sol.info["rounds"],
            "build_s": build, "total_s": sol.solve_time, "round_s": sol.info["round_time"] / args.rounds,
            "exchange_s": sol.info["exchange_time"] / args.rounds, "halo": int(sum(sol.info["cut_halo"])),
            "rss_gib": rss}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, nargs="+", default=[100_000])
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--ranks", type=int, nargs="+", default=[2, 4])
    ap.add_argument("--parts", type=int, default=1)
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
            for mpi in (False, True):
                cmd = [sys.executable, __file__, "--n", str(n), "--rounds", str(args.rounds), "--parts", str(r)]
                if mpi:
                    cmd = ["mpiexec", "-n", str(r), "--oversubscribe"] + cmd + ["--mpi"]
                out = subprocess.run(cmd, env=env, capture_output=True, text=True)
                line = [x for x in out.stdout.splitlines() if x.startswith("RESULT ")]
                if not line:
                    print(out.stderr[-2000:], file=sys.stderr)
                    continue
                rows.append(json.loads(line[0][7:]))
                print(rows[-1], flush=True)
    print("| n_free | ranks/parts | engine | ms per round | of which exchange+allreduce ms | compute ms | total s (rounds) | halo nodes | peak RSS GiB/rank |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        comp = (r["round_s"] - r["exchange_s"]) * 1e3
        print(f"| {r['n']} | {r['parts']} | {r['engine']} | {r['round_s'] * 1e3:.1f} | {r['exchange_s'] * 1e3:.1f} | "
              f"{comp:.1f} | {r['total_s']:.1f} ({r['rounds']}) | {r['halo']} | {r['rss_gib']:.2f} |")


if __name__ == "__main__":
    main()

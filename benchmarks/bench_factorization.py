#!/usr/bin/env python
"""Benchmark wheel-installable sparse SPD solvers on localization-type systems.

Standalone: depends only on numpy, scipy, qdldl and pyamg.

Problem (per size n_f):
  * n_f free points uniform in the unit cube, 8 anchors at the cube corners.
  * Radius graph (cKDTree.query_pairs) with r chosen so (4/3) pi r^3 n_f = 10
    (average degree ~10 in the interior).  Every anchor is joined to its 10
    nearest free points, and every free point with fewer than --min-degree
    neighbours is joined to its --min-degree nearest free points.
  * For every free node i with neighbours N_i (d = |N_i| >= 4) take
    E = [p_j - p_i]_j (3 x d) and an orthonormal basis U (d x (d-3)) of its null
    space (stacked np.linalg.svd, nodes batched by degree).  Each null vector mu
    gives the constraint row  -sum(mu) x_i + sum_j mu_j x_j = 0.
  * C (rows x n), K_full = C^T C, K = K_full[free, free],
    B = -K_full[free, anchors] @ P_anchor (3 columns).
  Because C @ P_true = 0 exactly, the exact solution of K X = B is the true
  free positions P_free, which is used as the reference solution.

  "block" variant (general 3n x 3n system): K3 = (C kron I3)^T W (C kron I3)
  with W block-diagonal, one random SPD 3x3 block per constraint row
  (anisotropic weights, couples x/y/z).  Node-major dof ordering, one rhs;
  the exact solution is again P_free.ravel().

Every (size, method) is run in a forked child process, so that
  * peak memory = VmHWM - VmRSS at start of the child (VmHWM reset via
    /proc/self/clear_refs), i.e. the extra resident memory the method needed;
  * a method is killed after --timeout seconds or when it exceeds --mem-gib
    of extra address space (RLIMIT_AS).

Usage:
  python benchmarks/bench_factorization.py --sizes 1000 10000 100000 --seed 0
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import platform
import resource
import sys
import time
import traceback

# All solvers compared here are single-threaded; a multi-threaded OpenBLAS was
# measured to make small BLAS calls (pyamg coarse solves, SuperLU panels, dense
# matmul) 3-60x slower and erratic on the 2-vCPU benchmark machine.  Pin BLAS to
# one thread unless the caller explicitly set a value.  (Must precede numpy.)
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402
import scipy  # noqa: E402
import scipy.sparse as sp  # noqa: E402
import scipy.sparse.linalg as spla  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

try:
    import qdldl
except ImportError:  # pragma: no cover
    qdldl = None
try:
    import pyamg
except ImportError:  # pragma: no cover
    pyamg = None


# --------------------------------------------------------------------------
# problem construction
# --------------------------------------------------------------------------
def build_problem(n_f, rng, min_degree=6, anchor_k=10, block=True):
    t = {}
    t0 = time.perf_counter()
    P_free = rng.random((n_f, 3))
    P_anchor = np.array([[x, y, z] for x in (0.0, 1.0) for y in (0.0, 1.0)
                         for z in (0.0, 1.0)])
    n_a = P_anchor.shape[0]
    n = n_f + n_a
    P = np.vstack([P_free, P_anchor])
    r = (30.0 / (4.0 * math.pi * n_f)) ** (1.0 / 3.0)

    tree = cKDTree(P_free)
    pairs = tree.query_pairs(r, output_type="ndarray")
    edges = [pairs]
    # anchors -> 10 nearest free points
    _, nn = tree.query(P_anchor, k=anchor_k)
    edges.append(np.column_stack([nn.ravel(), np.repeat(np.arange(n_f, n), anchor_k)]))
    # degree fix-up
    deg = np.bincount(pairs.ravel(), minlength=n_f)
    low = np.flatnonzero(deg < min_degree)
    if low.size:
        _, nn = tree.query(P_free[low], k=min_degree + 1)
        nn = nn[:, 1:]
        edges.append(np.column_stack([np.repeat(low, min_degree), nn.ravel()]))
    E = np.vstack(edges)
    E = np.vstack([E, E[:, ::-1]])
    A = sp.csr_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(n, n))
    A.sum_duplicates()
    A.sort_indices()
    t["graph"] = time.perf_counter() - t0

    # null spaces, batched by degree
    t0 = time.perf_counter()
    indptr, indices = A.indptr, A.indices
    degs = np.diff(indptr)[:n_f]
    assert degs.min() >= 4, "every free node needs >= 4 neighbours"
    row_blocks_i, row_blocks_j, row_blocks_v = [], [], []
    n_rows = 0
    for d in np.unique(degs):
        nodes = np.flatnonzero(degs == d)
        nbr = indices[indptr[nodes][:, None] + np.arange(d)[None, :]]  # (m, d)
        Em = (P[nbr] - P[nodes][:, None, :]).transpose(0, 2, 1)     # (m, 3, d)
        _, _, Vt = np.linalg.svd(Em, full_matrices=True)              # (m, d, d)
        U = Vt[:, 3:, :]                                              # (m, d-3, d)
        m, q = len(nodes), d - 3
        rows = n_rows + np.arange(m * q).reshape(m, q)
        n_rows += m * q
        # centre entries
        row_blocks_i.append(rows.ravel())
        row_blocks_j.append(np.repeat(nodes, q))
        row_blocks_v.append(-U.sum(axis=2).ravel())
        # neighbour entries
        row_blocks_i.append(np.repeat(rows.ravel(), d))
        row_blocks_j.append(np.repeat(nbr, q, axis=0).ravel())
        row_blocks_v.append(U.ravel())
    t["nullspace"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    C = sp.csr_matrix((np.concatenate(row_blocks_v),
                       (np.concatenate(row_blocks_i), np.concatenate(row_blocks_j))),
                      shape=(n_rows, n))
    t["assemble_C"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    Kfull = (C.T @ C).tocsc()
    K = Kfull[:n_f, :n_f].tocsc()
    K.sort_indices()
    B = -(Kfull[:n_f, n_f:] @ P_anchor)
    t["K"] = time.perf_counter() - t0

    prob = dict(n_f=n_f, r=r, avg_deg=float(degs.mean()), min_deg=int(degs.min()),
                max_deg=int(degs.max()), C=C, K=K, B=np.ascontiguousarray(B),
                X_true=P_free, P_anchor=P_anchor, C_f=C[:, :n_f].tocsr(),
                C_a=C[:, n_f:].tocsr(), times=t)
    prob["model_resid"] = float(np.linalg.norm(K @ P_free - B) / np.linalg.norm(B))

    if block:
        t0 = time.perf_counter()
        R = n_rows
        G = rng.standard_normal((R, 3, 3))
        Wb = G @ G.transpose(0, 2, 1) / 3.0 + 0.1 * np.eye(3)
        W = sp.bsr_matrix((Wb, np.arange(R), np.arange(R + 1)), shape=(3 * R, 3 * R)).tocsr()
        C3 = sp.kron(C, sp.eye(3), format="csr")
        K3full = (C3.T @ (W @ C3)).tocsc()
        nf3 = 3 * n_f
        K3 = K3full[:nf3, :nf3].tocsc()
        K3.sort_indices()
        b3 = -(K3full[:nf3, nf3:] @ P_anchor.ravel())
        prob["K3"] = K3
        prob["b3"] = b3
        prob["x3_true"] = P_free.ravel().copy()
        t["block_K3"] = time.perf_counter() - t0
    return prob


# --------------------------------------------------------------------------
# methods (each returns dict with setup, solve, X, extra info)
# --------------------------------------------------------------------------
def _splu_nd(K, B):
    """optloc's choice: METIS nested dissection (pymetis), then SuperLU in symmetric mode."""
    from optloc.linalg import splu_spd
    from optloc.linalg.tolerances import ND_MIN

    t0 = time.perf_counter()
    lu = splu_spd(K) if K.shape[0] >= ND_MIN else None
    if lu is None:
        return _splu(K, B, "MMD_AT_PLUS_A", sym=True)
    t1 = time.perf_counter()
    X = lu.solve(B)
    t2 = time.perf_counter()
    return dict(setup=t1 - t0, solve=t2 - t1, X=X, info=f"nnz(L+U)={lu.L.nnz + lu.U.nnz:.3g}")


def _splu(K, B, permc, sym):
    kw = dict(permc_spec=permc)
    if sym:
        kw.update(diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
    t0 = time.perf_counter()
    lu = spla.splu(K, **kw)
    t1 = time.perf_counter()
    X = lu.solve(B)
    t2 = time.perf_counter()
    return dict(setup=t1 - t0, solve=t2 - t1, X=X,
                info=f"nnz(L+U)={lu.L.nnz + lu.U.nnz:.3g}")


def _spsolve(K, B):
    t0 = time.perf_counter()
    X = spla.spsolve(K, B)
    t1 = time.perf_counter()
    return dict(setup=0.0, solve=t1 - t0, X=X, info="factor+solve in 'solve'")


def _qdldl(K, B):
    t0 = time.perf_counter()
    Ku = sp.triu(K, format="csc")
    s = qdldl.Solver(Ku, upper=True)  # AMD ordering is applied internally
    t1 = time.perf_counter()
    if B.ndim == 1:
        X = s.solve(B)
    else:  # solve() accepts only a 1-D vector of length n
        X = np.column_stack([s.solve(np.ascontiguousarray(B[:, k]))
                             for k in range(B.shape[1])])
    t2 = time.perf_counter()
    return dict(setup=t1 - t0, solve=t2 - t1, X=X, _solver=s)


class _OutOfTime(Exception):
    pass


def _pcg_columns(K, B, M, maxiter, budget):
    """scipy cg (rtol=1e-12) column by column; stops at the time budget."""
    Bm = B.reshape(len(B), -1)
    X = np.zeros_like(Bm)
    its, flags = [], []
    Kc = K.tocsr()
    deadline = time.perf_counter() + budget
    for k in range(Bm.shape[1]):
        st = dict(n=0, x=None)

        def cb(xk, st=st):
            st["n"] += 1
            if time.perf_counter() > deadline:
                st["x"] = xk.copy()
                raise _OutOfTime
        try:
            X[:, k], flag = spla.cg(Kc, Bm[:, k], rtol=1e-12, atol=0.0, maxiter=maxiter,
                                    M=M, callback=cb)
        except _OutOfTime:
            X[:, k], flag = st["x"], "time"
        its.append(st["n"])
        flags.append(flag)
        if flag == "time":
            break
    return X.reshape(B.shape), its, flags


def _amg_cg(K, B, maxiter, budget, near_null=None, blocksize=None, evo=False):
    t0 = time.perf_counter()
    A = K.tobsr(blocksize=(blocksize, blocksize)) if blocksize else K.tocsr()
    kw = dict(strength="evolution", smooth="energy") if evo else {}
    ml = pyamg.smoothed_aggregation_solver(A, B=near_null, **kw)
    M = ml.aspreconditioner(cycle="V")
    t1 = time.perf_counter()
    X, its, flags = _pcg_columns(K, B, M, maxiter, budget - (t1 - t0))
    t2 = time.perf_counter()
    return dict(setup=t1 - t0, solve=t2 - t1, X=X, iters=its,
                info=f"levels={len(ml.levels)} op_cx={ml.operator_complexity():.2f}"
                     f" cg_flags={flags}")


def _jacobi_cg(K, B, maxiter, budget):
    t0 = time.perf_counter()
    dinv = 1.0 / K.diagonal()
    M = spla.LinearOperator(K.shape, matvec=lambda v: dinv * v.ravel(), dtype=float)
    t1 = time.perf_counter()
    X, its, flags = _pcg_columns(K, B, M, maxiter, budget)
    t2 = time.perf_counter()
    return dict(setup=t1 - t0, solve=t2 - t1, X=X, iters=its, info=f"cg_flags={flags}")


def _lsq(prob, which, maxiter):
    C_f, C_a, P_a = prob["C_f"], prob["C_a"], prob["P_anchor"]
    rhs = -(C_a @ P_a)
    t0 = time.perf_counter()
    X = np.zeros((C_f.shape[1], 3))
    its = []
    for k in range(3):
        if which == "lsqr":
            out = spla.lsqr(C_f, rhs[:, k], atol=1e-14, btol=1e-14, conlim=1e14,
                            iter_lim=maxiter)
            X[:, k], itn = out[0], out[2]
        else:
            out = spla.lsmr(C_f, rhs[:, k], atol=1e-14, btol=1e-14, conlim=1e14,
                            maxiter=maxiter)
            X[:, k], itn = out[0], out[2]
        its.append(int(itn))
    t1 = time.perf_counter()
    rr = np.linalg.norm(C_f @ X - rhs) / np.linalg.norm(rhs)
    return dict(setup=0.0, solve=t1 - t0, X=X, iters=its,
                info=f"rect resid ||C_f x + C_a p_a||/||C_a p_a||={rr:.1e}")


def _cond(prob):
    K = prob["K"]
    t0 = time.perf_counter()
    lmax = spla.eigsh(K, k=1, which="LA", return_eigenvectors=False, tol=1e-6)[0]
    lmin = spla.eigsh(K, k=1, sigma=0.0, which="LM", return_eigenvectors=False, tol=1e-6)[0]
    t1 = time.perf_counter()
    return dict(setup=0.0, solve=t1 - t0, X=None,
                info=f"lmin={lmin:.3e} lmax={lmax:.3e} cond2(K)={lmax / lmin:.3e}"
                     f" => cond2(C_f)~{math.sqrt(lmax / lmin):.3e}")


def run_method(prob, name, maxiter, budget):
    """Dispatch; returns (result dict, A, B, X_true) for accuracy evaluation."""
    K, B, Xt = prob["K"], prob["B"], prob["X_true"]
    blk = name.startswith("block:")
    if blk:
        K, B, Xt = prob["K3"], prob["b3"], prob["x3_true"]
        name = name[len("block:"):]
    if name == "splu_ND_sym":
        res = _splu_nd(K, B)
    elif name.startswith("splu_"):
        _, permc, *rest = name.split("_", 2)
        permc = {"COLAMD": "COLAMD", "MMD": "MMD_AT_PLUS_A"}[permc]
        res = _splu(K, B, permc, sym=bool(rest and rest[0] == "sym"))
    elif name == "spsolve":
        res = _spsolve(K, B)
    elif name == "qdldl":
        res = _qdldl(K, B)
    elif name in ("amg_cg", "amg_cg_evo"):
        evo = name == "amg_cg_evo"
        if blk:  # node-wise aggregation, 3 rigid translations as near-null space
            nn = np.kron(np.ones((K.shape[0] // 3, 1)), np.eye(3))
            res = _amg_cg(K, B, maxiter, budget, near_null=nn, blocksize=3, evo=evo)
        else:
            res = _amg_cg(K, B, maxiter, budget, evo=evo)
    elif name == "cg_jacobi":
        res = _jacobi_cg(K, B, maxiter, budget)
    elif name in ("lsqr", "lsmr"):
        res = _lsq(prob, name, maxiter)
    elif name == "cond_eigsh":
        res = _cond(prob)
    else:
        raise ValueError(name)
    return res, K, B, Xt


# --------------------------------------------------------------------------
# child-process harness
# --------------------------------------------------------------------------
_PROB = None  # set in the parent before fork


def _status_kb(key):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    return -1


def _malloc_trim():
    """Return free heap pages inherited from the parent to the OS, so that the
    child's allocations show up in VmHWM instead of silently reusing them."""
    try:
        import ctypes
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except Exception:  # noqa: BLE001
        pass


def _child(conn, name, maxiter, mem_gib, budget):
    try:
        import gc
        gc.collect()
        _malloc_trim()
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")  # reset VmHWM to current RSS
        except OSError:
            pass
        vm = _status_kb("VmSize") * 1024
        lim = int(vm + mem_gib * 2 ** 30)
        resource.setrlimit(resource.RLIMIT_AS, (lim, lim))
        rss0 = _status_kb("VmRSS")
        res, K, B, Xt = run_method(_PROB, name, maxiter, budget)
        peak_mb = (_status_kb("VmHWM") - rss0) / 1024.0
        out = dict(name=name, setup=res["setup"], solve=res["solve"], peak_mb=peak_mb,
                   iters=res.get("iters"), info=res.get("info", ""))
        if "_solver" in res:  # qdldl fill, measured after the peak reading
            L, _, _ = res["_solver"].factors()
            out["info"] = f"nnz(L)={L.nnz:.3g}"
        X = res["X"]
        if X is not None:
            out["resid"] = float(np.linalg.norm(K @ X - B) / np.linalg.norm(B))
            out["relerr"] = float(np.linalg.norm(X - Xt) / np.linalg.norm(Xt))
        conn.send(out)
    except MemoryError:
        conn.send(dict(name=name, error=f"MemoryError (> {mem_gib} GiB)"))
    except Exception as e:  # noqa: BLE001
        conn.send(dict(name=name, error=f"{type(e).__name__}: {e}",
                       tb=traceback.format_exc()[-800:]))
    finally:
        conn.close()


def run_isolated(name, maxiter, timeout, mem_gib):
    ctx = mp.get_context("fork")
    parent, child = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_child, args=(child, name, maxiter, mem_gib, 0.9 * timeout))
    t0 = time.perf_counter()
    p.start()
    child.close()
    out = None
    if parent.poll(timeout):
        try:
            out = parent.recv()
        except EOFError:
            out = None
    wall = time.perf_counter() - t0
    if out is None:
        if p.is_alive():
            p.kill()
            out = dict(name=name, error=f"killed after timeout {timeout:.0f}s")
        else:
            out = dict(name=name, error=f"child died (exit {p.exitcode}); likely OOM")
    p.join()
    out["wall"] = wall
    return out


# --------------------------------------------------------------------------
def machine_notes():
    cpu = "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return dict(nproc=os.cpu_count(), cpu=cpu, python=platform.python_version(),
                numpy=np.__version__, scipy=scipy.__version__,
                qdldl=_dist_version("qdldl"), pyamg=_dist_version("pyamg"),
                blas=_blas_info(),
                OPENBLAS_NUM_THREADS=os.environ.get("OPENBLAS_NUM_THREADS"))


def _dist_version(name):
    try:
        from importlib.metadata import version
        return version(name)
    except Exception:  # noqa: BLE001
        return None


def _blas_info():
    try:
        cfg = np.show_config(mode="dicts")
        b = cfg["Build Dependencies"]["blas"]
        return f"{b.get('name')} {b.get('version', '')}"
    except Exception:  # noqa: BLE001
        return "?"


def fmt(x, spec):
    return "-" if x is None else format(x, spec)


DIRECT = ("splu_", "spsolve", "qdldl")


def _is_direct(name):
    return name.split(":")[-1].startswith(DIRECT)


def main(argv=None):  # noqa: C901 - one flag per factorization option
    global _PROB
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per method")
    ap.add_argument("--mem-gib", type=float, default=8.0, help="extra memory per method")
    ap.add_argument("--min-degree", type=int, default=6)
    ap.add_argument("--cg-maxiter", type=int, default=5000)
    ap.add_argument("--jacobi-maxiter", type=int, default=50000)
    ap.add_argument("--jacobi-max-size", type=int, default=10000)
    ap.add_argument("--lsq-maxiter", type=int, default=20000)
    ap.add_argument("--lsq-max-size", type=int, default=10000)
    ap.add_argument("--block-max-size", type=int, default=100000,
                    help="largest n_f for the 3n x 3n block variant")
    ap.add_argument("--time-exponent", type=float, default=2.5,
                    help="direct methods: skip if t_prev*(n/n_prev)**e > timeout")
    ap.add_argument("--iter-time-exponent", type=float, default=1.5,
                    help="iterative methods: skip if t_prev*(n/n_prev)**e > timeout")
    ap.add_argument("--mem-exponent", type=float, default=4.0 / 3.0,
                    help="direct methods: skip if peak_prev*(n/n_prev)**e > mem-gib "
                         "(3-D fill ~ n^(4/3); the hard cap is RLIMIT_AS anyway)")
    ap.add_argument("--force", action="store_true", help="never skip by projection")
    ap.add_argument("--methods", nargs="*", default=None, help="restrict to these")
    ap.add_argument("--json", default=None, help="write all results to this file")
    args = ap.parse_args(argv)

    notes = machine_notes()
    print("# machine:", json.dumps(notes), flush=True)
    print("# args:", json.dumps(vars(args)), flush=True)
    print("| n_f | method | setup s | solve s | peak MB | rel resid | rel err | iters | info |")
    print("|---|---|---|---|---|---|---|---|---|", flush=True)
    rng = np.random.default_rng(args.seed)
    all_rows = []
    prev = {}  # method -> (n_f, seconds, peak_mb) or (n_f, None, None) if it failed
    t_start = time.perf_counter()
    for n_f in args.sizes:
        t0 = time.perf_counter()
        prob = build_problem(n_f, rng, min_degree=args.min_degree,
                             block=n_f <= args.block_max_size)
        tb = time.perf_counter() - t0
        K, C = prob["K"], prob["C"]
        hdr = dict(n_f=n_f, r=prob["r"], avg_deg=prob["avg_deg"], min_deg=prob["min_deg"],
                   max_deg=prob["max_deg"], C_shape=list(C.shape), C_nnz=int(C.nnz),
                   K_nnz=int(K.nnz), model_resid=prob["model_resid"], build_total=tb,
                   **{"t_" + k: v for k, v in prob["times"].items()})
        if "K3" in prob:
            hdr["K3_n"] = int(prob["K3"].shape[0])
            hdr["K3_nnz"] = int(prob["K3"].nnz)
        print("## build:", json.dumps(hdr), flush=True)
        if "K3" not in prob:
            print(f"## block (3n x 3n) variant skipped at n_f={n_f} > --block-max-size="
                  f"{args.block_max_size}", flush=True)
        _PROB = prob

        methods = ["splu_COLAMD", "splu_COLAMD_sym", "splu_MMD", "splu_MMD_sym", "splu_ND_sym",
                   "spsolve", "qdldl", "amg_cg", "amg_cg_evo"]
        if n_f <= args.jacobi_max_size:
            methods += ["cg_jacobi"]
        if n_f <= args.lsq_max_size:
            methods += ["lsqr", "lsmr", "cond_eigsh"]
        if "K3" in prob:
            methods += ["block:splu_MMD_sym", "block:splu_COLAMD", "block:qdldl",
                        "block:amg_cg", "block:amg_cg_evo"]
        if args.methods:
            methods = [m for m in methods if m in args.methods]
        results = []
        for name in methods:
            skip = None
            if name in prev and not args.force:
                n0, t_prev, m_prev = prev[name]
                if t_prev is None:
                    skip = f"skipped: failed/timed out at n_f={n0}"
                else:
                    ratio = n_f / n0
                    e_t = args.time_exponent if _is_direct(name) else args.iter_time_exponent
                    e_m = args.mem_exponent if _is_direct(name) else 1.0
                    t_proj = t_prev * ratio ** e_t
                    m_proj = m_prev * ratio ** e_m / 1024.0
                    if t_proj > args.timeout or m_proj > args.mem_gib:
                        skip = (f"skipped: projected {t_proj:.0f} s / {m_proj:.1f} GiB "
                                f"from n_f={n0}")
            if skip:
                out = dict(name=name, error=skip)
            else:
                if name == "cg_jacobi":
                    mi = args.jacobi_maxiter
                elif "amg" in name:
                    mi = args.cg_maxiter
                else:
                    mi = args.lsq_maxiter
                out = run_isolated(name, mi, args.timeout, args.mem_gib)
                if "error" in out:
                    prev[name] = (n_f, None, None)
                else:
                    prev[name] = (n_f, out["setup"] + out["solve"], max(out["peak_mb"], 1.0))
            out["n_f"] = n_f
            results.append(out)
            if "error" in out:
                print(f"| {n_f} | {name} | - | - | - | - | - | - | {out['error']} |", flush=True)
            else:
                its = out.get("iters")
                print(f"| {n_f} | {name} | {out['setup']:.3f} | {out['solve']:.3f} | "
                      f"{out['peak_mb']:.0f} | {fmt(out.get('resid'), '.1e')} | "
                      f"{fmt(out.get('relerr'), '.1e')} | {its if its else '-'} | "
                      f"{out['info']} |", flush=True)
        all_rows.append(dict(build=hdr, results=results))
        _PROB = None
        del prob
    print(f"# total wall time {time.perf_counter() - t_start:.0f} s", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(machine=notes, args=vars(args), sizes=all_rows), f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Null space of a large PSD matrix from one shifted, unpivoted ``LDL^T`` factorization.

For a positive semidefinite ``A = L D L^T`` (no pivoting, which is defined
for PSD matrices) ``Null(A) = L^{-T} span{e_k : d_k = 0}``: every zero pivot
gives one null vector ``v_k = L^{-T} e_k``, supported on the elimination-tree
descendants of ``k`` (local defects give vectors on a handful of unknowns).
In floating point the pivots of null directions are rounding noise, so:

1. factor ``F = A + delta I`` with ``delta = SHIFT * rtol * ||A||_1`` (far
   below the tolerance, so it only keeps the factorization defined);
2. take every pivot ``d_k <= CANDIDATE_TOL * ||A||_1`` as a candidate and
   compute ``v_k`` -- by a sparse triangular solve restricted to its
   descendants when they are few, else by the SuperLU solve
   ``v_k = F^{-1} (d_k L e_k)``;
3. keep ``v_k`` when its Rayleigh quotient ``v^T A v / v^T v = d_k / ||v_k||^2
   - delta`` (exact from the factors) is ``<= rtol * ||A||_1``.  A pivot alone
   misses spread-out modes: their pivot carries the rounding of a long
   elimination, but ``||v_k||`` is large.

The kept unknowns ("pins") leave ``A`` nonsingular once removed (its factor
is ``L`` with those rows and columns deleted), which the caller verifies by
refactoring; if that test fails, the caller falls back to iterative pinning.
One factorization and a few cheap local solves replace the Schur complement
on the pins, which needed two solves per pin.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph

from ..solvers._singular import splu_spd

__all__ = ["pivot_nullspace", "refine_and_orthonormalize", "orthonormal_pieces", "CANDIDATE_TOL", "SHIFT", "LOCAL_LIMIT"]

#: Pivots up to this fraction of ``||A||_1`` are candidates for null directions.
CANDIDATE_TOL = 1e-5
#: Shift of the factored matrix, as a fraction of the rank threshold.
SHIFT = 1e-3
#: Candidates whose null vector has more unknowns than this use the SuperLU solve.
LOCAL_LIMIT = 400
#: Entries below this fraction of a vector's largest are dropped from its support.
SUPPORT_TOL = 1e-14
_CHUNK = 128


def pivot_nullspace(a: sp.spmatrix, rtol: float, norm1: float) -> dict:
    """Orthonormal null vectors of the PSD matrix ``a`` and the unknowns to pin.

    Parameters
    ----------
    a : sparse matrix
        Symmetric positive semidefinite, every unknown touched (positive diagonal).
    rtol : float
        Eigenvalues ``<= rtol * norm1`` count as zero.
    norm1 : float
        ``||a||_1``.

    Returns
    -------
    dict
        ``vectors``: list of ``(unknowns, values)``, unit null vectors on
        their supports (independent, not orthogonal: see
        :func:`refine_and_orthonormalize`); ``pins``: one unknown per null
        vector (removing them leaves ``a`` nonsingular in exact arithmetic);
        ``rayleigh_max``: the largest Rayleigh quotient kept (relative to
        ``norm1``); ``candidates``, ``spread``: counts.

    Examples
    --------
    >>> a = sp.csc_matrix(np.array([[1.0, -1, 0], [-1, 1, 0], [0, 0, 2]]))
    >>> out = pivot_nullspace(a, 1e-10, 2.0)
    >>> out["pins"].size, np.round(np.abs(out["vectors"][0][1]), 6).tolist()
    (1, [0.707107, 0.707107])
    """
    n = a.shape[0]
    thr = rtol * norm1
    delta = SHIFT * thr
    lu = splu_spd(a + delta * sp.identity(n, format="csc"))
    d = lu.U.diagonal()
    unknown_at = np.argsort(lu.perm_c)  # elimination position -> unknown
    row_at = np.argsort(lu.perm_r)
    cand = np.flatnonzero(np.abs(d) <= CANDIDATE_TOL * norm1)
    out = {"vectors": [], "pins": np.zeros(0, np.int64), "rayleigh_max": 0.0,
           "candidates": int(cand.size), "spread": 0}
    if not cand.size:
        return out
    lcsr = lu.L.tocsr()
    vectors, far = [], []
    for k in cand.tolist():
        reach = _descendants(lcsr, k, LOCAL_LIMIT)
        if reach is None:
            far.append(k)
            continue
        sub = lcsr[reach][:, reach].toarray()  # unit lower triangular on the reach set
        rhs = (reach == k).astype(float)
        vectors.append((k, reach, la.solve_triangular(sub, rhs, lower=True, trans="T", unit_diagonal=True)))
    if far:
        lcsc = lu.L.tocsc()
        for lo in range(0, len(far), _CHUNK):
            ks = np.asarray(far[lo:lo + _CHUNK])
            rhs = np.zeros((n, ks.size))
            cols = lcsc[:, ks] @ sp.diags(d[ks])
            # F = Pr^T L U Pc^T and U = D L^T: with Pr b = d_k L e_k the solve returns
            # x = Pc v, where L^T v = e_k
            rhs[row_at[cols.indices], np.repeat(np.arange(ks.size), np.diff(cols.indptr))] = cols.data
            v = lu.solve(rhs)[unknown_at]  # back to elimination positions, where v_k[k] = 1
            for c, k in enumerate(ks.tolist()):
                col = v[:, c]
                rows = np.flatnonzero(np.abs(col) > SUPPORT_TOL * np.abs(col).max())
                vectors.append((k, rows, col[rows]))
        out["spread"] = len(far)
    ray = np.array([d[k] / np.dot(v, v) - delta for k, _, v in vectors])
    keep = ray <= thr
    kept = [(k, unknown_at[rows], v) for (k, rows, v), ok in zip(vectors, keep) if ok]
    if not kept:
        return out
    out["rayleigh_max"] = float(ray[keep].max() / norm1)
    out["pins"] = unknown_at[[k for k, _, _ in kept]]
    out["vectors"] = [(r, v / np.linalg.norm(v)) for _, r, v in kept]
    return out


def refine_and_orthonormalize(a: sp.spmatrix, out: dict, solve, keep: np.ndarray, gap: float,
                              accuracy: float, threshold: float) -> list:
    """Exact null vectors where the shifted ones are not accurate enough, then an orthonormal basis.

    A unit vector ``v`` with residual ``||A v||`` lies within ``||A v|| / gap``
    of the null space (``gap``: a lower bound on the smallest non-null
    eigenvalue, e.g. ``lambda_min`` of ``A`` with the pins removed, by
    interlacing).  Vectors above ``accuracy`` are replaced by the exact null
    vector with the same pin coordinates, ``(-A_SS^{-1} A_SP v_P, v_P)``
    (``solve`` applies ``A_SS^{-1}``; ``keep`` are the unknowns ``S``); the
    shift otherwise truncates the small far-reaching tails that decide
    whether distant nodes move.  Vectors whose residual then exceeds
    ``threshold`` are dropped and their pins listed in ``out["dropped_pins"]``.
    """
    n = a.shape[0]
    a = a.tocsc()
    pins = out["pins"]
    vecs = out["vectors"]
    res = np.array([np.linalg.norm(a[:, r] @ v) for r, v in vecs])
    bad = np.flatnonzero(res > accuracy * max(gap, 1e-300))
    if bad.size:
        pos = np.full(n, -1)
        pos[pins] = np.arange(pins.size)
        a_sp = a[keep][:, pins].tocsc()
        for lo in range(0, bad.size, _CHUNK):
            idx = bad[lo:lo + _CHUNK]
            vp = np.zeros((pins.size, idx.size))
            for c, j in enumerate(idx):
                r, v = vecs[j]
                on = pos[r] >= 0
                vp[pos[r[on]], c] = v[on]
            vs = -solve(a_sp @ vp)
            for c, j in enumerate(idx):
                full = np.zeros(n)
                full[keep] = vs[:, c]
                full[pins] = vp[:, c]
                rows = np.flatnonzero(np.abs(full) > SUPPORT_TOL * np.abs(full).max())
                vecs[j] = (rows, full[rows] / np.linalg.norm(full[rows]))
    out["refined"] = int(bad.size)
    # a vector whose Rayleigh quotient passed but which is not null after all
    # (its pin parametrizes a small non-null direction) is dropped, with its pin
    res = np.array([np.linalg.norm(a[:, r] @ v) for r, v in vecs])
    out["null"] = res <= threshold
    out["dropped_pins"] = pins[~out["null"]]
    return orthonormal_pieces(out, n)


def orthonormal_pieces(out: dict, n: int, *, every: bool = False) -> list:
    """Orthonormal pieces of the vectors marked null (``every``: of all vectors)."""
    null = np.ones(len(out["vectors"]), bool) if every else out.get("null", np.ones(len(out["vectors"]), bool))
    return _orthonormal_pieces([(None, r, v) for (r, v), ok in zip(out["vectors"], null) if ok], n)


def _descendants(lcsr: sp.csr_matrix, k: int, limit: int) -> np.ndarray | None:
    """Positions ``j <= k`` reachable from ``k`` through ``L[i, j] != 0`` (the support of ``L^{-T} e_k``)."""
    seen = np.array([k])
    frontier = seen
    while frontier.size:
        starts, stops = lcsr.indptr[frontier], lcsr.indptr[frontier + 1]
        nxt = np.concatenate([lcsr.indices[s:e] for s, e in zip(starts, stops)]) if frontier.size else frontier
        nxt = np.setdiff1d(nxt, seen)
        if seen.size + nxt.size > limit:
            return None
        seen = np.union1d(seen, nxt)
        frontier = nxt
    return seen


def _orthonormal_pieces(kept: list, n: int) -> list:
    """Orthonormal basis of the kept vectors, grouped by overlapping support.

    Vectors with small supports are orthonormalized within their groups; the
    large ones are made orthogonal to those groups and then to each other, so
    no dense array wider than the number of large vectors is formed.
    """
    small = [(r, v) for _, r, v in kept if r.size <= LOCAL_LIMIT]
    large = [(r, v) for _, r, v in kept if r.size > LOCAL_LIMIT]
    pieces = []
    if small:
        rows = np.concatenate([r for r, _ in small])
        cols = np.repeat(np.arange(len(small)), [r.size for r, _ in small])
        inc = sp.csr_matrix((np.ones(rows.size), (cols, rows)), shape=(len(small), n))
        ncomp, comp = csgraph.connected_components(inc @ inc.T, directed=False)
        for g in range(ncomp):
            members = np.flatnonzero(comp == g)
            support = np.unique(np.concatenate([small[m][0] for m in members]))
            block = np.zeros((support.size, members.size))
            for c, m in enumerate(members):
                block[np.searchsorted(support, small[m][0]), c] = small[m][1]
            pieces.append((support, la.qr(block, mode="economic")[0]))
    if large:
        dense = np.zeros((n, len(large)))
        for c, (r, v) in enumerate(large):
            dense[r, c] = v
        dense /= np.linalg.norm(dense, axis=0)
        for _ in range(2):  # twice is enough for orthogonality to working precision
            for support, q in pieces:
                dense[support] -= q @ (q.T @ dense[support])
        q = la.qr(dense, mode="economic")[0]
        rows = np.flatnonzero(np.abs(q).max(axis=1) > SUPPORT_TOL)
        pieces.append((rows, q[rows]))
    return pieces

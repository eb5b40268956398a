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

from .._utils.checks import matrix_norm1
from .factor import splu_spd
from .tolerances import LOCAL_GROUP_LIMIT

__all__ = ["pivot_nullspace", "refine_and_orthonormalize", "CANDIDATE_TOL", "SHIFT", "LOCAL_LIMIT"]

#: Pivots up to this fraction of ``||A||_1`` are candidates for null directions.
CANDIDATE_TOL = 1e-5
#: Shift of the factored matrix, as a fraction of the rank threshold.
SHIFT = 1e-3
#: Candidates whose null vector has more unknowns than this use the SuperLU solve.
LOCAL_LIMIT = 400
#: Entries below this fraction of a vector's largest are dropped from its support.
SUPPORT_TOL = 1e-14
_CHUNK = 128
#: Largest tail (per unknown) the exact refinement may add to the local null vectors; a
#: tenth of NODE_TOL, so no node verdict depends on leaving the tails out.
TAIL_TOL = 1e-7
#: Tails within this factor of their rounding level are not determined in floating point.
NOISE_FACTOR = 10.0
#: Local null eigenvalues must be at rounding level, below this fraction of ``||A||_1``
#: (about 50 eps; exact local defects give 1e-19..1e-17).  A small but non-zero one
#: belongs to a near-null direction whose eigenvector has tails far away: decided globally.
LOCAL_EXACT = 1e-14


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

    Local vectors first: the candidates whose supports overlap form groups,
    and a group whose union support ``U`` is small is replaced by the null
    space of the dense ``A[U, U]`` when that has exactly one eigenvalue per
    member at rounding level (``<= LOCAL_EXACT * ||A||_1``) and the next one
    above ``threshold``.  ``A`` is PSD, so a vector on ``U`` with
    ``x^T A[U, U] x = 0`` is a null vector of ``A``; its accuracy depends on
    the gap of ``A[U, U]`` only, not on soft modes elsewhere in the network,
    along which a global solve would spread its rounding.  A local vector may
    still belong to a null direction with a tail far away (a small genuine
    eigenvalue coupled to a soft mode): :func:`_tail_probe` estimates the
    tails all exact refinements would add, and when they are above
    :data:`TAIL_TOL` and above rounding, every vector is refined globally.

    The other vectors (spread ones, and groups that fail the test): a unit
    ``v`` with residual ``||A v||`` lies within ``||A v|| / gap`` of the null
    space (``gap``: a lower bound on the smallest non-null eigenvalue, e.g.
    ``lambda_min`` of ``A`` with the pins removed, by interlacing).  Those
    above ``accuracy`` are replaced by the exact null vector with the same
    pin coordinates, ``(-A_SS^{-1} A_SP v_P, v_P)`` (``solve`` applies
    ``A_SS^{-1}``; ``keep`` are the unknowns ``S``); the shift otherwise
    truncates the small far-reaching tails that decide whether distant nodes
    move.  Vectors whose Rayleigh quotient ``v^T A v`` then exceeds
    ``threshold`` are dropped and their pins listed in ``out["dropped_pins"]``,
    and so are the pins of directions a Rayleigh-Ritz step on each piece finds
    above ``threshold`` (nearly dependent candidates); ``out["ritz_max"]`` is
    the largest Ritz value kept.
    """
    n = a.shape[0]
    a = a.tocsc()
    pins = out["pins"]
    vecs = out["vectors"]
    norm1 = matrix_norm1(a)
    pieces, local = _local_pieces(a, vecs, n, threshold, norm1)
    if pieces and keep.size:
        real, noise = _tail_probe(a, pieces, solve, keep, n, norm1)
        out["tail_probe"] = (real, noise)
        if real > max(TAIL_TOL, NOISE_FACTOR * noise):  # real tails: refine them all through the pins
            pieces, local = [], np.zeros(len(vecs), bool)
    glob = np.flatnonzero(~local)
    res, ray = _residuals(a, [vecs[j] for j in glob], n)
    refine = res > accuracy * max(gap, 1e-300)
    bad = glob[refine]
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
    out["local"] = int(local.sum())
    # a vector whose shifted Rayleigh quotient passed but which is not null after all (its
    # pin parametrizes a small non-null direction) is dropped, with its pin.  The test is
    # the exact Rayleigh quotient, as for every other rank decision: the residual of the
    # vector with its pin fixed is the quotient over the pin's (possibly small) coordinate
    if bad.size:  # only the refined vectors changed
        ray[refine] = _residuals(a, [vecs[j] for j in bad], n)[1]
    null = local.copy()
    null[glob] = ray <= threshold
    out["null"] = null
    rest = np.flatnonzero(null & ~local)
    pieces = _orthonormal_pieces([vecs[j] for j in rest], n, pieces, rest)
    # each vector passing does not make their span null: nearly dependent candidates leave a
    # small non-null component that orthonormalization blows up.  Rayleigh-Ritz per piece
    # keeps the null part, and the pins where it is best conditioned; the others are dropped
    final, drop, out["ritz_max"] = [], [pins[~null]], 0.0
    for support, q, members in pieces:
        w, c = la.eigh(q.T @ (a[support][:, support] @ q))
        ok = w <= threshold
        out["ritz_max"] = float(max([out["ritz_max"], *w[ok]]))
        if not ok.all():
            q = q @ c[:, ok]
            inside = np.flatnonzero(np.isin(pins[members], support))
            if inside.size < ok.sum():  # pins trimmed from the support: no safe choice here
                out["ritz_failed"] = True
            at = np.searchsorted(support, pins[members[inside]])
            order = la.qr(q[at].T, pivoting=True, mode="economic")[2] if ok.any() and inside.size else []
            drop.append(pins[members[np.setdiff1d(np.arange(members.size), inside[order[:ok.sum()]])]])
        if q.shape[1]:
            final.append((support, q))
    out["dropped_pins"] = np.concatenate(drop)
    return final


def _residuals(a: sp.csc_matrix, vecs: list, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``||A v||`` and ``v^T A v`` for each unit ``(unknowns, values)`` vector, by one sparse product."""
    if not vecs:
        return np.zeros(0), np.zeros(0)
    rows = np.concatenate([r for r, _ in vecs])
    cols = np.repeat(np.arange(len(vecs)), [r.size for r, _ in vecs])
    v = sp.csc_matrix((np.concatenate([x for _, x in vecs]), (rows, cols)), shape=(n, len(vecs)))
    av = (a @ v).tocsc()
    return (np.sqrt(np.asarray(av.multiply(av).sum(axis=0)).ravel()),
            np.asarray(av.multiply(v).sum(axis=0)).ravel())


def _groups(vecs: list, n: int, which: np.ndarray) -> list:
    """Indices ``which`` grouped by overlapping supports (connected components)."""
    if not which.size:
        return []
    rows = np.concatenate([vecs[j][0] for j in which])
    cols = np.repeat(np.arange(which.size), [vecs[j][0].size for j in which])
    inc = sp.csr_matrix((np.ones(rows.size), (cols, rows)), shape=(which.size, n))
    ncomp, comp = csgraph.connected_components(inc @ inc.T, directed=False)
    order = np.argsort(comp, kind="stable")
    bounds = np.searchsorted(comp[order], np.arange(ncomp + 1))
    return [which[order[bounds[g]:bounds[g + 1]]] for g in range(ncomp)]


def _local_pieces(a: sp.csc_matrix, vecs: list, n: int, threshold: float, norm1: float) -> tuple[list, np.ndarray]:
    """Orthonormal null bases of the groups of small vectors that pass the local test."""
    local = np.zeros(len(vecs), bool)
    small = np.flatnonzero(np.array([r.size <= LOCAL_LIMIT for r, _ in vecs], bool))
    pieces = []
    for members in _groups(vecs, n, small):
        support = np.unique(np.concatenate([vecs[j][0] for j in members]))
        if support.size > LOCAL_GROUP_LIMIT:
            continue
        w, u = la.eigh(a[support][:, support].toarray())  # at most LOCAL_GROUP_LIMIT square
        k = members.size
        if w[k - 1] > min(threshold, LOCAL_EXACT * norm1) or (w.size > k and w[k] <= threshold):
            continue  # a near-null or a missed direction: decided globally
        basis = u[:, :k]
        proj = [np.linalg.norm(basis[np.searchsorted(support, vecs[j][0])].T @ vecs[j][1]) for j in members]
        if min(proj) < 0.99:  # the candidates do not lie in this null space
            continue
        pieces.append((support, basis, members))
        local[members] = True
    return pieces, local


def _tail_probe(a: sp.csc_matrix, pieces: list, solve, keep: np.ndarray, n: int, norm1: float,
                probes: int = 8) -> tuple[float, float]:
    """Largest tail the exact refinement would add to the local null vectors, and its rounding level.

    The exact null vector with the pin coordinates of ``q`` differs from it by
    ``-A_SS^{-1} (A q)_S``: a local vector whose small residual couples to a
    soft mode elsewhere has a tail over that mode.  Random-sign sums of all
    local residuals, solved with the pinned factorization, estimate
    ``sqrt(sum_q tail_q^2)`` per unknown (the change of the null basis' norm
    there) with ``probes`` solves instead of one per vector.  The same solve
    of residuals of the size of rounding (``eps ||A||_1`` on the same rows)
    gives the level below which tails are not determined in floating point.
    """
    rows = np.concatenate([sup.repeat(q.shape[1]) for sup, q, _ in pieces])
    cols = np.concatenate([np.tile(np.arange(q.shape[1]), sup.size) for sup, q, _ in pieces])
    offsets = np.cumsum([0] + [q.shape[1] for _, q, _ in pieces])
    cols = cols + np.repeat(offsets[:-1], [q.size for _, q, _ in pieces])
    vals = np.concatenate([q.ravel() for _, q, _ in pieces])
    qmat = sp.csc_matrix((vals, (rows, cols)), shape=(n, offsets[-1]))
    rng = np.random.default_rng(0)  # fixed: reproducible verdicts
    res = (a @ qmat) @ rng.choice([-1.0, 1.0], size=(offsets[-1], probes))
    touched = np.abs(res).max(axis=1) > 0
    eps = np.zeros_like(res)
    eps[touched] = rng.choice([-1.0, 1.0], size=(int(touched.sum()), probes)) * np.finfo(float).eps * norm1
    t = solve(np.hstack([res[keep], eps[keep]]))
    level = np.sqrt((t**2).reshape(t.shape[0], 2, probes).mean(axis=2))
    return float(level[:, 0].max()), float(level[:, 1].max())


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


def _orthonormal_pieces(vecs: list, n: int, pieces: list, ids: np.ndarray) -> list:
    """Orthonormal basis of ``pieces`` (orthonormal, disjoint supports) and the vectors ``vecs``.

    Pieces are ``(support, basis, members)``, ``members`` the ``ids`` of the
    vectors whose span they are (one pin each).

    Vectors with small supports are orthonormalized within their groups of
    overlapping support; the large ones are made orthogonal to all those
    pieces and then to each other, so no dense array wider than the number
    of large vectors is formed.
    """
    pieces = list(pieces)
    taken = np.zeros(n, bool)
    for support, _, _ in pieces:
        taken[support] = True
    # a small vector that meets a given piece is treated as large, so it is made orthogonal to it
    is_small = np.array([r.size <= LOCAL_LIMIT and not taken[r].any() for r, _ in vecs], bool)
    small = np.flatnonzero(is_small)
    big = np.flatnonzero(~is_small)
    large = [vecs[j] for j in big]
    for members in _groups(vecs, n, small):
        support = np.unique(np.concatenate([vecs[m][0] for m in members]))
        block = np.zeros((support.size, members.size))
        for c, m in enumerate(members):
            block[np.searchsorted(support, vecs[m][0]), c] = vecs[m][1]
        pieces.append((support, la.qr(block, mode="economic")[0], ids[members]))
    if large:
        dense = np.zeros((n, len(large)))
        for c, (r, v) in enumerate(large):
            dense[r, c] = v
        dense /= np.linalg.norm(dense, axis=0)
        for _ in range(2):  # twice is enough for orthogonality to working precision
            for support, q, _ in pieces:
                dense[support] -= q @ (q.T @ dense[support])
        q = la.qr(dense, mode="economic")[0]
        rows = np.flatnonzero(np.abs(q).max(axis=1) > SUPPORT_TOL)
        pieces.append((rows, q[rows], ids[big]))
    return pieces

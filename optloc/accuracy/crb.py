"""Cramér-Rao bound per node and for the network, by selected inversion of the sparse information.

The information on the free positions ``S`` (frames eliminated,
:mod:`optloc.accuracy.fisher`) is sparse but its inverse is dense, so the
3 x 3 diagonal blocks of ``S^{-1}`` come from the **Takahashi recurrences**
on a sparse Cholesky factor ``S = L L^T`` (a multifrontal supernodal
Cholesky of this module: METIS nested dissection of the graph of the nodes,
relaxed supernodes, dense LAPACK/BLAS kernels on each front):
``Z = S^{-1}`` is computed only on the pattern of ``L + L^T``, supernode by
supernode from the last, with dense blocks

    Z_SJ = -Z_SS L_SJ L_JJ^{-1},
    Z_JJ = L_JJ^{-T} L_JJ^{-1} - (L_SJ L_JJ^{-1})^T Z_SJ,

where ``J`` is a fundamental supernode and ``S`` the rows below it (the
front).  ``Z_SS`` is a sub-block of the parent's front, kept until its last
child is done.  The cost is about that of the factorization; nothing of
size n x n is formed.

Undetermined nodes.  When the measurements leave some free nodes
undetermined (:mod:`optloc.accuracy.identifiability`), ``S`` is singular.
The positions of the determined nodes are still estimable: one coordinate
per null direction is fixed (a gauge that changes nothing the measurements
see, chosen where the null basis is well conditioned), which leaves their
bound unchanged, and the undetermined nodes get an infinite bound.

Noise-free data (every sigma 0): the bound is zero for every determined
node (``exact`` is True) and infinite for the others.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph

from .._utils.checks import matrix_norm1
from ..data_types import ArrayLike
from ..exceptions import SolverError
from ..linalg.factor import metis_nested_dissection
from ..linalg.nullspace import NullSpace, psd_null, qr_pins
from ..linalg.tolerances import NODE_TOL, RANK_RTOL
from ..measurements import Measurements
from .fisher import EXACT_WEIGHT, FisherInformation, fisher_information

__all__ = ["CramerRaoBound", "crb", "selected_inverse_blocks"]

#: Relative size of the entries that make each requested block structurally dense.
_STRUCTURAL = 1e-100


@dataclass
class CramerRaoBound:
    """Per-node Cramér-Rao bound.

    Attributes
    ----------
    free : numpy.ndarray
        Free node indices.
    covariance : numpy.ndarray
        ``(n_f, 3, 3)`` lower bound on the covariance of any unbiased
        estimate of each free node (inf for undetermined nodes).
    determined : numpy.ndarray
        Per free node: determined by the measurements to first order.
    exact : bool
        Every record is exact: the bound is zero where determined.
    information : FisherInformation
    stats : dict
        Timings (``fisher``, ``null``, ``factor_and_invert``) and fill (``nnz_L``).
    """

    free: np.ndarray
    covariance: np.ndarray
    determined: np.ndarray
    exact: bool
    information: FisherInformation
    stats: dict = field(default_factory=dict)

    @property
    def std(self) -> np.ndarray:
        """Per free node, the RMS position error bound ``sqrt(trace(cov))``."""
        return np.sqrt(np.trace(self.covariance, axis1=1, axis2=2))

    @property
    def rmse(self) -> float:
        """Network RMSE bound ``sqrt(mean trace(cov))`` over the free nodes (inf if any is undetermined)."""
        if not self.free.size:
            return 0.0
        return float(np.sqrt(np.mean(np.trace(self.covariance, axis1=1, axis2=2))))

    @property
    def rmse_determined(self) -> float:
        """Network RMSE bound over the determined free nodes only."""
        cov = self.covariance[self.determined]
        return float(np.sqrt(np.mean(np.trace(cov, axis1=1, axis2=2)))) if cov.size else float("nan")


#: Relaxed supernodes (CHOLMOD's rule): a child is merged into its parent while the merged
#: supernode has at most ``_NRELAX[i]`` columns and at most ``_ZRELAX[i]`` of explicit zeros.
_NRELAX = (12, 48, 144)
_ZRELAX = (0.8, 0.1, 0.05)


@dataclass
class _Symbolic:
    """Supernodal structure of the Cholesky factor of ``a[perm][:, perm]`` (factor order)."""

    perm: np.ndarray  # factor position -> index of ``a``
    cols: np.ndarray  # (n_sn, 2) column range of each supernode
    rows: list  # per supernode, the sorted rows below its columns
    parent: np.ndarray  # parent supernode, -1 at a root


def _sorted_union(parts: list) -> np.ndarray:
    x = np.concatenate(parts)
    x.sort()
    return x[np.concatenate([[True], x[1:] != x[:-1]])] if x.size else x


def _supervariables(pat: sp.csc_matrix) -> tuple[np.ndarray, int]:
    """Columns of identical pattern (a node's coordinates): label per column, numbered by first column.

    Equal labels come from equal (count, two random hashes); a collision would only merge two
    columns into one dense supervariable, which stays exact (a superset of the pattern).
    """
    n = pat.shape[0]
    rng = np.random.default_rng(12345)
    cnt = np.diff(pat.indptr)
    col = np.repeat(np.arange(n), cnt)
    key = np.stack([cnt.astype(float), np.bincount(col, rng.random(n)[pat.indices], n),
                    np.bincount(col, rng.random(n)[pat.indices], n)], axis=1)
    _, sv = np.unique(key, axis=0, return_inverse=True)
    sv = sv.ravel()
    first = np.full(int(sv.max()) + 1 if n else 0, n)
    np.minimum.at(first, sv, np.arange(n))
    rank = np.empty_like(first)
    rank[np.argsort(first, kind="stable")] = np.arange(first.size)
    return rank[sv], int(first.size)


def _nested_dissection(g: sp.csr_matrix, weights: np.ndarray) -> np.ndarray:
    """METIS nested dissection of the (compressed) graph; reverse Cuthill-McKee without pymetis."""
    if g.shape[0] < 3:
        return np.arange(g.shape[0])
    try:
        import pymetis  # noqa: F401 - a dependency; the fallback keeps the bound without it
    except ImportError:  # pragma: no cover
        return np.asarray(csgraph.reverse_cuthill_mckee(g, symmetric_mode=True), np.int64)
    return metis_nested_dissection(g, weights)


def _column_structure(low: sp.csc_matrix) -> tuple[list, np.ndarray]:
    """Rows of each column of the Cholesky factor below the diagonal, and the elimination tree."""
    n = low.shape[0]
    ptr, idx = low.indptr, low.indices
    struct: list = [None] * n
    parent = np.full(n, -1, np.int64)
    kids: list = [[] for _ in range(n)]
    for j in range(n):
        own = idx[ptr[j]: ptr[j + 1]]
        rows = _sorted_union([own] + [struct[c][1:] for c in kids[j]]) if kids[j] else own
        struct[j] = rows
        if rows.size:
            parent[j] = rows[0]
            kids[rows[0]].append(j)
    return struct, parent


def _postorder(parent: np.ndarray) -> np.ndarray:
    n = parent.size
    kids: list = [[] for _ in range(n)]
    roots = []
    for j in range(n):
        (kids[parent[j]] if parent[j] >= 0 else roots).append(j)
    out = []
    for root in roots:
        stack = [(root, 0)]
        while stack:
            v, i = stack.pop()
            if i < len(kids[v]):
                stack.append((v, i + 1))
                stack.append((kids[v][i], 0))
            else:
                out.append(v)
    return np.asarray(out, np.int64)


def _symbolic(a: sp.csc_matrix) -> _Symbolic:
    """Order (METIS on the graph of the supervariables, etree postorder) and relaxed supernodes."""
    n = a.shape[0]
    pat = (abs(a) + sp.eye(n, format="csc")).tocsc()
    pat.sort_indices()
    sv, nsv = _supervariables(pat)
    size = np.bincount(sv, minlength=nsv)
    coo = pat.tocoo()
    g = sp.csr_matrix((np.ones(coo.nnz, np.int8), (sv[coo.row], sv[coo.col])), shape=(nsv, nsv))
    g.setdiag(0)
    g.eliminate_zeros()
    g.sort_indices()
    perm = _nested_dissection(g, size)
    for attempt in range(2):
        low = sp.tril(g[perm][:, perm], -1, format="csc")
        low.sort_indices()
        struct, parent = _column_structure(low)
        post = _postorder(parent)
        if attempt or np.array_equal(post, np.arange(nsv)):
            break
        perm = perm[post]  # same fill, supernodes contiguous
    w = size[perm]
    cw = np.concatenate([[0], np.cumsum(w)])
    cnt = np.array([s.size for s in struct], np.int64)
    # fundamental supernodes, then relaxed amalgamation of each with its last (contiguous) child
    nkids = np.bincount(parent[parent >= 0], minlength=nsv)
    j = np.arange(nsv)
    cont = np.zeros(nsv, bool)
    cont[1:] = (parent[:-1] == j[1:]) & (cnt[:-1] == cnt[1:] + 1) & (nkids[1:] == 1)
    starts = np.flatnonzero(~cont)
    ends = np.append(starts[1:], nsv)
    groups: list = []  # [first node, end node, explicit zeros, scalar rows below]
    for s0, s1 in zip(starts.tolist(), ends.tolist()):
        rows = struct[s1 - 1]
        below = float(w[rows].sum())
        kp = float(cw[s1] - cw[s0])
        first, zeros = s0, 0.0
        if groups and groups[-1][1] == s0 and parent[s0 - 1] >= s0 and parent[s0 - 1] < s1:
            g0, _, gz, gbelow = groups[-1]
            kg = float(cw[s0] - cw[g0])
            newz = gz + kg * (kp + below - gbelow)
            k = kg + kp
            tot = k * (k + 1) / 2 + k * below
            if any(k <= nr and newz <= zr * tot for nr, zr in zip(_NRELAX, _ZRELAX)):
                groups.pop()
                first, zeros = g0, newz
        groups.append([first, s1, zeros, below])
    gstart = np.array([gr[0] for gr in groups], np.int64)
    gend = np.array([gr[1] for gr in groups], np.int64)
    members = np.argsort(sv, kind="stable")
    mptr = np.concatenate([[0], np.cumsum(size)])
    sperm = np.concatenate([members[mptr[v]: mptr[v + 1]] for v in perm]) if n else np.zeros(0, np.int64)
    rows_out = []
    for g1 in gend.tolist():
        r = struct[g1 - 1]
        # scalar rows of the nodes r: cw[r] + 0 .. w[r] - 1
        wr = w[r]
        rows_out.append(np.repeat(cw[r] - np.concatenate([[0], np.cumsum(wr)[:-1]]), wr) + np.arange(wr.sum()))
    node_sn = np.repeat(np.arange(gstart.size), gend - gstart)
    top = parent[gend - 1]
    sn_parent = np.where(top >= 0, node_sn[np.maximum(top, 0)], -1)
    return _Symbolic(sperm, np.stack([cw[gstart], cw[gend]], axis=1), rows_out, sn_parent)


def _cholesky(a: sp.csc_matrix, sym: _Symbolic) -> list:
    """Multifrontal supernodal Cholesky ``a[perm][:, perm] = L L^T``: per supernode ``(L_JJ, L_SJ)``.

    Fronts hold their lower triangles (what LAPACK/BLAS read); dense kernels are
    ``potrf``, ``trsm`` and ``syrk``.
    """
    ap = a[sym.perm][:, sym.perm].tocsc()
    ap.sort_indices()
    ptr, idx, val = ap.indptr, ap.indices, ap.data
    loc = np.zeros(ap.shape[0], np.int64)
    nsn = len(sym.rows)
    kids: list = [[] for _ in range(nsn)]
    for s, p in enumerate(sym.parent.tolist()):
        if p >= 0:
            kids[p].append(s)
    pending: dict = {}
    factors = []
    for s in range(nsn):
        c0, c1 = (int(x) for x in sym.cols[s])
        rows = sym.rows[s]
        k, r = c1 - c0, rows.size
        m = k + r
        f = np.zeros((m, m))
        loc[c0:c1] = np.arange(k)
        loc[rows] = np.arange(k, m)
        lo, hi = ptr[c0], ptr[c1]
        ri, vi = idx[lo:hi], val[lo:hi]
        ci = np.repeat(np.arange(k), np.diff(ptr[c0:c1 + 1]))
        keep = ri >= c0
        f[loc[ri[keep]], ci[keep]] = vi[keep]
        flat = f.reshape(-1)
        for c in kids[s]:
            crow, u = pending.pop(c)
            lc = loc[crow]
            flat[(lc[:, None] * m + lc).ravel()] += u.ravel()
        ljj, info = la.lapack.dpotrf(f[:k, :k], lower=1, clean=1)
        if info:
            raise SolverError("selected inversion: the information matrix is not positive definite")
        if r:
            lsj = la.blas.dtrsm(1.0, ljj, f[k:, :k], side=1, lower=1, trans_a=1)
            u = la.blas.dsyrk(-1.0, lsj, beta=1.0, c=np.asfortranarray(f[k:, k:]), lower=1, overwrite_c=1)
            pending[s] = (rows, np.ascontiguousarray(u))
        else:
            lsj = np.zeros((0, k))
        factors.append((ljj, lsj))
    return factors


def selected_inverse_blocks(a: sp.spmatrix, groups: np.ndarray) -> tuple[np.ndarray, dict]:
    """Blocks ``inv(a)[g][:, g]`` for each row ``g`` of ``groups``, by the Takahashi recurrences.

    ``a`` is ordered by METIS nested dissection of the graph of its
    supervariables (a node's coordinates), factored by a multifrontal
    supernodal Cholesky with relaxed supernodes (dense ``potrf``/``trsm``/
    ``syrk`` on each front), and ``Z = inv(a)`` is computed on the fronts
    only, supernode by supernode from the root (module docstring).

    Parameters
    ----------
    a : sparse matrix
        Symmetric positive definite, ``(n, n)``.
    groups : numpy.ndarray of int, shape (k, b)
        Index sets; each must be a clique of ``a``'s graph (e.g. a node's
        three coordinates, which its own measurements couple).

    Returns
    -------
    blocks : numpy.ndarray, shape (k, b, b)
    stats : dict
        ``nnz_L`` (entries of the supernodal factor, explicit zeros of the
        relaxed supernodes included), ``supernodes``, ``largest_front``,
        ``peak_front_entries`` (of the inverse's fronts kept at once),
        ``flops_factor`` and times ``symbolic``, ``factor``, ``invert`` (s).

    Raises
    ------
    SolverError
        When ``a`` is not (numerically) positive definite.

    Examples
    --------
    >>> a = sp.csc_matrix(np.array([[4.0, 1, 0], [1, 3, 1], [0, 1, 2]]))
    >>> b, _ = selected_inverse_blocks(a, np.array([[0, 1], [2, 1]]))
    >>> bool(np.allclose(b[1], np.linalg.inv(a.toarray())[np.ix_([2, 1], [2, 1])]))
    True
    """
    a = sp.coo_matrix(a)
    n = a.shape[0]
    groups = np.asarray(groups, np.int64)
    # make each group structurally dense: add 1e-100 of the largest entry off the diagonal
    # (no change in double precision: a relative perturbation of 1e-100)
    gi = np.broadcast_to(groups[:, :, None], groups.shape + groups.shape[1:]).ravel()
    gj = np.broadcast_to(groups[:, None, :], groups.shape + groups.shape[1:]).ravel()
    tiny = _STRUCTURAL * (float(np.abs(a.data).max()) if a.nnz else 1.0)
    a = sp.csc_matrix((np.concatenate([a.data, np.where(gi == gj, 0.0, tiny)]),
                       (np.concatenate([a.row, gi]), np.concatenate([a.col, gj]))), shape=(n, n))
    t0 = time.perf_counter()
    sym = _symbolic(a)
    t1 = time.perf_counter()
    factors = _cholesky(a, sym)
    t2 = time.perf_counter()
    nsn = len(sym.rows)
    pos = np.empty(n, np.int64)
    pos[sym.perm] = np.arange(n)
    col_sn = np.repeat(np.arange(nsn), sym.cols[:, 1] - sym.cols[:, 0])
    gpos = pos[groups]
    home = col_sn[gpos.min(axis=1)] if groups.size else np.zeros(0, np.int64)
    by_home = np.argsort(home, kind="stable")
    home_ptr = np.searchsorted(home[by_home], np.arange(nsn + 1))
    out = np.empty(groups.shape + groups.shape[1:])
    nkids = np.bincount(sym.parent[sym.parent >= 0], minlength=nsn)
    left = nkids.copy()
    fronts: dict = {}
    peak = live = largest = 0
    for s in range(nsn - 1, -1, -1):
        c0, c1 = (int(x) for x in sym.cols[s])
        rows = sym.rows[s]
        k, r = c1 - c0, rows.size
        ljj, lsj = factors[s]
        factors[s] = None
        linv, info = la.lapack.dtrtri(ljj, lower=1)
        if info:
            raise SolverError("selected_inverse_blocks: singular diagonal block of the factor")
        zjj = linv.T @ linv
        if r:
            p = int(sym.parent[s])
            pz = fronts[p]
            pc0, pc1 = (int(x) for x in sym.cols[p])
            inside = rows < pc1
            at = np.empty(r, np.int64)
            at[inside] = rows[inside] - pc0
            at[~inside] = (pc1 - pc0) + np.searchsorted(sym.rows[p], rows[~inside])
            mp = pz.shape[0]
            zss = pz.reshape(-1).take((at[:, None] * mp + at).ravel()).reshape(r, r)
            y = la.blas.dtrmm(1.0, linv, lsj, side=1, lower=1)  # L_SJ L_JJ^{-1}
            zsj = -(zss @ y)
            zjj = zjj - y.T @ zsj
            zjj = 0.5 * (zjj + zjj.T)
            z = np.empty((k + r, k + r))
            z[:k, :k], z[k:, :k], z[:k, k:], z[k:, k:] = zjj, zsj, zsj.T, zss
            left[p] -= 1
            if left[p] == 0:
                live -= pz.size
                del fronts[p]
        else:
            z = zjj
        sel = by_home[home_ptr[s]: home_ptr[s + 1]]
        if sel.size:
            front = np.concatenate([np.arange(c0, c1), rows])
            at = np.searchsorted(front, gpos[sel])
            if not np.array_equal(front[np.minimum(at, front.size - 1)], gpos[sel]):
                raise SolverError("selected_inverse_blocks: a group is not a clique of the matrix graph")
            out[sel] = z[at[:, :, None], at[:, None, :]]
        largest = max(largest, k + r)
        if nkids[s]:
            fronts[s] = z
            live += z.size
            peak = max(peak, live)
    t3 = time.perf_counter()
    k_sn = (sym.cols[:, 1] - sym.cols[:, 0]).astype(float)
    r_sn = np.array([x.size for x in sym.rows], float)
    return out, {"nnz_L": int((k_sn * (k_sn - 1) / 2 + k_sn * r_sn).sum()), "supernodes": int(nsn),
                 "largest_front": int(largest), "peak_front_entries": int(peak),
                 "flops_factor": float((k_sn ** 3 / 3 + k_sn ** 2 * r_sn + k_sn * r_sn ** 2).sum()),
                 "symbolic": t1 - t0, "factor": t2 - t1, "invert": t3 - t2}


def crb(measurements: Measurements, positions: ArrayLike | None = None, frames: ArrayLike | None = None, *,
        sigma: Mapping[str, float] | None = None,
        exact_weight: float = EXACT_WEIGHT, rank_tolerance: float = RANK_RTOL,
        node_tolerance: float = NODE_TOL) -> CramerRaoBound:
    """Cramér-Rao bound of the free positions (module docstring), each node's frame a nuisance.

    Parameters
    ----------
    measurements : Measurements
        Records with their sigmas (module docstring of :mod:`optloc.accuracy.fisher`).
    positions, frames : array_like, optional
        Placement the bound is evaluated at (default: the network's, the
        truth of a simulation; for real data pass the estimate).
    sigma : mapping, optional
        Kind -> sigma for records without one.
    exact_weight, rank_tolerance, node_tolerance : float
        See :mod:`optloc.accuracy.fisher` and :mod:`optloc.linalg.tolerances`.

    Returns
    -------
    CramerRaoBound

    Examples
    --------
    >>> from optloc.network import Network
    >>> from optloc.measurements import simulate
    >>> net = Network([[0, 0, 0], [3, 0, 0], [0, 4, 0], [0, 0, 5]], [(0, 1), (0, 2), (0, 3)],
    ...               anchors=[1, 2, 3], sensors={0: "distance"}, seed=0)
    >>> bound = crb(simulate(net, {"distance": 0.1}))
    >>> (bound.covariance[0].round(6) + 0.0).tolist(), round(bound.rmse, 6)   # sigma^2 per axis
    ([[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]], 0.173205)
    """
    t0 = time.perf_counter()
    info = fisher_information(measurements, positions, frames, sigma=sigma, exact_weight=exact_weight,
                              rank_tolerance=rank_tolerance)
    s = info.positions.tocsr()
    nf = info.free.size
    stats = {"fisher": time.perf_counter() - t0}
    # rounding left by the frame elimination (see identifiability) is dropped before the rank decision
    s.data[np.abs(s.data) <= 8 * np.finfo(float).eps * matrix_norm1(info.full)] = 0.0
    s.eliminate_zeros()
    norm1 = float(matrix_norm1(s))
    coords = 3 * np.arange(nf)[:, None] + np.arange(3)
    t1 = time.perf_counter()
    if not info.exact and nf:
        # fast path: S^-1 >= v v^T / lambda_min for a unit eigenvector v, and some node carries
        # |v_u|^2 >= 1 / (3 n_f) of it, so all traces below 1 / (3 n_f rtol ||S||_1) prove
        # lambda_min > rtol ||S||_1: every node determined, no null space to compute
        try:
            blocks, st = selected_inverse_blocks(s.tocsc(), coords)
        except (SolverError, RuntimeError):
            blocks = None
        if blocks is not None:
            tr = np.trace(blocks, axis1=1, axis2=2)
            if np.isfinite(tr).all() and tr.min() > 0 and tr.max() * 3 * nf * rank_tolerance * norm1 < 1:
                stats.update(st, factor_and_invert=time.perf_counter() - t1, null=0.0)
                return CramerRaoBound(info.free, blocks, np.ones(nf, bool), False, info, stats)
    v, complete = psd_null(s, rank_tolerance=rank_tolerance)
    stats["null"] = time.perf_counter() - t1
    ns = NullSpace(free=info.free, block=3, pieces=[(np.arange(3 * nf), v)] if v.shape[1] else [],
                   complete=complete, lambda_min=None, norm1=norm1, rank_tolerance=rank_tolerance,
                   method="psd_null")
    determined = ns.freedom(node_tolerance) == 0
    cov = np.full((nf, 3, 3), np.inf)
    if info.exact:
        cov[determined] = 0.0
        return CramerRaoBound(info.free, cov, determined, True, info, stats)
    keep = np.ones(3 * nf, bool)
    if v.shape[1]:
        keep[qr_pins(v)] = False  # gauge: one coordinate per null direction
    nodes = np.flatnonzero(determined & keep.reshape(nf, 3).all(axis=1))
    t2 = time.perf_counter()
    if nodes.size:
        kept = np.flatnonzero(keep)
        new = np.full(3 * nf, -1, np.int64)
        new[kept] = np.arange(kept.size)
        blocks, st = selected_inverse_blocks(s[kept][:, kept].tocsc(), new[coords[nodes]])
        cov[nodes] = blocks
        stats.update(st)
    stats["factor_and_invert"] = time.perf_counter() - t2
    return CramerRaoBound(info.free, cov, determined, False, info, stats)

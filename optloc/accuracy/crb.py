"""Cramér-Rao bound per node and for the network, by selected inversion of the sparse information.

The information on the free positions ``S`` (frames eliminated,
:mod:`optloc.accuracy.fisher`) is sparse but its inverse is dense, so the
3 x 3 diagonal blocks of ``S^{-1}`` come from the **Takahashi recurrences**
on a sparse ``L D L^T`` factor of ``S`` (SuperLU in symmetric mode, no
pivoting, nested-dissection order: :func:`optloc.linalg.factor.splu_spd`):
``Z = S^{-1}`` is computed only on the pattern of ``L + L^T``, supernode by
supernode from the last, with dense blocks

    Z_SJ = -Z_SS L_SJ L_JJ^{-1},
    Z_JJ = L_JJ^{-T} D_J^{-1} L_JJ^{-1} - (L_SJ L_JJ^{-1})^T Z_SJ,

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

from .._utils.checks import matrix_norm1
from ..data_types import ArrayLike
from ..exceptions import SolverError
from ..linalg.factor import splu_spd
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


def _ldl(a: sp.csc_matrix) -> tuple[sp.csc_matrix, np.ndarray, np.ndarray]:
    """``a[order][:, order] = L diag(d) L^T``: strictly lower ``L`` (CSC, sorted), ``d``, ``order``."""
    lu = splu_spd(a)
    # no pivoting in symmetric mode: perm_r == perm_c and A[o][:, o] = L U with o = argsort(perm_c)
    if not np.array_equal(np.asarray(lu.perm_r), np.asarray(lu.perm_c)):
        raise SolverError("selected inversion: the factorization pivoted (not a symmetric LDL^T)")
    order = np.argsort(np.asarray(lu.perm_c))
    d = lu.U.diagonal()
    if not (d > 0).all():
        raise SolverError("selected inversion: the information matrix is not positive definite")
    low = sp.tril(lu.L, -1, format="csc")
    low.sort_indices()
    return low, d, order


def selected_inverse_blocks(a: sp.spmatrix, groups: np.ndarray) -> tuple[np.ndarray, dict]:
    """Blocks ``inv(a)[g][:, g]`` for each row ``g`` of ``groups``, by the Takahashi recurrences.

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
        ``nnz_L``, ``supernodes``, ``largest_front``, ``peak_front_entries``.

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
    # make each group structurally dense: the factor drops explicit zeros, so add 1e-100 of the
    # largest entry (no change in double precision: a relative perturbation of 1e-100)
    gi = np.broadcast_to(groups[:, :, None], groups.shape + groups.shape[1:]).ravel()
    gj = np.broadcast_to(groups[:, None, :], groups.shape + groups.shape[1:]).ravel()
    tiny = _STRUCTURAL * (float(np.abs(a.data).max()) if a.nnz else 1.0)
    a = sp.csc_matrix((np.concatenate([a.data, np.where(gi == gj, 0.0, tiny)]),
                       (np.concatenate([a.row, gi]), np.concatenate([a.col, gj]))), shape=(n, n))
    low, d, order = _ldl(a)
    inv_order = np.empty(n, np.int64)
    inv_order[order] = np.arange(n)
    ptr, idx, val = low.indptr, low.indices, low.data
    cnt = np.diff(ptr)
    first = np.where(cnt > 0, idx[np.minimum(ptr[:-1], idx.size - 1)], -1) if idx.size else np.full(n, -1)
    # fundamental supernodes: column j+1 continues j's when j's structure is {j+1} + (j+1)'s
    cont = np.zeros(n, bool)
    cont[1:] = (first[:-1] == np.arange(1, n)) & (cnt[:-1] == cnt[1:] + 1)
    starts = np.flatnonzero(~cont)
    ends = np.append(starts[1:], n)
    sn_of = np.repeat(np.arange(starts.size), ends - starts)
    # parent supernode: the one holding the first row below the supernode
    last = ends - 1
    below = np.where(cnt[last] > 0, first[last], -1)
    parent = np.where(below >= 0, sn_of[np.maximum(below, 0)], -1)
    children = np.bincount(parent[parent >= 0], minlength=starts.size)
    # which groups are read from which supernode's front (their first column in the factor order)
    gpos = inv_order[groups]
    home = sn_of[gpos.min(axis=1)]
    by_home = np.argsort(home, kind="stable")
    home_ptr = np.searchsorted(home[by_home], np.arange(starts.size + 1))
    out = np.empty(groups.shape + groups.shape[1:])
    fronts: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    left = children.copy()
    peak, live, largest = 0, 0, 0
    for s in range(starts.size - 1, -1, -1):
        a0, b0 = int(starts[s]), int(ends[s])
        nj = b0 - a0
        rows_a = idx[ptr[a0] : ptr[a0 + 1]]
        front = np.concatenate([np.arange(a0, b0), rows_a[nj - 1 :]])  # J then S
        ns = front.size - nj
        # dense L_FJ: column c holds rows front[c - a0 + 1 :]
        lf = np.zeros((front.size, nj))
        lf[np.arange(nj), np.arange(nj)] = 1.0
        for c in range(nj):
            lf[c + 1 :, c] = val[ptr[a0 + c] : ptr[a0 + c + 1]]
        ljj, lsj = lf[:nj], lf[nj:]
        linv, info = la.lapack.dtrtri(ljj, lower=1, unitdiag=1)  # small dense inverse, LAPACK
        if info:
            raise SolverError("selected_inverse_blocks: singular diagonal block of the factor")
        zjj = (linv.T / d[a0:b0]) @ linv
        if ns:
            p = int(parent[s])
            pf, pz = fronts[p]
            at = np.searchsorted(pf, front[nj:])
            zss = pz[np.ix_(at, at)]
            y = lsj @ linv  # L_SJ L_JJ^{-1}
            zsj = -zss @ y
            zjj = zjj - y.T @ zsj
            zjj = 0.5 * (zjj + zjj.T)
            z = np.empty((front.size, front.size))
            z[:nj, :nj], z[nj:, :nj], z[:nj, nj:], z[nj:, nj:] = zjj, zsj, zsj.T, zss
            left[p] -= 1
            if left[p] == 0:
                live -= pz.size
                del fronts[p]
        else:
            z = zjj
        sel = by_home[home_ptr[s] : home_ptr[s + 1]]
        if sel.size:
            at = np.searchsorted(front, gpos[sel])
            if not np.array_equal(front[np.minimum(at, front.size - 1)], gpos[sel]):
                raise SolverError("selected_inverse_blocks: a group is not a clique of the matrix graph")
            out[sel] = z[at[:, :, None], at[:, None, :]]
        largest = max(largest, front.size)
        if children[s]:
            fronts[s] = (front, z)
            live += z.size
            peak = max(peak, live)
    return out, {"nnz_L": int(low.nnz), "supernodes": int(starts.size), "largest_front": int(largest),
                 "peak_front_entries": int(peak)}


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

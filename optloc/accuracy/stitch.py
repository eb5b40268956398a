"""A start for range networks: local patch embeddings stitched by synchronization.

The displacement constraints of a distance network come from cliques
(Case 2.2): each ties a node only to mutually adjacent neighbours, so on a
random geometric graph the system is soft (``kappa(K_ff)`` 8.4e6 where the
relative-position system of the same graph has 1.25e3,
``benchmarks/RESULTS.md``) and the linear estimate of a noisy network can be
tens of units off, too far for the maximum-likelihood refinement to recover.
This module builds the start the refinement needs from the distances
themselves, after Cucuringu, Lipman and Singer, "Sensor network
localization by eigenvector synchronization over the Euclidean group", ACM
Trans. Sensor Networks 8(3), 2012 (ASAP):

1. **Patches.**  For every node ``i`` the patch is ``i`` and its neighbours,
   embedded from the distances among them alone: a well-shaped tetrahedron of
   mutually measured nodes by classical scaling, then every member with
   distances to at least four placed members by multilateration (a
   trilateration order, so the embedding is unique up to a rigid motion and
   a reflection; members that cannot be reached this way are dropped), then
   a weighted least-squares fit of all its distances.  A patch whose fit
   fails the chi-square test of its sigmas is dropped.
2. **Synchronization.**  Two patches that share at least
   :data:`SHARED_MIN` non-coplanar members give their relative orthogonal
   transform (Procrustes, reflections allowed).  The patches' transforms are
   the three lowest eigenvectors of the connection Laplacian of these
   measurements (one per connected component of the overlap graph),
   rounded to O(3).  Each component is put in the anchors' frame by its
   anchors (at least four, not coplanar; components without them are left
   out).
3. **Positions.**  Linear least squares ``p_j - c_k = O_k x_kj`` over all
   patches (the patch translations ``c_k`` eliminated), anchors fixed,
   alternated (at most :data:`STITCH_ITERATIONS` times) with the Procrustes
   update of every ``O_k`` from the positions, which lowers the stitching
   error ``sum |p_j - c_k - O_k x_kj|^2`` at every step.

Noise-free and with every node in a patch, the result is exact.  Nodes in no
kept patch are NaN: :func:`~optloc.accuracy.refine.refine` fits the others
first and then places them (:func:`place_by_ranges`, then from their
neighbours).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.linalg import orthogonal_procrustes
from scipy.optimize import least_squares
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import ArpackNoConvergence, eigsh, lsqr
from scipy.spatial.transform import Rotation

from ..exceptions import InputError
from ..linalg.factor import splu_spd
from ..measurements import Measurements
from .fisher import table_sigmas

__all__ = ["Patches", "range_patches", "stitch_patches", "stitched_start", "place_by_ranges", "RANGE_KINDS",
           "lowest_connection_eigenvectors",
           "SHARED_MIN",
           "STITCH_ITERATIONS", "PATCH_CHI2_SIGMAS"]

#: Shared members two patches need for their relative transform.
SHARED_MIN = 4
#: Most positions / Procrustes alternations after the synchronization (one factorization for all).
STITCH_ITERATIONS = 50
#: The alternations stop when no position moves by more than this fraction of the anchors' extent.
STITCH_TOL = 1e-6
#: A patch is dropped when its chi-square exceeds its dof by this many standard deviations.
PATCH_CHI2_SIGMAS = 4.0
#: Smallest/largest spread of a point set (singular values of the centred coordinates) below which it is
#: treated as flat: a seed tetrahedron, a multilateration, or the members two patches share.
FLATNESS = 0.05
#: Common nodes, and their least spread, by which two clusters (or a cluster and the anchors) are aligned:
#: a rotation fitted on a thin set amplifies the position errors by the inverse of its thickness.
ALIGN_MIN = 4
ALIGN_FLATNESS = 0.05
#: Patches of fewer members carry no more information than their edges.
PATCH_MIN = 5
#: Error of the placed positions, in range sigmas, allowed when a node is placed from them (:func:`_limit`).
PLACED_ERROR = 3.0
#: Rotations each reflection of a cluster's pose is fitted from (:func:`_pose_by_ranges`).
POSE_STARTS = 12
#: Two poses are distinct when they move the cluster by more than this fraction of its RMS radius.
POSE_DISTINCT = 0.05
#: A reflection is chosen by the reference positions only when it is this much closer than the other.
MIRROR_MARGIN = 0.5
#: A stitched node whose ranges misfit this many times more than the median node's is dropped (:func:`_drop_misfits`).
MISFIT_FACTOR = 10.0
MISFIT_QUANTILE = 0.7
#: Largest group of mirror-ambiguous nodes whose combinations :func:`_mirror_search` enumerates.
MIRROR_GROUP = 10
#: Above this many unknowns the connection Laplacian's eigenvectors come from ARPACK, below from LAPACK.
DENSE_SYNC_LIMIT = 900
#: Largest connection Laplacian solved densely when ARPACK does not converge (about 300 MB).
DENSE_FALLBACK_LIMIT = 6000


@dataclass
class Patches:
    """Local embeddings: patch ``k`` is centred ``coords[ptr[k]:ptr[k+1]]`` of ``nodes[ptr[k]:ptr[k+1]]``."""

    center: np.ndarray
    ptr: np.ndarray
    nodes: np.ndarray
    coords: np.ndarray
    #: The coordinates share one unknown scale (ratio records without distances): the anchors give it.
    scale_free: bool = False

    def __len__(self) -> int:
        return int(self.center.size)

    def members(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Nodes and centred coordinates of patch ``k``."""
        s = slice(self.ptr[k], self.ptr[k + 1])
        return self.nodes[s], self.coords[s]


def _range_matrix(meas: Measurements, sigma: float | None) -> tuple[sp.csr_matrix, sp.csr_matrix, bool]:
    """Per measured pair, its distance and sigma; ``True`` when the distances share an unknown scale.

    Distances alone: the inverse-variance mean of the pair's records.  With
    ratio records (``d_ij / d_ik``): weighted least squares on the log
    distances ``u_e`` of the edges, ``u_ij - u_ik = log(ratio)`` for every
    ratio and ``u_ij = log(d)`` for every distance (weights the inverse
    relative sigmas); without a distance the common scale stays free (the
    minimum-norm solution) and comes from the anchors.  Sigmas of these
    derived distances are first order and ignore their correlations.
    """
    n = meas.network.n
    d_t, r_t = meas.tables.get("distance"), meas.tables.get("ratio")
    has_d = d_t is not None and len(d_t) > 0
    has_r = r_t is not None and len(r_t) > 0
    if not (has_d or has_r):
        raise InputError("stitched_start: the measurements have no distance or ratio records")
    if not has_r:
        s = table_sigmas(d_t, float(np.median(d_t.value)), sigma)
        w = 1.0 / s**2
        i, j = np.concatenate([d_t.at, d_t.to]), np.concatenate([d_t.to, d_t.at])
        wsum = sp.csr_matrix((np.concatenate([w, w]), (i, j)), shape=(n, n))
        vsum = sp.csr_matrix((np.concatenate([w * d_t.value, w * d_t.value]), (i, j)), shape=(n, n))
        dist, sig = vsum.copy(), wsum.copy()
        dist.data = vsum.data / wsum.data
        sig.data = 1.0 / np.sqrt(wsum.data)
        return dist, sig, False
    ends = [np.column_stack([r_t.at, r_t.to[:, 0]]), np.column_stack([r_t.at, r_t.to[:, 1]])]
    if has_d:
        ends.append(np.column_stack([d_t.at, d_t.to]))
    pairs = np.sort(np.concatenate(ends), axis=1)
    edge, inv = np.unique(pairs[:, 0] * n + pairs[:, 1], return_inverse=True)
    m_r = len(r_t)
    e1, e2 = inv[:m_r], inv[m_r : 2 * m_r]
    wr = 1.0 / table_sigmas(r_t, 1.0)
    rows = [np.repeat(np.arange(m_r), 2)]
    cols = [np.column_stack([e1, e2]).ravel()]
    vals = [(wr[:, None] * np.array([1.0, -1.0])).ravel()]
    rhs = [wr * np.log(np.maximum(r_t.value, 1e-300))]
    if has_d:
        ed = inv[2 * m_r :]
        wd = np.maximum(d_t.value, 1e-300) / table_sigmas(d_t, float(np.median(d_t.value)), sigma)
        rows.append(m_r + np.arange(ed.size))
        cols.append(ed)
        vals.append(wd)
        rhs.append(wd * np.log(np.maximum(d_t.value, 1e-300)))
    a = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(sum(r.size for r in rhs), edge.size))
    u = lsqr(a, np.concatenate(rhs), atol=1e-12, btol=1e-12, iter_lim=20 * edge.size)[0]
    su = 1.0 / np.sqrt(np.maximum(np.asarray(a.multiply(a).sum(axis=0)).ravel(), 1e-300))
    i, j = edge // n, edge % n
    d = np.exp(u)
    dist = sp.csr_matrix((np.concatenate([d, d]), (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(n, n))
    sig = sp.csr_matrix((np.concatenate([d * su] * 2), (np.concatenate([i, j]), np.concatenate([j, i]))),
                        shape=(n, n))
    return dist, sig, not has_d


def _flat(x: np.ndarray, flatness: float = FLATNESS) -> bool:
    sv = np.linalg.svd(x - x.mean(axis=0), compute_uv=False)
    return sv.size < 3 or sv[2] <= flatness * sv[0]


def _seed(sub: np.ndarray, known: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The fattest tetrahedron of the centre and three mutually measured neighbours, embedded by scaling."""
    s = sub.shape[0]
    a, b, c = np.triu_indices(s, 1)[0], np.triu_indices(s, 1)[1], None
    pairs = np.column_stack([a, b])
    pairs = pairs[(pairs[:, 0] > 0) & known[pairs[:, 0], pairs[:, 1]]]
    if not pairs.size:
        return None
    c = np.arange(1, s)
    tri = np.array([(p, q, r) for p, q in pairs.tolist() for r in c[c > q].tolist() if known[p, r] and known[q, r]])
    if not tri.size:
        return None
    idx = np.column_stack([np.zeros(len(tri), np.int64), tri])  # (T, 4)
    d2 = sub[idx[:, :, None], idx[:, None, :]] ** 2
    cen = np.eye(4) - 0.25
    gram = -0.5 * cen @ d2 @ cen
    ev = np.linalg.eigvalsh(gram)  # ascending; ev[:, 0] ~ 0
    fat = ev[:, 1] / np.maximum(ev[:, 3], 1e-300)
    best = int(np.argmax(fat))
    if fat[best] < FLATNESS**2:
        return None
    w, v = np.linalg.eigh(gram[best])
    return idx[best], v[:, 1:] * np.sqrt(np.maximum(w[1:], 0.0))


def _embed(sub: np.ndarray, sig: np.ndarray, known: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, int] | None:
    """Trilateration-order embedding of one patch and its weighted fit (module docstring, step 1)."""
    seed = _seed(sub, known)
    if seed is None:
        return None
    idx, x0 = seed
    s = sub.shape[0]
    x = np.full((s, 3), np.nan)
    x[idx] = x0
    placed = np.zeros(s, bool)
    placed[idx] = True
    grown = True
    while grown:
        grown = False
        for j in np.flatnonzero(~placed).tolist():
            ks = np.flatnonzero(placed & known[j])
            if ks.size < 4 or _flat(x[ks]):
                continue
            pk, dk = x[ks], sub[j, ks]
            a = 2.0 * (pk[1:] - pk[0])
            rhs = (pk[1:] ** 2).sum(1) - (pk[0] ** 2).sum() - dk[1:] ** 2 + dk[0] ** 2
            x[j] = np.linalg.lstsq(a, rhs, rcond=None)[0]
            placed[j] = True
            grown = True
    keep = np.flatnonzero(placed)
    if keep.size < PATCH_MIN:
        return None
    kn = known[np.ix_(keep, keep)]
    ii, jj = np.nonzero(np.triu(kn, 1))
    d = sub[keep][:, keep][ii, jj]
    w = 1.0 / sig[keep][:, keep][ii, jj]

    def fun(v):
        y = v.reshape(-1, 3)
        return w * (np.linalg.norm(y[ii] - y[jj], axis=1) - d)

    rows = np.arange(ii.size)[:, None]
    ci, cj = 3 * ii[:, None] + np.arange(3), 3 * jj[:, None] + np.arange(3)

    def jac(v):  # dense: a patch has tens of unknowns, and MINPACK's LM is fastest on it
        y = v.reshape(-1, 3)
        u = y[ii] - y[jj]
        u = w[:, None] * u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)
        out = np.zeros((ii.size, v.size))
        out[rows, ci] = u
        out[rows, cj] = -u
        return out

    method = "lm" if ii.size >= 3 * keep.size else "trf"
    fit = least_squares(fun, x[keep].ravel(), jac=jac, method=method, x_scale="jac")
    y = fit.x.reshape(-1, 3)
    chi2 = float(np.sum(fit.fun**2))
    dof = int(ii.size - (3 * keep.size - 6))
    return keep, y - y.mean(axis=0), chi2, dof


def range_patches(measurements: Measurements, *, sigma: float | None = None) -> Patches:
    """Embed every node's neighbourhood from the ranges among its members (module docstring, step 1).

    Parameters
    ----------
    measurements : Measurements
        Must hold distance or ratio records; other kinds are ignored.  With
        ratios the ranges come from their log-distance least squares
        (:func:`_range_matrix`), at one unknown scale when no distance is given.
    sigma : float, optional
        Sigma of distance records without one (default: the median of those
        that have one, else 0.01 times the median distance).

    Returns
    -------
    Patches
        One patch per node whose neighbourhood embeds and passes the chi-square test.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> from optloc.measurements import simulate
    >>> net = random_network(30, degree=12, sensors="distance", seed=0, localizable=False)
    >>> len(range_patches(simulate(net, seed=0))) > 0
    True
    """
    return _patches(*_range_matrix(measurements, sigma))


def _patches(dist: sp.csr_matrix, sig: sp.csr_matrix, scale_free: bool, centres: np.ndarray | None = None) -> Patches:
    n = dist.shape[0]
    center, ptr, nodes, coords = [], [0], [], []
    for i in (range(n) if centres is None else np.asarray(centres).tolist()):
        nb = dist.indices[dist.indptr[i] : dist.indptr[i + 1]]
        if nb.size < PATCH_MIN - 1:
            continue
        members = np.concatenate([[i], nb])
        sub = dist[members][:, members].toarray()  # one neighbourhood: (degree + 1) square
        sg = sig[members][:, members].toarray()
        out = _embed(sub, np.where(sub > 0, sg, 1.0), sub > 0)
        if out is None:
            continue
        keep, y, chi2, dof = out
        if dof > 0 and chi2 > dof + PATCH_CHI2_SIGMAS * np.sqrt(2.0 * dof):
            continue
        center.append(i)
        nodes.append(members[keep])
        coords.append(y)
        ptr.append(ptr[-1] + keep.size)
    if not center:
        return Patches(np.empty(0, np.int64), np.zeros(1, np.int64), np.empty(0, np.int64), np.empty((0, 3)),
                       scale_free)
    return Patches(np.array(center), np.array(ptr, np.int64), np.concatenate(nodes), np.concatenate(coords),
                   scale_free)


def _relative_transforms(patches: Patches) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pairs ``(k, l)`` of patches with enough shared members, ``O_kl`` (``x_l ~ O_kl x_k``) and weights."""
    m = len(patches)
    entry_patch = np.repeat(np.arange(m), np.diff(patches.ptr))
    order = np.argsort(patches.nodes, kind="stable")
    node_sorted = patches.nodes[order]
    starts = np.flatnonzero(np.r_[True, node_sorted[1:] != node_sorted[:-1]])
    sizes = np.diff(np.r_[starts, node_sorted.size])
    ea, eb = [], []
    for c in np.unique(sizes[sizes >= 2]).tolist():
        g = starts[sizes == c]
        u, v = np.triu_indices(c, 1)
        ea.append((g[:, None] + u).ravel())
        eb.append((g[:, None] + v).ravel())
    if not ea:
        return (np.empty(0, np.int64),) * 2 + (np.empty((0, 3, 3)), np.empty(0))
    ea = order[np.concatenate(ea)]
    eb = order[np.concatenate(eb)]
    ka, kb = entry_patch[ea], entry_patch[eb]
    swap = ka > kb
    ka, kb = np.where(swap, kb, ka), np.where(swap, ka, kb)
    ea, eb = np.where(swap, eb, ea), np.where(swap, ea, eb)
    key = ka * m + kb
    pair, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    xa, xb = patches.coords[ea], patches.coords[eb]
    npair = pair.size

    def seg(v):
        return np.stack([np.bincount(inv, v[:, c], minlength=npair) for c in range(v.shape[1])], axis=1)

    ma = seg(xa) / cnt[:, None]
    mb = seg(xb) / cnt[:, None]
    cross = seg((xb[:, :, None] * xa[:, None, :]).reshape(-1, 9)).reshape(-1, 3, 3)
    cross -= cnt[:, None, None] * mb[:, :, None] * ma[:, None, :]
    scat = seg((xa[:, :, None] * xa[:, None, :]).reshape(-1, 9)).reshape(-1, 3, 3)
    scat -= cnt[:, None, None] * ma[:, :, None] * ma[:, None, :]
    ev = np.linalg.eigvalsh(scat)
    ok = (cnt >= SHARED_MIN) & (ev[:, 0] > FLATNESS**2 * np.maximum(ev[:, 2], 1e-300))
    u, _, vt = np.linalg.svd(cross[ok])
    return pair[ok] // m, pair[ok] % m, u @ vt, cnt[ok].astype(float)


def lowest_connection_eigenvectors(lap: sp.spmatrix, degrees: np.ndarray) -> np.ndarray | None:
    """The three lowest eigenvectors of ``lap v = lambda D v`` (``D = diag(degrees)``), or None.

    A connection Laplacian of O(3) blocks normalized by its degrees has its
    generalized eigenvalues in [0, 2] whatever the weights, so ARPACK's
    shift-invert just below 0 finds the three smallest; LAPACK (dense) is
    used up to :data:`DENSE_SYNC_LIMIT` unknowns, and up to
    :data:`DENSE_FALLBACK_LIMIT` when ARPACK does not converge.

    Examples
    --------
    >>> lap = sp.csr_matrix(np.kron(np.array([[1.0, -1.0], [-1.0, 1.0]]), np.eye(3)))
    >>> lowest_connection_eigenvectors(lap, np.ones(6)).shape
    (6, 3)
    """
    m = lap.shape[0]
    if m <= DENSE_SYNC_LIMIT:  # small by the branch condition
        return sla.eigh(lap.toarray(), np.diag(degrees), subset_by_index=[0, 2])[1]
    try:
        return eigsh(lap.tocsc(), k=3, M=sp.diags(degrees).tocsc(), sigma=-1e-6, which="LM")[1]
    except ArpackNoConvergence:
        if m > DENSE_FALLBACK_LIMIT:
            return None
        return sla.eigh(lap.toarray(), np.diag(degrees), subset_by_index=[0, 2])[1]  # at most the fallback limit


def _synchronize(n_patch: int, k: np.ndarray, l: np.ndarray, o_kl: np.ndarray, w: np.ndarray,
                 comp: np.ndarray) -> np.ndarray:
    """O(3) transforms of the patches of one component from the connection Laplacian's lowest eigenvectors."""
    ks = np.flatnonzero(comp)
    loc = np.full(n_patch, -1)
    loc[ks] = np.arange(ks.size)
    sel = comp[k] & comp[l]
    a, b, o, ww = loc[k[sel]], loc[l[sel]], o_kl[sel], w[sel]
    deg = np.bincount(a, ww, minlength=ks.size) + np.bincount(b, ww, minlength=ks.size)
    r3 = np.arange(3)
    # block (l, k) = w O_kl and (k, l) = w O_kl^T of H; L = D - H
    rows = np.concatenate([(3 * b[:, None, None] + r3[:, None] + 0 * r3).reshape(-1),
                           (3 * a[:, None, None] + r3[:, None] + 0 * r3).reshape(-1)])
    cols = np.concatenate([(3 * a[:, None, None] + 0 * r3[:, None] + r3).reshape(-1),
                           (3 * b[:, None, None] + 0 * r3[:, None] + r3).reshape(-1)])
    vals = np.concatenate([(ww[:, None, None] * o).reshape(-1), (ww[:, None, None] * o.transpose(0, 2, 1)).reshape(-1)])
    d3 = np.repeat(deg, 3)
    lap = sp.diags(d3) - sp.csr_matrix((vals, (rows, cols)), shape=(3 * ks.size,) * 2)
    vec = lowest_connection_eigenvectors(lap, d3)
    out = np.full((n_patch, 3, 3), np.nan)
    if vec is None:  # ARPACK failed on a component too large for LAPACK: its patches are left out
        return out
    u, _, vt = np.linalg.svd(vec.reshape(ks.size, 3, 3))
    out[ks] = (u @ vt).transpose(0, 2, 1)
    return out


def _identity(n_patch: int, comp: np.ndarray) -> np.ndarray:
    out = np.full((n_patch, 3, 3), np.nan)
    out[comp] = np.eye(3)
    return out


class _Stitch:
    """Least squares ``(I - 11^T/s) p[P_k] = X_k O_k^T`` over the patches in ``use``, ``fixed`` nodes given.

    The matrix depends only on which nodes each patch holds, so it is factored
    once and every alternation with the Procrustes update costs one solve.
    """

    def __init__(self, patches: Patches, use: np.ndarray, n: int, fixed: np.ndarray, fixed_pos: np.ndarray):
        sizes = np.diff(patches.ptr)
        kk = np.flatnonzero(use)
        rows, cols, vals, self.groups, r0 = [], [], [], [], 0
        for s in np.unique(sizes[kk]).tolist():
            g = kk[sizes[kk] == s]
            ent = patches.ptr[g][:, None] + np.arange(s)  # (b, s)
            nodes = patches.nodes[ent]
            rr = r0 + np.arange(g.size * s).reshape(g.size, s)
            rows.append(np.repeat(rr[:, :, None], s, axis=2).ravel())
            cols.append(np.repeat(nodes[:, None, :], s, axis=1).ravel())
            vals.append(np.broadcast_to(np.eye(s) - 1.0 / s, (g.size, s, s)).ravel())
            self.groups.append((g, patches.coords[ent]))
            r0 += g.size * s
        a = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(r0, n))
        covered = np.zeros(n, bool)
        covered[np.concatenate(cols)] = True
        is_fixed = np.zeros(n, bool)
        is_fixed[fixed] = True
        self.unk = np.flatnonzero(covered & ~is_fixed)
        fx = np.flatnonzero(is_fixed & covered)
        full = np.zeros((n, 3))
        full[fixed] = fixed_pos
        self.base = np.full((n, 3), np.nan)
        self.base[fx] = full[fx]
        self.au = a[:, self.unk].tocsc()
        self.known = a[:, fx] @ full[fx]
        normal = (self.au.T @ self.au).tocsc()
        # the diagonal shift guards roundoff only (every covered node is tied by its patches' centring)
        normal = normal + sp.diags(np.full(self.unk.size, 1e-13 * normal.diagonal().max()))
        self.factor = splu_spd(normal)

    def solve(self, rot: np.ndarray) -> np.ndarray:
        y = np.concatenate([np.einsum("bsj,bij->bsi", x, rot[g]).reshape(-1, 3) for g, x in self.groups])
        pos = self.base.copy()
        pos[self.unk] = self.factor.solve(np.asarray(self.au.T @ (y - self.known)))
        return pos


def _positions(patches: Patches, rot: np.ndarray, use: np.ndarray, n: int, fixed: np.ndarray,
               fixed_pos: np.ndarray) -> np.ndarray:
    """One solve of :class:`_Stitch`."""
    return _Stitch(patches, use, n, fixed, fixed_pos).solve(rot)


def _align(p: np.ndarray, ref: np.ndarray, *, scale: bool):
    """Similarity (``scale``) or rigid motion with reflection taking ``p`` to ``ref`` on their common nodes.

    Returns ``(O, s, move)`` with ``move(x)`` the map applied to a position
    array, or None when they share fewer than four nodes or only flat ones.
    """
    common = np.flatnonzero(np.isfinite(p).all(axis=1) & np.isfinite(ref).all(axis=1))
    if common.size < ALIGN_MIN or _flat(ref[common], ALIGN_FLATNESS) or _flat(p[common], ALIGN_FLATNESS):
        return None
    mp, mr = p[common].mean(axis=0), ref[common].mean(axis=0)
    a, b = p[common] - mp, ref[common] - mr
    g = _procrustes(a, b)
    s = float(np.sum(b * (a @ g.T)) / np.sum(a * a)) if scale else 1.0
    return g, s, lambda x: s * (x - mp) @ g.T + mr


def _align_three(p: np.ndarray, ref: np.ndarray, reference: np.ndarray | None, ranges, *, scale: bool):
    """As :func:`_align` on exactly three common nodes, choosing the reflection through their plane.

    The ranges between the cluster and known nodes outside it decide when
    there are any (the reflection whose chi-square is lower by more than
    :data:`MIRROR_MARGIN`); else the ``reference`` positions (the reflection
    closer to them by that margin); else None.
    """
    common = np.flatnonzero(np.isfinite(p).all(axis=1) & np.isfinite(ref).all(axis=1))
    if common.size != 3:
        return None
    mp, mr = p[common].mean(axis=0), ref[common].mean(axis=0)
    a, b = p[common] - mp, ref[common] - mr
    sv = np.linalg.svd(a, compute_uv=False)
    if sv[1] <= FLATNESS * sv[0]:  # colinear: a rotation about the line is free too
        return None
    normal = np.cross(a[1] - a[0], a[2] - a[0])
    normal /= np.linalg.norm(normal)
    g0 = _procrustes(a, b)
    s = float(np.sum(b * (a @ g0.T)) / np.sum(a * a)) if scale else 1.0
    cands = [g0, g0 @ (np.eye(3) - 2.0 * np.outer(normal, normal))]
    moves = [(lambda x, g=g: s * (x - mp) @ g.T + mr) for g in cands]
    inside, have = np.isfinite(p).all(axis=1), np.isfinite(ref).all(axis=1)
    miss = None
    if ranges is not None:  # the ranges are at the patches' scale: s of the similarity brings them to ref's
        d, sg = ranges[0].tocoo(), ranges[1].tocoo()
        cross = inside[d.row] & have[d.col] & ~have[d.row] & ~inside[d.col]
        if cross.any():
            i, j = d.row[cross], d.col[cross]
            miss = [float(np.sum(((np.linalg.norm(mv(p)[i] - ref[j], axis=1) - s * d.data[cross])
                                  / (s * sg.data[cross])) ** 2)) for mv in moves]
    if miss is None and reference is not None:
        both = inside & np.isfinite(reference).all(axis=1)
        if both.sum() >= PATCH_MIN:
            miss = [float(np.mean(np.sum((mv(p)[both] - reference[both]) ** 2, axis=1))) for mv in moves]
    if miss is None:
        return None
    best = int(np.argmin(miss))
    if not miss[best] < MIRROR_MARGIN * miss[1 - best]:
        return None
    return cands[best], s, moves[best]


def _pose_by_ranges(p: np.ndarray, known: np.ndarray, dist: sp.csr_matrix, sig: sp.csr_matrix, unit: float):
    """Rigid motion (reflection allowed) of a cluster fitted to its ranges to known nodes and its common nodes.

    ``p`` are the cluster's positions in its own frame at the ranges' scale
    (``unit`` times the frame of the cluster, to which the returned map
    applies).  Each reflection is fitted from :data:`POSE_STARTS` rotations;
    the best fit is kept when it is plausible (:func:`_limit`) and no
    distinct pose (cluster moved by more than :data:`POSE_DISTINCT` of its
    size) is; otherwise None.
    """
    inside = np.isfinite(p).all(axis=1)
    have = np.isfinite(known).all(axis=1)
    common = np.flatnonzero(inside & have)
    d = dist.tocoo()
    sg = sig.tocoo()
    cross = inside[d.row] & have[d.col] & ~have[d.row] & ~inside[d.col]
    i, j, dd, ss = d.row[cross], d.col[cross], d.data[cross], sg.data[cross]
    if i.size + 3 * common.size < 7 or i.size + common.size < 4:
        return None
    ps = np.median(ss) if ss.size else 1.0
    cen = p[inside].mean(axis=0)
    size = float(np.sqrt(np.mean(np.sum((p[inside] - cen) ** 2, axis=1))))
    attach = np.concatenate([known[j], known[common]]) if (j.size or common.size) else known[have]
    target = attach.mean(axis=0)

    def fun(x, flip):
        o = Rotation.from_rotvec(x[:3]).as_matrix() @ flip
        y = (p - cen) @ o.T + x[3:]
        r = (np.linalg.norm(y[i] - known[j], axis=1) - dd) / ss
        return np.concatenate([r, ((y[common] - known[common]) / ps).ravel()])

    fits = []
    for flip in (np.eye(3), np.diag([1.0, 1.0, -1.0])):
        for rv in Rotation.random(POSE_STARTS, random_state=0).as_rotvec():
            res = least_squares(fun, np.concatenate([rv, target]), args=(flip,), method="lm" if
                                i.size + 3 * common.size >= 6 else "trf")
            o = Rotation.from_rotvec(res.x[:3]).as_matrix() @ flip
            fits.append((float(np.sum(res.fun**2)), o, res.x[3:]))
    fits.sort(key=lambda f: f[0])
    chi2, o, t = fits[0]
    dof = i.size + 3 * common.size - 6
    if chi2 > _limit(dof):
        return None
    moved = (p[inside] - cen) @ o.T + t
    for c2, o2, t2 in fits[1:]:
        if c2 > _limit(dof):
            break
        other = (p[inside] - cen) @ o2.T + t2
        if np.sqrt(np.mean(np.sum((other - moved) ** 2, axis=1))) > POSE_DISTINCT * max(size, 1e-300):
            return None  # two distinct poses fit: ambiguous
    # in the cluster's own frame: x -> unit (x - cen / unit) O^T + t
    return o, 1.0, lambda x: (unit * x - cen) @ o.T + t


def _procrustes(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Orthogonal ``O`` (reflections allowed) minimizing ``|b - a O^T|`` (SciPy's, transposed)."""
    return orthogonal_procrustes(a, b)[0].T


def _components(patches: Patches, n: int) -> list:
    """Per connected component of the overlap graph: its mask, O(3) transforms and positions in its own frame."""
    m = len(patches)
    k, l, o_kl, w = _relative_transforms(patches)
    graph = sp.csr_matrix((np.ones(k.size), (k, l)), shape=(m, m))
    _, label = connected_components(graph, directed=False)
    out = []
    for c in np.unique(label).tolist():
        comp = label == c
        r = _synchronize(m, k, l, o_kl, w, comp) if comp.sum() > 1 else _identity(m, comp)
        first = patches.nodes[patches.ptr[np.flatnonzero(comp)[0]]]
        out.append((comp, r, _positions(patches, r, comp, n, np.array([first]), np.zeros((1, 3)))))
    out.sort(key=lambda t: -int(np.isfinite(t[2]).all(axis=1).sum()))
    return out


def _clusters(local: list, ranges) -> list:
    """Components merged, largest first, by the nodes they share; with ``ranges`` each cluster is also
    grown by multilateration in its own frame (:func:`_extend`), which bridges components sharing few nodes."""
    clusters = []
    while local:
        comp, r, ref = local.pop(0)
        rot = np.where(comp[:, None, None], r, np.nan)
        grown = True
        while grown:
            grown = False
            if ranges is not None:
                grown = _extend(ref, *ranges) + _mirror_search(ref, *ranges) > 0
            for idx in range(len(local) - 1, -1, -1):
                c2, r2, p2 = local[idx]
                fit = _align(p2, ref, scale=False)
                if fit is None:
                    continue
                g, _, move = fit
                rot[c2] = g @ r2[c2]
                new = np.isfinite(p2).all(axis=1) & ~np.isfinite(ref).all(axis=1)
                ref[new] = move(p2)[new]
                local.pop(idx)
                grown = True
        clusters.append((rot, ref))
    return clusters


def stitch_patches(patches: Patches, n: int, anchors: np.ndarray, anchor_positions: np.ndarray, *,
                   ranges: tuple[sp.csr_matrix, sp.csr_matrix] | None = None, reference: np.ndarray | None = None,
                   iterations: int = STITCH_ITERATIONS) -> np.ndarray:
    """Global positions from patches (module docstring, steps 2-3); NaN rows for nodes left out.

    Each component of the overlap graph is synchronized in its own frame;
    components are merged, largest first, by the nodes they share into
    clusters (grown by multilateration when ``ranges``, the ``(distance,
    sigma)`` matrices of the patches, are given); each cluster is put in the
    anchors' frame by the known nodes it holds (the anchors, then the nodes
    of clusters already placed; a similarity when the patches are scale-free).
    A cluster that holds only three known nodes is placed up to a reflection
    through their plane; with ``reference`` positions (e.g. the linear
    estimate: its errors are smooth, its handedness right) the reflection
    closer to them is taken when it is clearly closer.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> from optloc.measurements import simulate
    >>> net = random_network(60, n_anchors=8, degree=12, sensors="distance", seed=1, localizable=False)
    >>> p = stitch_patches(range_patches(simulate(net)), net.n, net.anchor_indices,
    ...                    net.positions[net.anchor_indices])
    >>> ok = np.isfinite(p).all(axis=1)
    >>> bool(np.allclose(p[ok], net.positions[ok], atol=1e-6))
    True
    """
    m = len(patches)
    pos = np.full((n, 3), np.nan)
    if not m:
        return pos
    clusters = _clusters(_components(patches, n), ranges)
    known = np.full((n, 3), np.nan)
    known[anchors] = anchor_positions
    rot = np.full((m, 3, 3), np.nan)
    use = np.zeros(m, bool)
    scale = None if patches.scale_free else 1.0
    grown = True
    while grown:
        grown = False
        for crot, ref in clusters:
            done = np.isfinite(crot).all(axis=(1, 2))
            if use[done].any():
                continue
            fit = _align(ref, known, scale=scale is None)
            if fit is None:
                fit = _align_three(ref, known, reference, ranges, scale=scale is None)
            if fit is None:
                continue
            g, s, move = fit
            if scale is None:  # one scale for all patches (one set of ranges), from the first anchored fit
                scale = s
                patches = replace(patches, coords=patches.coords * s)
            rot[done] = g @ crot[done]
            use |= done
            new = np.isfinite(ref).all(axis=1) & ~np.isfinite(known).all(axis=1)
            known[new] = move(ref)[new]
            grown = True
    if not use.any():
        return pos
    ls = _Stitch(patches, use, n, anchors, anchor_positions)
    kk = np.flatnonzero(use)
    ptr = patches.ptr
    owner = np.repeat(np.arange(len(patches)), np.diff(ptr))
    pos = ls.solve(rot)
    extent = float(np.ptp(anchor_positions, axis=0).max()) if anchors.size else 1.0
    for _ in range(iterations):
        # Procrustes of every patch at once: cross-covariances by segment sums over the members
        q = pos[patches.nodes]
        sel = use[owner]
        qc = q - np.stack([np.bincount(owner[sel], q[sel][:, c], minlength=len(patches)) for c in range(3)], 1)[
            owner] / np.diff(ptr)[owner][:, None]
        cross = np.zeros((len(patches), 9))
        prod = (qc[:, :, None] * patches.coords[:, None, :]).reshape(-1, 9)
        for c in range(9):
            cross[:, c] = np.bincount(owner[sel], prod[sel][:, c], minlength=len(patches))
        u, _, vt = np.linalg.svd(cross[kk].reshape(-1, 3, 3))
        rot[kk] = u @ vt
        new = ls.solve(rot)
        moved = float(np.nanmax(np.abs(new - pos)))
        pos = new
        if moved <= STITCH_TOL * extent:
            break
    return pos


def stitched_start(measurements: Measurements, *, sigma: float | None = None, reference: np.ndarray | None = None,
                   iterations: int = STITCH_ITERATIONS) -> np.ndarray:
    """Positions of a range network from stitched patch embeddings (module docstring).

    Parameters
    ----------
    measurements : Measurements
        Records with distance records among them (only those are used).
    sigma : float, optional
        Sigma of distance records without one.
    reference : numpy.ndarray, shape (n, 3), optional
        Positions that choose the reflection of parts held by only three
        anchors (:func:`stitch_patches`), e.g. the linear estimate.
    iterations : int
        Most position / Procrustes alternations.

    Returns
    -------
    numpy.ndarray, shape (n, 3)
        Anchors at their positions; NaN rows for nodes in no stitched patch.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> from optloc.measurements import simulate
    >>> net = random_network(60, n_anchors=8, degree=12, sensors="distance", seed=1, localizable=False)
    >>> p = stitched_start(simulate(net, {"distance": 0.05}, seed=2))
    >>> ok = np.isfinite(p).all(axis=1)
    >>> bool(np.sqrt(np.mean(np.sum((p[ok] - net.positions[ok]) ** 2, axis=1))) < 1.0)
    True
    """
    net = measurements.network
    anchors = net.anchor_indices
    dist, sig, scale_free = _range_matrix(measurements, sigma)
    pos = stitch_patches(_patches(dist, sig, scale_free), net.n, anchors, net.positions[anchors],
                         ranges=(dist, sig), reference=reference, iterations=iterations)
    pos[anchors] = net.positions[anchors]
    _drop_misfits(pos, dist, sig, anchors, scale_free)
    # the nodes in no stitched patch are left to place_by_ranges in the refinement, after the patches' nodes
    # are fitted: placed against this start's errors (a fraction of a unit, more than the ranges' sigmas) a
    # node can take a mirror position that the fit keeps
    return pos


def _place(pos: np.ndarray, dist: sp.csr_matrix, sig: sp.csr_matrix, scale_free: bool, clusters: bool) -> np.ndarray:
    placed = np.isfinite(pos).all(axis=1)
    d = dist.tocoo()
    ok = placed[d.row] & placed[d.col]
    if not ok.any():
        return pos
    s = 1.0
    length = np.linalg.norm(pos[d.row[ok]] - pos[d.col[ok]], axis=1)
    if scale_free:  # the ranges' common scale, from the pairs placed
        s = float(np.median(length / d.data[ok]))
    # the sigmas calibrated on the placed pairs (first-order sigmas of ranges derived from ratios are optimistic)
    z = (length - s * d.data[ok]) / (s * sig.tocoo().data[ok])
    spread = max(1.4826 * float(np.median(np.abs(z - np.median(z)))), 1.0) if z.size >= 10 else 1.0
    sdist, ssig = dist * s, sig * (s * spread)
    while _extend(pos, sdist, ssig) + _mirror_search(pos, sdist, ssig):
        pass
    missing = ~np.isfinite(pos).all(axis=1)
    if clusters and missing.any() and _pose_clusters(pos, dist, sig * spread, scale_free, s, missing):
        while _extend(pos, sdist, ssig) + _mirror_search(pos, sdist, ssig):
            pass
    return pos


def _pose_clusters(pos: np.ndarray, dist: sp.csr_matrix, sig: sp.csr_matrix, scale_free: bool, s: float,
                   missing: np.ndarray) -> int:
    """Place, in place, rigid clusters of patches around the ``missing`` nodes by their ranges to placed nodes.

    A group of nodes joined mostly among themselves reaches the placed ones
    through too few ranges per node for multilateration, yet its patches
    embed it rigidly: each cluster (:func:`_clusters`) is posed as one body
    (:func:`_pose_by_ranges`: its shared nodes and its ranges, checked together).
    Returns the number of nodes placed.
    """
    near = missing | np.asarray((dist[missing] != 0).sum(axis=0)).ravel().astype(bool)
    patches = _patches(dist, sig, scale_free, centres=np.flatnonzero(near))
    if not len(patches):
        return 0
    n = pos.shape[0]
    count = 0
    for _, ref in _clusters(_components(patches, n), (dist, sig)):
        todo = np.isfinite(ref).all(axis=1) & ~np.isfinite(pos).all(axis=1)
        if not todo.any():
            continue
        fit = _pose_by_ranges(ref * s, pos, dist * s, sig * s, 1.0)
        if fit is None:
            continue
        pos[todo] = fit[2](ref * s)[todo]
        count += int(todo.sum())
    return count


def place_by_ranges(measurements: Measurements, positions: np.ndarray, *, sigma: float | None = None) -> np.ndarray:
    """Unlocated nodes placed from the ranges to located ones: multilateration and joint mirror choices.

    Repeatedly, a node with ranges to four or more located nodes that are not
    coplanar is placed by multilateration, and groups of nodes with ranges to
    exactly three are placed at the combination of mirror images that fits
    the ranges among them (:func:`_mirror_search`); then rigid clusters of
    patches around the nodes still unlocated are posed by their ranges to
    located nodes (:func:`_pose_clusters`).  A placement is kept only when it
    fits its ranges, so the located positions should be fitted ones (the
    refinement calls this after fitting the located nodes).  Ratios give ranges up to a scale, taken from the
    located pairs.

    Parameters
    ----------
    measurements : Measurements
        With distance or ratio records (others are ignored).
    positions : numpy.ndarray, shape (n, 3)
        NaN rows for unlocated nodes.
    sigma : float, optional
        Sigma of distance records without one.

    Returns
    -------
    numpy.ndarray, shape (n, 3)
        A copy with the nodes that could be placed filled in.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> from optloc.measurements import simulate
    >>> net = random_network(40, degree=12, sensors="distance", seed=0, localizable=False)
    >>> p = net.positions.copy(); p[net.free[:5]] = np.nan
    >>> bool(np.allclose(place_by_ranges(simulate(net), p)[net.free[:5]], net.positions[net.free[:5]]))
    True
    """
    pos = np.array(positions, float)
    return _place(pos, *_range_matrix(measurements, sigma), clusters=True)


def _drop_misfits(pos: np.ndarray, dist: sp.csr_matrix, sig: sp.csr_matrix, anchors: np.ndarray,
                  scale_free: bool) -> None:
    """Set to NaN, in place, the nodes whose ranges misfit far more than the others'.

    A node's misfit is the :data:`MISFIT_QUANTILE` quantile of the normalized
    residuals of its ranges to placed nodes; a node above
    :data:`MISFIT_FACTOR` times the median over all nodes
    (the stitched start's own error level) is one the stitching got wrong (a
    member mis-embedded in the patches that hold it) and is left to the
    refinement to place.
    """
    placed = np.isfinite(pos).all(axis=1)
    d, sg = dist.tocoo(), sig.tocoo()
    ok = placed[d.row] & placed[d.col]
    if ok.sum() < 10:
        return
    length = np.linalg.norm(pos[d.row[ok]] - pos[d.col[ok]], axis=1)
    s = float(np.median(length / d.data[ok])) if scale_free else 1.0
    z = np.abs(length - s * d.data[ok]) / (s * sg.data[ok])
    rows = d.row[ok]
    order = np.argsort(rows, kind="stable")
    rows, z = rows[order], z[order]
    starts = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
    ends = np.r_[starts[1:], rows.size]
    # an upper quantile, not the median: a misplaced group fits its own ranges, only those leaving it misfit
    score = np.array([np.quantile(z[a:b], MISFIT_QUANTILE) for a, b in zip(starts, ends)])
    who = rows[starts]
    bad = who[(score > MISFIT_FACTOR * np.median(score)) & (ends - starts >= 2)]
    bad = bad[~np.isin(bad, anchors)]
    pos[bad] = np.nan


def _limit(dof: int) -> float:
    """Largest plausible chi-square of a new node's ranges (:data:`PLACED_ERROR` times wider than the test
    of a patch: the placed nodes they reach are not yet at their maximum-likelihood positions)."""
    return PLACED_ERROR**2 * (max(dof, 1) + PATCH_CHI2_SIGMAS * np.sqrt(2.0 * max(dof, 1)))


def _extend(pos: np.ndarray, dist: sp.csr_matrix, sig: sp.csr_matrix) -> int:
    """Place, in place, the nodes with ranges to four or more placed nodes (repeatedly), by multilateration.

    A placement is kept when the node's ranges fit it within
    :data:`PATCH_CHI2_SIGMAS` of their chi-square; nodes with fewer ranges
    (a mirror ambiguity) are left to the refinement.  Returns the number placed.
    """
    count = 0
    grown = True
    while grown:
        grown = False
        placed = np.isfinite(pos).all(axis=1)
        for j in np.flatnonzero(~placed).tolist():
            nb = dist.indices[dist.indptr[j] : dist.indptr[j + 1]]
            dk, sk = dist.data[dist.indptr[j] : dist.indptr[j + 1]], sig.data[sig.indptr[j] : sig.indptr[j + 1]]
            on = placed[nb]
            if on.sum() < 4 or _flat(pos[nb[on]]):
                continue
            pk, dk, sk = pos[nb[on]], dk[on], sk[on]
            a = 2.0 * (pk[1:] - pk[0])
            rhs = (pk[1:] ** 2).sum(1) - (pk[0] ** 2).sum() - dk[1:] ** 2 + dk[0] ** 2
            x = np.linalg.lstsq(a, rhs, rcond=None)[0]
            for _ in range(10):  # Gauss-Newton on the ranges
                e = x - pk
                r = np.linalg.norm(e, axis=1)
                jac = e / np.maximum(r, 1e-300)[:, None] / sk[:, None]
                x = x - np.linalg.lstsq(jac, (r - dk) / sk, rcond=None)[0]
            chi2 = float(np.sum(((np.linalg.norm(x - pk, axis=1) - dk) / sk) ** 2))
            if chi2 > _limit(dk.size - 3):
                continue
            pos[j] = x
            placed[j] = True
            grown = True
            count += 1
    return count


def _trilaterate(c: np.ndarray, r: np.ndarray) -> np.ndarray | None:
    """The two points at ranges ``r`` from three centres ``c`` (mirror images in their plane), or None."""
    ex = c[1] - c[0]
    d = np.linalg.norm(ex)
    if d == 0:
        return None
    ex = ex / d
    v = c[2] - c[0]
    i = ex @ v
    ey = v - i * ex
    j = np.linalg.norm(ey)
    if j <= FLATNESS * max(d, np.linalg.norm(v)):
        return None
    ey = ey / j
    ez = np.cross(ex, ey)
    x = (r[0] ** 2 - r[1] ** 2 + d**2) / (2 * d)
    y = (r[0] ** 2 - r[2] ** 2 + i**2 + j**2) / (2 * j) - i * x / j
    z = np.sqrt(max(r[0] ** 2 - x**2 - y**2, 0.0))
    base = c[0] + x * ex + y * ey
    return np.stack([base + z * ez, base - z * ez])


def _mirror_search(pos: np.ndarray, dist: sp.csr_matrix, sig: sp.csr_matrix) -> int:
    """Place groups of nodes with ranges to exactly three placed nodes, choosing their mirror images jointly.

    Each such node has two candidate positions (:func:`_trilaterate`); for
    each group of them joined by ranges (at most :data:`MIRROR_GROUP`
    nodes) every combination is scored by the chi-square of the ranges
    within the group.  The best is kept when it is plausible
    (:data:`PATCH_CHI2_SIGMAS`) and the runner-up is not.  Returns the
    number placed.
    """
    placed = np.isfinite(pos).all(axis=1)
    cand = {}
    for j in np.flatnonzero(~placed).tolist():
        lo, hi = dist.indptr[j], dist.indptr[j + 1]
        nb = dist.indices[lo:hi]
        on = placed[nb]
        if on.sum() != 3:
            continue
        two = _trilaterate(pos[nb[on]], dist.data[lo:hi][on])
        if two is not None:
            cand[j] = two
    if not cand:
        return 0
    nodes = np.array(sorted(cand))
    sub = dist[nodes][:, nodes]
    _, label = connected_components(sub, directed=False)
    count = 0
    for g in np.unique(label).tolist():
        members = nodes[label == g]
        if members.size < 2 or members.size > MIRROR_GROUP:
            continue
        d = dist[members][:, members].tocoo()
        sg = sig[members][:, members].tocoo()
        keep = d.row < d.col
        a, b, dd, ss = d.row[keep], d.col[keep], d.data[keep], sg.data[keep]
        choice = (np.arange(2 ** members.size)[:, None] >> np.arange(members.size)) & 1  # (C, g)
        pts = np.stack([cand[int(v)] for v in members])  # (g, 2, 3)
        x = pts[np.arange(members.size), choice]  # (C, g, 3)
        chi2 = (((np.linalg.norm(x[:, a] - x[:, b], axis=2) - dd) / ss) ** 2).sum(axis=1)
        order = np.argsort(chi2)
        limit = _limit(a.size)
        if chi2[order[0]] <= limit < chi2[order[1]]:
            pos[members] = x[order[0]]
            count += members.size
    return count


#: Kinds whose records give ranges (a ratio: two, up to the node's scale).
RANGE_KINDS = ("distance", "ratio")


"""Batched ratio-of-distance matrices: the same estimate as
:func:`~optloc.constraints.ratios.ratio_matrix`, for many node sets at once.

All measured facts are first indexed by the adjacency's CSR positions
(:class:`LocalFacts`), so the angle at ``a`` between ``b`` and ``c`` or the
ratio ``d_ab / d_ac`` of many triples is a vectorized lookup.  The log-length
equations of a set of size ``s`` always have the same slots (direct ratios,
side-angle-side, sine rule per triangle); only which slots hold a fact
differs, so the normal matrices (graph Laplacians) of a whole batch come from
one sparse product, their connectivity from the matrix-tree theorem (the
reduced Laplacian of a 0/1-weighted graph has determinant = number of
spanning trees, >= 1 iff connected), and the solve from one stacked
``numpy.linalg.solve``.

Provenance: :class:`LocalFacts` keeps, beside each fact, the global id of the
record(s) it comes from, so ``ratio_matrices(..., return_records=True)``
returns the records each set's estimate read (the rule of
:mod:`~optloc.constraints.ratios`) as CSR arrays, vectorized like the rest.
"""

from __future__ import annotations

from functools import cache
from itertools import combinations

import numpy as np
import scipy.sparse as sp

from ..data_types import ArrayLike
from ..measurements import Measurements
from .ratios import MIN_SINE

__all__ = ["LocalFacts", "ratio_matrices", "embed_batch"]


class LocalFacts:
    """Every node's measured facts, indexed by CSR position of ``(at, to)``.

    Attributes
    ----------
    unit : (nnz, 3) unit ray per measured neighbour (relative position, bearing), NaN if none
    logd : (nnz,) log distance per measured neighbour (relative position, distance), NaN if none
    unit_rec, logd_rec : (nnz,) global id of the record behind ``unit`` / ``logd``, -1 if none
    ang_row, lr_row : flat per-node ``deg x deg`` tables: row of the angle record (-1: none), and
        ``2 * row + flipped`` of the ratio record (``flipped``: the record is ``d_ac / d_ab``)
    ang, lr : the same tables as values (angles, log ratios, NaN if none), made on first use

    The pair tables hold record rows (int32 unless the tables are huge)
    rather than values, which halves their memory and keeps the provenance
    for free.
    """

    def __init__(self, measurements: Measurements) -> None:
        net = measurements.network
        adj = net.adjacency
        self.n = net.n
        self.indptr = adj.indptr.astype(np.int64)
        self.deg = np.diff(self.indptr)
        self.keys = np.repeat(np.arange(self.n, dtype=np.int64), self.deg) * self.n + adj.indices
        nnz = adj.nnz
        itype = np.int32 if 2 * measurements.n_records + 2 < np.iinfo(np.int32).max else np.int64
        self.unit = np.full((nnz, 3), np.nan)
        self.logd = np.full(nnz, np.nan)
        self.unit_rec = np.full(nnz, -1, itype)
        self.logd_rec = np.full(nnz, -1, itype)
        self.off2 = np.concatenate([[0], np.cumsum(self.deg**2)])
        self.ang_row = np.full(int(self.off2[-1]), -1, itype)
        self.lr_row = np.full(int(self.off2[-1]), -1, itype)
        offsets = measurements.offsets
        self._ang_off, self._lr_off = offsets.get("angle", 0), offsets.get("ratio", 0)
        # values by row; the trailing NaN is what row -1 (no record) reads
        self._ang_val = np.full(1, np.nan)
        self._lr_val = np.full(1, np.nan)
        for kind, t in measurements.tables.items():
            ids = (offsets[kind] + np.arange(len(t))).astype(itype)
            if kind in ("relative_position", "bearing"):
                g = self.gpos(t.at, t.to)
                norm = np.linalg.norm(t.value, axis=1)
                self.unit[g] = t.value / norm[:, None]
                self.unit_rec[g] = ids
                if kind == "relative_position":
                    self.logd[g] = np.log(norm)
                    self.logd_rec[g] = ids
            elif kind == "distance":
                g = self.gpos(t.at, t.to)
                self.logd[g] = np.log(t.value)
                self.logd_rec[g] = ids
            elif kind in ("angle", "ratio"):
                rows = np.arange(len(t), dtype=itype)
                f1, f2 = self.flat(t.at, t.to[:, 0], t.to[:, 1]), self.flat(t.at, t.to[:, 1], t.to[:, 0])
                if kind == "angle":
                    self.ang_row[f1] = self.ang_row[f2] = rows
                    self._ang_val = np.concatenate([t.value, [np.nan]])
                else:
                    self.lr_row[f1], self.lr_row[f2] = 2 * rows, 2 * rows + 1
                    v = np.log(t.value)
                    self._lr_val = np.concatenate([np.stack([v, -v], 1).ravel(), [np.nan]])

    @property
    def ang(self) -> np.ndarray:
        """Flat pair table of angle values (NaN: no record)."""
        return self._ang_val[self.ang_row]

    @property
    def lr(self) -> np.ndarray:
        """Flat pair table of log-ratio values (NaN: no record)."""
        return self._lr_val[self.lr_row]

    def gpos(self, a: ArrayLike, b: ArrayLike) -> np.ndarray:
        """CSR position of the measured pair ``(a, b)`` (must be an edge)."""
        return np.searchsorted(self.keys, np.asarray(a, np.int64) * self.n + b)

    def flat(self, a: ArrayLike, b: ArrayLike, c: ArrayLike) -> np.ndarray:
        """Index of the ``(b, c)`` entry of node ``a``'s pair table."""
        return self._flat(a, self.gpos(a, b), self.gpos(a, c))

    def _flat(self, a, gab, gac) -> np.ndarray:
        return self.off2[a] + (gab - self.indptr[a]) * self.deg[a] + (gac - self.indptr[a])

    def angle(self, a: ArrayLike, b: ArrayLike, c: ArrayLike) -> np.ndarray:
        """Angle at ``a`` between the rays to ``b`` and ``c`` (NaN if unknown)."""
        return self.angle_at(a, self.gpos(a, b), self.gpos(a, c))

    def log_ratio(self, a: ArrayLike, b: ArrayLike, c: ArrayLike) -> np.ndarray:
        """``log(d_ab / d_ac)`` as measured at ``a`` (NaN if unknown)."""
        return self.log_ratio_at(a, self.gpos(a, b), self.gpos(a, c))

    def angle_at(self, a: np.ndarray, gab: np.ndarray, gac: np.ndarray, flat: np.ndarray | None = None) -> np.ndarray:
        """:meth:`angle` from CSR positions of ``(a, b)`` and ``(a, c)`` (``flat``: their pair-table index)."""
        cos = np.clip(np.einsum("...k,...k->...", self.unit[gab], self.unit[gac]), -1.0, 1.0)
        th = np.arccos(cos)
        missing = ~np.isfinite(th)
        if missing.any():
            f = flat[missing] if flat is not None else self._flat(a[missing], gab[missing], gac[missing])
            th[missing] = self._ang_val[self.ang_row[f]]
        return th

    def log_ratio_at(self, a: np.ndarray, gab: np.ndarray, gac: np.ndarray,
                     flat: np.ndarray | None = None) -> np.ndarray:
        """:meth:`log_ratio` from CSR positions."""
        out = self.logd[gab] - self.logd[gac]
        missing = ~np.isfinite(out)
        if missing.any():
            f = flat[missing] if flat is not None else self._flat(a[missing], gab[missing], gac[missing])
            out[missing] = self._lr_val[self.lr_row[f]]
        return out


@cache
def _template(s: int):
    """Slots of the log-length equations for sets of size ``s``."""
    pairs = list(combinations(range(s), 2))
    col = np.full((s, s), -1)
    for e, (p, q) in enumerate(pairs):
        col[p, q] = col[q, p] = e
    trip = np.array([(a, b, c) for a in range(s) for b, c in combinations([x for x in range(s) if x != a], 2)])
    tidx = {tuple(t): k for k, t in enumerate(trip.tolist())}
    tri = np.array(list(combinations(range(s), 3)))
    at_a = np.array([tidx[(a, b, c)] for a, b, c in tri.tolist()], dtype=int).reshape(-1)
    at_b = np.array([tidx[(b, a, c)] for a, b, c in tri.tolist()], dtype=int).reshape(-1)
    at_c = np.array([tidx[(c, a, b)] for a, b, c in tri.tolist()], dtype=int).reshape(-1)
    ta, tb, tc = trip.T if len(trip) else (np.zeros(0, int),) * 3
    e1 = np.concatenate([col[ta, tb], col[tb, tc]] + ([col[tri[:, 1], tri[:, 2]], col[tri[:, 0], tri[:, 2]]]
                                                     if len(tri) else []))
    e2 = np.concatenate([col[ta, tc], col[ta, tb]] + ([col[tri[:, 0], tri[:, 1]]] * 2 if len(tri) else []))
    n_e = len(pairs)
    n_s = e1.size
    rows = np.concatenate([e1 * n_e + e1, e2 * n_e + e2, e1 * n_e + e2, e2 * n_e + e1])
    vals = np.concatenate([np.ones(n_s), np.ones(n_s), -np.ones(n_s), -np.ones(n_s)])
    slots = np.tile(np.arange(n_s), 4)
    lap_t = sp.csr_matrix((vals, (rows, slots)), shape=(n_e * n_e, n_s))  # Laplacian = lap_t @ w
    inc_t = sp.csr_matrix((np.concatenate([np.ones(n_s), -np.ones(n_s)]),
                           (np.concatenate([e1, e2]), np.tile(np.arange(n_s), 2))), shape=(n_e, n_s))
    pa, pb = np.array(pairs).T
    tri_of = np.zeros(len(trip), dtype=int)  # triangle of each triple (a bijection with (triangle, vertex))
    for at in (at_a, at_b, at_c):
        tri_of[at] = np.arange(len(tri))
    # triple (a; b, c) -> the ordered pairs (a, b) and (a, c) it reads, as flat indices a * s + b
    pair_t = sp.csr_matrix((np.ones(2 * len(trip)), (np.concatenate([ta * s + tb, ta * s + tc]),
                                                     np.tile(np.arange(len(trip)), 2))), shape=(s * s, len(trip)))
    return trip, tri, at_a, at_b, at_c, lap_t, inc_t, pa, pb, (tri_of, pair_t)


def ratio_matrices(facts: LocalFacts, sets: np.ndarray, *, return_records: bool = False) -> tuple:
    """Squared-distance matrices (up to scale) of many node sets of equal size.

    Parameters
    ----------
    facts : LocalFacts
    sets : (B, s) int array of mutually adjacent nodes.
    return_records : bool
        Also return the records each determined set's estimate read.

    Returns
    -------
    d2 : (B, s, s) with ``d2[:, 0, 1] = 1`` where determined.
    ok : (B,) bool, which sets the measurements determine.
    records : tuple (ptr, idx)
        Only with ``return_records``: CSR arrays, row ``b`` the increasing
        global record ids of set ``b`` (empty where not ``ok``).

    Examples
    --------
    >>> from optloc.network import Network
    >>> from optloc.measurements import simulate
    >>> net = Network([[0, 0, 0], [3, 0, 0], [0, 4, 0]], [(0, 1), (1, 2), (0, 2)], anchors=[0],
    ...               sensors="angle", seed=0)
    >>> d2, ok, (ptr, idx) = ratio_matrices(LocalFacts(simulate(net)), np.array([[0, 1, 2]]), return_records=True)
    >>> bool(ok[0]), round(float(d2[0, 1, 2]), 9), idx[ptr[0] : ptr[1]].tolist()
    (True, 2.777777778, [0, 1, 2])
    """
    sets = np.asarray(sets, np.int64)
    nb, s = sets.shape
    trip, tri, at_a, at_b, at_c, lap_t, inc_t, pa, pb, prov = _template(s)
    # CSR position of every ordered pair of the set, looked up once (the
    # diagonal is meaningless and never read)
    gp = facts.gpos(sets[:, :, None], sets[:, None, :])
    ta = sets[:, trip[:, 0]]
    gab, gac = gp[:, trip[:, 0], trip[:, 1]], gp[:, trip[:, 0], trip[:, 2]]
    flat = facts._flat(ta, gab, gac)  # pair-table index of every triple, shared by the look-ups
    theta = facts.angle_at(ta, gab, gac, flat)
    lr = facts.log_ratio_at(ta, gab, gac, flat)
    # direct ratios at a vertex
    v1 = lr
    # side-angle-side at a vertex: d_bc / d_ab from rho = d_ac / d_ab and the angle
    rho = np.exp(-lr)
    third = 1.0 + rho * rho - 2.0 * rho * np.cos(theta)
    ok2 = np.isfinite(third) & (third > MIN_SINE)
    v2 = 0.5 * np.log(np.where(ok2, third, 1.0))
    vals, valid = [v1, v2], [np.isfinite(v1), ok2]
    cnt = None
    if len(tri):
        th = np.stack([theta[:, at_a], theta[:, at_b], theta[:, at_c]])  # (3, B, T3)
        known = np.isfinite(th)
        cnt = known.sum(axis=0)
        total = np.where(known, th, 0.0).sum(axis=0)
        th = np.where(cnt == 3, th - (total - np.pi) / 3.0, np.where(known, th, np.pi - total))
        sines = np.sin(th)
        ok3 = (cnt >= 2) & (th.min(axis=0) > 0) & (sines.min(axis=0) >= MIN_SINE)
        safe = np.where(ok3, sines, 1.0)
        vals += [np.log(safe[0] / safe[2]), np.log(safe[1] / safe[2])]
        valid += [ok3, ok3]
    w = np.concatenate(valid, axis=1).astype(float)  # (B, slots)
    v = np.where(w > 0, np.concatenate(vals, axis=1), 0.0)
    n_e = pa.size
    lap = (lap_t @ w.T).T.reshape(nb, n_e, n_e)
    rhs = (inc_t @ (w * v).T).T
    red = lap[:, 1:, 1:]
    sign, logdet = np.linalg.slogdet(red) if n_e > 1 else (np.ones(nb), np.zeros(nb))
    ok = (sign > 0) & (logdet > np.log(0.5)) & (w.sum(axis=1) > 0)
    x = np.zeros((nb, n_e))
    if n_e > 1 and ok.any():
        x[ok, 1:] = np.linalg.solve(red[ok], rhs[ok, 1:, None])[..., 0]
    d2 = np.zeros((nb, s, s))
    d2[:, pa, pb] = d2[:, pb, pa] = np.exp(2.0 * x)
    if not return_records:
        return d2, ok
    return d2, ok, _set_records(facts, ok, gp, gab, gac, flat, cnt, prov)


def _set_records(facts: LocalFacts, ok, gp, gab, gac, flat, cnt, prov) -> tuple[np.ndarray, np.ndarray]:
    """CSR record ids per set: log ratios that are known, angles that an equation takes (module rule).

    Per triple ``(a; b, c)`` the angle and the log ratio come either from
    per-pair records (vectors, distances at ``(a, b)`` and ``(a, c)``) or from
    one pair record at ``a`` (angle, ratio).  Per-pair records are collected
    per ordered pair of the set (one sparse product marks the pairs some
    used fact reads), pair records per triple, so every id appears once and
    no per-set deduplication is needed.
    """
    tri_of, pair_t = prov
    keep = np.flatnonzero(ok)
    ptr = np.zeros(ok.size + 1, np.int64)
    if not keep.size:
        return ptr, np.empty(0, np.int64)
    gb, gc, f = gab[keep], gac[keep], flat[keep]
    itype = facts.unit_rec.dtype
    vec = (facts.unit_rec[gb] >= 0) & (facts.unit_rec[gc] >= 0)
    dist = (facts.logd_rec[gb] >= 0) & (facts.logd_rec[gc] >= 0)
    row, code = facts.ang_row[f], facts.lr_row[f]
    ang_id = np.where(~vec & (row >= 0), row + itype.type(facts._ang_off), itype.type(-1))
    lr_id = np.where(~dist & (code >= 0), code // 2 + itype.type(facts._lr_off), itype.type(-1))
    lr_known = dist | (lr_id >= 0)
    th_used = vec | (ang_id >= 0)
    th_used &= lr_known | (cnt[keep][:, tri_of] >= 2) if cnt is not None else lr_known
    ang_id[~th_used] = -1
    # ordered pairs (a, b) whose vector / distance record a used fact reads
    s = gp.shape[1]
    unit_used = (pair_t @ (th_used & vec).T.astype(np.float32)).T > 0  # (B', s * s)
    logd_used = (pair_t @ (lr_known & dist).T.astype(np.float32)).T > 0
    g = gp[keep].reshape(keep.size, s * s)
    g = np.where(unit_used | logd_used, g, 0)  # the diagonal of gp is meaningless; it is never used
    u_id = np.where(unit_used, facts.unit_rec[g], -1)
    d_id = facts.logd_rec[g]
    d_id = np.where(logd_used & (d_id != u_id), d_id, -1)  # a relative position is both: once
    ids = np.sort(np.concatenate([u_id, d_id, ang_id, lr_id], axis=1).astype(itype, copy=False), axis=1)
    found = ids >= 0
    ptr[keep + 1] = found.sum(axis=1)
    return np.cumsum(ptr), ids[found].astype(np.int64)


def embed_batch(d2: np.ndarray) -> np.ndarray:
    """Classical MDS of a stack of squared-distance matrices into 3-D, ``(B, s, 3)``."""
    nb, s, _ = d2.shape
    j = np.eye(s) - 1.0 / s
    x = -0.5 * j @ d2 @ j
    w, v = np.linalg.eigh(0.5 * (x + np.transpose(x, (0, 2, 1))))
    w, v = w[:, ::-1][:, :3], v[:, :, ::-1][:, :, :3]
    coords = v * np.sqrt(np.clip(w, 0.0, None))[:, None, :]
    if s < 3:
        coords = np.concatenate([coords, np.zeros((nb, s, 3 - coords.shape[2]))], axis=2)
    return coords

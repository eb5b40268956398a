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

from collections.abc import Callable
from functools import cache
from itertools import combinations

import numpy as np
import scipy.sparse as sp

from ..data_types import ArrayLike
from ..measurements import Measurements
from .ratios import MIN_SINE

__all__ = ["LocalFacts", "ratio_matrices", "embed_batch", "log_length_covariance", "side_pairs"]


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
    eq = _equations(facts, sets)
    d2, ok = eq["d2"], eq["ok"]
    if not return_records:
        return d2, ok
    return d2, ok, _set_records(facts, ok, eq["gp"], eq["gab"], eq["gac"], eq["flat"], eq["cnt"], eq["prov"])


def _equations(facts: LocalFacts, sets: np.ndarray) -> dict:
    """The log-length equations of every set and their least-squares solution (intermediates kept)."""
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
    return dict(d2=d2, ok=ok, gp=gp, gab=gab, gac=gac, flat=flat, cnt=cnt, prov=prov, theta=theta, lr=lr,
                rho=rho, third=third, w=w, red=red, th_fixed=th if len(tri) else None, s=s, nb=nb)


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


def _fact_scales(facts: LocalFacts, record_sigma: np.ndarray) -> dict:
    """Per CSR position: noise scale of the direction (``alpha``) and of the log distance (``beta``).

    A record's noise is written with three independent unit normals
    ``xi`` per measured pair ``(a, b)`` (ambient coordinates in ``a``'s
    frame): a relative position is ``e + sigma xi``, so ``d log d = (sigma /
    d) u . xi`` and ``d u = (sigma / d) (I - u u^T) xi``; a bearing moves by
    ``(sigma / sqrt 2) (I - u u^T) xi`` (``sigma^2 / 2`` per tangent
    direction, as :func:`~optloc.measurements.simulate` draws it); a
    distance by ``sigma u . xi`` with any unit ``u``.  Pair records (angle,
    ratio) have one normal of their own.
    """
    key = ("fact_scales", id(record_sigma))
    cache = facts.__dict__.setdefault("_scales", {})
    if key in cache:
        return cache[key]
    sig = np.asarray(record_sigma, float)
    ur, lr_ = facts.unit_rec.astype(np.int64), facts.logd_rec.astype(np.int64)
    d = np.exp(np.where(np.isfinite(facts.logd), facts.logd, 0.0))
    bearing = (ur >= 0) & (lr_ != ur)
    alpha = np.where(ur >= 0, sig[np.maximum(ur, 0)], 0.0)
    alpha = np.where(bearing, alpha / np.sqrt(2.0), alpha / d)
    beta = np.where(lr_ >= 0, sig[np.maximum(lr_, 0)] / d, 0.0)
    unit = np.where(np.isfinite(facts.unit), facts.unit, np.array([1.0, 0.0, 0.0]))  # distance nodes: any u
    ang_sig = np.concatenate([sig[facts._ang_off + np.arange(facts._ang_val.size - 1)], [0.0]]) \
        if facts._ang_val.size > 1 else np.zeros(1)
    nrat = (facts._lr_val.size - 1) // 2
    lr_sig = np.concatenate([np.repeat(sig[facts._lr_off + np.arange(nrat)], 2), [0.0]]) if nrat else np.zeros(1)
    cache.clear()  # one sigma vector at a time
    cache[key] = out = dict(alpha=alpha, beta=beta, unit=unit, ang_sig=ang_sig, lr_sig=lr_sig)
    return out


def log_length_covariance(facts: LocalFacts, sets: ArrayLike, record_sigma: ArrayLike,
                          project: Callable | None = None) -> tuple:
    """First-order covariance of the log side lengths that :func:`ratio_matrices` estimates.

    The estimate ``x`` (log side lengths, ``x_0 = 0`` fixes the scale) is
    the least-squares solution of the log-length equations ``L x = B^T W
    v(y)``; to first order ``dx = L^+ B^T W (dv / dy) dy``, with ``dv /
    dy`` analytic (direct ratios, side-angle-side, sine rule with the
    angle-sum correction) and the records' noise as in
    :func:`_fact_scales`.  Records of one vertex share its facts, so the
    covariance is summed over the noise coordinates of the set, not fact
    by fact.

    Parameters
    ----------
    facts : LocalFacts
    sets : (B, s) int array of mutually adjacent nodes.
    record_sigma : (n_records,) sigma of every record by global id.
    project : callable, optional
        ``project(d2, ok) -> (B, p, n_e)``: linear functionals ``G`` of
        ``x``; the covariance of ``G x`` is returned instead of the whole
        ``n_e x n_e`` one (cheaper when ``p < n_e``).

    Returns
    -------
    d2 : (B, s, s) squared-distance matrices (as :func:`ratio_matrices`).
    ok : (B,) bool, which sets the measurements determine.
    cov : (B, n_e, n_e) covariance of the log lengths, sides numbered as
        ``itertools.combinations(range(s), 2)`` (row and column 0 are zero),
        or ``(B, p, p)`` of ``G x`` with ``project``; zero where not ``ok``.

    Examples
    --------
    >>> from optloc.network import Network
    >>> from optloc.measurements import simulate
    >>> net = Network([[0, 0, 0], [3, 0, 0], [0, 4, 0]], [(0, 1), (1, 2), (0, 2)], anchors=[0],
    ...               sensors="distance", seed=0)
    >>> meas = simulate(net, {"distance": 0.03})
    >>> d2, ok, cov = log_length_covariance(LocalFacts(meas), np.array([[0, 1, 2]]), np.full(6, 0.03))
    >>> bool(ok[0]), cov.shape, bool(cov[0, 1, 1] > 0)
    (True, (1, 3, 3), True)
    """
    eq = _equations(facts, sets)
    sc = _fact_scales(facts, np.asarray(record_sigma, float))
    s, nb = eq["s"], eq["nb"]
    trip, tri, at_a, at_b, at_c, lap_t, inc_t, pa, pb, _ = _template(s)
    n_e, nt = pa.size, len(trip)
    ok = eq["ok"]
    gfun = project(eq["d2"], ok) if project is not None else np.broadcast_to(np.eye(n_e), (nb, n_e, n_e))
    npr = gfun.shape[1]
    cov = np.zeros((nb, npr, npr))
    if n_e < 2 or not ok.any():
        return eq["d2"], ok, cov
    keep = np.flatnonzero(ok)
    w = eq["w"][keep]
    # u = G L^-1 (gauge: x_0 = 0); then d(G x) / d(slot) = w_s (u[e1_s] - u[e2_s])
    u = np.zeros((keep.size, npr, n_e))
    u[:, :, 1:] = np.swapaxes(np.linalg.solve(eq["red"][keep], np.swapaxes(gfun[keep][:, :, 1:], 1, 2)), 1, 2)
    inc = inc_t.tocsc()
    e_plus = inc.indices[inc.indptr[:-1]]  # each slot column has one +1 (e1) then one -1 (e2)
    e_minus = inc.indices[inc.indptr[:-1] + 1]
    sign = inc.data[inc.indptr[:-1]]
    e1 = np.where(sign > 0, e_plus, e_minus)
    e2 = np.where(sign > 0, e_minus, e_plus)
    z = (u[:, :, e1] - u[:, :, e2]) * w[:, None, :]
    z1, z2 = z[:, :, :nt], z[:, :, nt : 2 * nt]
    th = np.nan_to_num(eq["theta"][keep])
    rho, third = np.nan_to_num(eq["rho"][keep]), eq["third"][keep]
    third = np.where(np.isfinite(third) & (third > 0), third, 1.0)
    # side-angle-side: v2 = log(1 + rho^2 - 2 rho cos t) / 2, rho = exp(-lr)
    c_lr = 0.5 / third * (2 * rho - 2 * np.cos(th)) * (-rho)
    c_th = 0.5 / third * 2 * rho * np.sin(th)
    a_lr = z1 + z2 * c_lr[:, None, :]
    a_th = z2 * c_th[:, None, :]
    if len(tri):
        ntri = len(tri)
        zs1, zs2 = z[:, :, 2 * nt : 2 * nt + ntri], z[:, :, 2 * nt + ntri :]
        thf = eq["th_fixed"][:, keep]  # (3, B, T3) corrected angles
        with np.errstate(divide="ignore", invalid="ignore"):
            cot = np.nan_to_num(np.cos(thf) / np.sin(thf), nan=0.0, posinf=0.0, neginf=0.0)
        gs = np.stack([zs1 * cot[0][:, None], zs2 * cot[1][:, None], -(zs1 + zs2) * cot[2][:, None]], axis=-1)
        known = np.isfinite(np.stack([eq["theta"][keep][:, at] for at in (at_a, at_b, at_c)], axis=-1))
        cnt = known.sum(axis=-1)
        kf = known.astype(float)
        corr = np.where((cnt == 3)[..., None, None], np.eye(3) - 1.0 / 3.0,
                        np.eye(3) * kf[..., None, :] - (1.0 - kf)[..., :, None] * kf[..., None, :])
        corr = np.where((cnt >= 2)[..., None, None], corr, 0.0)  # (B, T3, 3, 3): d corrected / d raw
        gr = np.einsum("bptj,btjk->bptk", gs, corr)
        for k, at in enumerate((at_a, at_b, at_c)):
            a_th[:, :, at] += gr[:, :, :, k]
    # facts -> noise coordinates: three normals per measured pair (a, b), one per angle / ratio record
    gab, gac, flat = eq["gab"][keep], eq["gac"][keep], eq["flat"][keep]
    vec = (facts.unit_rec[gab] >= 0) & (facts.unit_rec[gac] >= 0)
    dist = (facts.logd_rec[gab] >= 0) & (facts.logd_rec[gac] >= 0)
    ub, uc = sc["unit"][gab], sc["unit"][gac]
    cos = np.clip(np.einsum("btk,btk->bt", ub, uc), -1.0, 1.0)
    sin = np.sqrt(np.clip(1.0 - cos**2, 1e-24, None))
    p_th = np.where(~vec, sc["ang_sig"][facts.ang_row[flat]], 0.0)
    p_lr = np.where(~dist, sc["lr_sig"][facts.lr_row[flat]], 0.0)
    # pair (a, x), other ray y: d theta(a; x, y) = -alpha_x / sin (u_ay - cos u_ax) . xi_ax, d lr = beta_x u_ax . xi_ax;
    # summed over y as (s, s, s) tensors so the 3-vectors enter once, by a matmul with the rays u_ay
    fth = np.where(vec, 1.0 / sin, 0.0)
    fx = np.zeros((keep.size, npr, s**3))
    rx = np.zeros((keep.size, npr, s**3))
    cx = np.zeros((keep.size, s**3))
    ib, ic = _tensor_index(s)
    fx[:, :, ib] = a_th * (-sc["alpha"][gab] * fth)[:, None]
    fx[:, :, ic] = a_th * (-sc["alpha"][gac] * fth)[:, None]
    rx[:, :, ib] = a_lr * np.where(dist, sc["beta"][gab], 0.0)[:, None]
    rx[:, :, ic] = -a_lr * np.where(dist, sc["beta"][gac], 0.0)[:, None]
    cx[:, ib] = cx[:, ic] = cos
    fx = fx.reshape(keep.size, npr, s, s, s)
    rays = np.zeros((keep.size, s * s, 3))
    rays[:, (trip[:, 0] * s + trip[:, 1])] = ub
    rays[:, (trip[:, 0] * s + trip[:, 2])] = uc
    rays = rays.reshape(keep.size, 1, s, s, 3)
    radial = (rx.reshape(fx.shape) - fx * cx.reshape(keep.size, 1, s, s, s)).sum(axis=4)  # along u_ax
    gdir = (fx @ rays + radial[..., None] * rays).reshape(keep.size, npr, -1)
    gpair = a_th * p_th[:, None] + a_lr * p_lr[:, None]
    cov[keep] = gdir @ np.swapaxes(gdir, 1, 2) + gpair @ np.swapaxes(gpair, 1, 2)
    return eq["d2"], ok, cov


@cache
def _tensor_index(s: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat ``(a, x, y)`` index of each triple ``(a; b, c)`` as ``(a, b, c)`` and as ``(a, c, b)``."""
    trip = _template(s)[0].reshape(-1, 3)
    a, b, c = trip.T
    return a * s * s + b * s + c, a * s * s + c * s + b


def side_pairs(s: int) -> tuple[np.ndarray, np.ndarray]:
    """The sides ``(pa[e], pb[e])`` of a set of size ``s``, numbered as :func:`log_length_covariance` numbers them.

    Examples
    --------
    >>> pa, pb = side_pairs(3)
    >>> pa.tolist(), pb.tolist()
    ([0, 0, 1], [1, 2, 2])
    """
    _, _, _, _, _, _, _, pa, pb, _ = _template(int(s))
    return pa, pb

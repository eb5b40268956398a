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
"""

from __future__ import annotations

from functools import lru_cache
from itertools import combinations

import numpy as np
import scipy.sparse as sp

from ..measurements import Measurements
from .ratios import MIN_SINE

__all__ = ["LocalFacts", "ratio_matrices", "embed_batch"]


class LocalFacts:
    """Every node's measured facts, indexed by CSR position of ``(at, to)``.

    Attributes
    ----------
    unit : (nnz, 3) unit ray per measured neighbour (relative position, bearing), NaN if none
    logd : (nnz,) log distance per measured neighbour (relative position, distance), NaN if none
    ang, lr : flat per-node ``deg x deg`` tables of angle records and log ratio records
    """

    def __init__(self, measurements: Measurements) -> None:
        net = measurements.network
        adj = net.adjacency
        self.n = net.n
        self.indptr = adj.indptr.astype(np.int64)
        self.deg = np.diff(self.indptr)
        self.keys = np.repeat(np.arange(self.n, dtype=np.int64), self.deg) * self.n + adj.indices
        nnz = adj.nnz
        self.unit = np.full((nnz, 3), np.nan)
        self.logd = np.full(nnz, np.nan)
        self.off2 = np.concatenate([[0], np.cumsum(self.deg**2)])
        self.ang = np.full(int(self.off2[-1]), np.nan)
        self.lr = np.full(int(self.off2[-1]), np.nan)
        for kind, t in measurements.tables.items():
            if kind in ("relative_position", "bearing"):
                g = self.gpos(t.at, t.to)
                norm = np.linalg.norm(t.value, axis=1)
                self.unit[g] = t.value / norm[:, None]
                if kind == "relative_position":
                    self.logd[g] = np.log(norm)
            elif kind == "distance":
                self.logd[self.gpos(t.at, t.to)] = np.log(t.value)
            elif kind in ("angle", "ratio"):
                table = self.ang if kind == "angle" else self.lr
                v = t.value if kind == "angle" else np.log(t.value)
                f1, f2 = self.flat(t.at, t.to[:, 0], t.to[:, 1]), self.flat(t.at, t.to[:, 1], t.to[:, 0])
                table[f1] = v
                table[f2] = v if kind == "angle" else -v

    def gpos(self, a, b) -> np.ndarray:
        """CSR position of the measured pair ``(a, b)`` (must be an edge)."""
        return np.searchsorted(self.keys, np.asarray(a, np.int64) * self.n + b)

    def flat(self, a, b, c) -> np.ndarray:
        """Index of the ``(b, c)`` entry of node ``a``'s pair table."""
        return self._flat(a, self.gpos(a, b), self.gpos(a, c))

    def _flat(self, a, gab, gac) -> np.ndarray:
        return self.off2[a] + (gab - self.indptr[a]) * self.deg[a] + (gac - self.indptr[a])

    def angle(self, a, b, c) -> np.ndarray:
        """Angle at ``a`` between the rays to ``b`` and ``c`` (NaN if unknown)."""
        return self.angle_at(a, self.gpos(a, b), self.gpos(a, c))

    def log_ratio(self, a, b, c) -> np.ndarray:
        """``log(d_ab / d_ac)`` as measured at ``a`` (NaN if unknown)."""
        return self.log_ratio_at(a, self.gpos(a, b), self.gpos(a, c))

    def angle_at(self, a, gab, gac) -> np.ndarray:
        """:meth:`angle` from CSR positions of ``(a, b)`` and ``(a, c)``."""
        cos = np.clip(np.einsum("...k,...k->...", self.unit[gab], self.unit[gac]), -1.0, 1.0)
        th = np.arccos(cos)
        missing = ~np.isfinite(th)
        if missing.any():
            th[missing] = self.ang[self._flat(a[missing], gab[missing], gac[missing])]
        return th

    def log_ratio_at(self, a, gab, gac) -> np.ndarray:
        """:meth:`log_ratio` from CSR positions."""
        out = self.logd[gab] - self.logd[gac]
        missing = ~np.isfinite(out)
        if missing.any():
            out[missing] = self.lr[self._flat(a[missing], gab[missing], gac[missing])]
        return out


@lru_cache(maxsize=None)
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
    return trip, tri, at_a, at_b, at_c, lap_t, inc_t, pa, pb


def ratio_matrices(facts: LocalFacts, sets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Squared-distance matrices (up to scale) of many node sets of equal size.

    Parameters
    ----------
    facts : LocalFacts
    sets : (B, s) int array of mutually adjacent nodes.

    Returns
    -------
    d2 : (B, s, s) with ``d2[:, 0, 1] = 1`` where determined.
    ok : (B,) bool, which sets the measurements determine.
    """
    sets = np.asarray(sets, np.int64)
    nb, s = sets.shape
    trip, tri, at_a, at_b, at_c, lap_t, inc_t, pa, pb = _template(s)
    # CSR position of every ordered pair of the set, looked up once (the
    # diagonal is meaningless and never read)
    gp = facts.gpos(sets[:, :, None], sets[:, None, :])
    ta = sets[:, trip[:, 0]]
    gab, gac = gp[:, trip[:, 0], trip[:, 1]], gp[:, trip[:, 0], trip[:, 2]]
    theta = facts.angle_at(ta, gab, gac)
    lr = facts.log_ratio_at(ta, gab, gac)
    # direct ratios at a vertex
    v1 = lr
    # side-angle-side at a vertex: d_bc / d_ab from rho = d_ac / d_ab and the angle
    rho = np.exp(-lr)
    third = 1.0 + rho * rho - 2.0 * rho * np.cos(theta)
    ok2 = np.isfinite(third) & (third > MIN_SINE)
    v2 = 0.5 * np.log(np.where(ok2, third, 1.0))
    vals, valid = [v1, v2], [np.isfinite(v1), ok2]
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
    return d2, ok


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

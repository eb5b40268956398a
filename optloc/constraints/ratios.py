"""Ratio-of-distance matrices from mixed measurements (Case 2.2).

fang2020-mixed-measurements section IV-B, Case 2.2, builds the matrix
``D_r = D / d_ij^2`` (34) of a node and its neighbours from the triangles
among them: two angles of a triangle give its shape by the sine rule
((a1), (a2), (b1), (b2)), two side ratios give it directly ((a3), (a4),
(b3), (b4)).  Here every available fact becomes a linear equation on the
logarithms of the side lengths and the equations of all triangles in the set
are solved together by least squares, which fixes every ratio when the facts
connect all sides and averages redundant facts under noise.

The printed sine-rule ratios have slips.  In the triangle ``(i, j, l)`` with
angle ``t_i`` at ``i`` (between the rays to ``j`` and ``l``) and so on, the
sine rule gives ``d_il / d_ij = sin t_j / sin t_l`` and
``d_jl / d_ij = sin t_i / sin t_l``; the paper prints the second as
``sin t_j / sin t_j`` (case (a1)/(b2)) and ``sin t_i / sin t_j`` (case (b1)).
A bearing node knows ``cos t_i = g_ij^T g_il`` (a cosine, not the angle the
paper writes): ``t_i = arccos(g_ij^T g_il)``.

Provenance.  A set's estimate uses, for every vertex ``a`` and pair ``b, c``
of the others: the log ratio ``log(d_ab / d_ac)`` (the two vector or two
distance records at ``a``, or one ratio record), and the angle at ``a``
(the two vector records, or one angle record) when a side-angle-side or a
sine-rule equation takes it, i.e. when the ratio at that vertex is known or
the triangle ``(a, b, c)`` has at least two known angles.  Those records are
the provenance of the constraints built from the set (``return_records``).
Equations a tolerance rejects (``MIN_SINE``) still count: a change of their
records could bring them back.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import combinations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from ..measurements import Measurements

__all__ = ["ratio_matrix", "MIN_SINE"]

#: Triangles whose sine-rule denominators fall below this are colinear as far
#: as angles can tell, and give no ratio (angles of a flat triangle carry no
#: shape information).
MIN_SINE = 1e-9


def _angle(local: dict, b: int, c: int) -> tuple[float | None, tuple]:
    """Angle at vertex ``a`` between ``b`` and ``c``, and the ids of the records it comes from."""
    vec = local["vectors"]
    if b in vec and c in vec:
        u, v = vec[b], vec[c]
        cos = float(u @ v) / float(np.linalg.norm(u) * np.linalg.norm(v))
        ids = local["ids"]["vectors"]
        return float(np.arccos(np.clip(cos, -1.0, 1.0))), (ids[b], ids[c])
    key = (b, c) if b < c else (c, b)
    if key in local["angle"]:
        return local["angle"][key], (local["ids"]["angle"][key],)
    return None, ()


def _log_ratio(local: dict, b: int, c: int) -> tuple[float | None, tuple]:
    """``log(d_ab / d_ac)`` from what vertex ``a`` measured, if anything, and the ids of its records."""
    vec, dist, ids = local["vectors"], local["distance"], local["ids"]
    if local["kind"] == "relative_position" and b in vec and c in vec:
        return float(np.log(np.linalg.norm(vec[b]) / np.linalg.norm(vec[c]))), (ids["vectors"][b],
                                                                                 ids["vectors"][c])
    if b in dist and c in dist:
        return float(np.log(dist[b] / dist[c])), (ids["distance"][b], ids["distance"][c])
    if b < c and (b, c) in local["ratio"]:
        return float(np.log(local["ratio"][(b, c)])), (ids["ratio"][(b, c)],)
    if c < b and (c, b) in local["ratio"]:
        return -float(np.log(local["ratio"][(c, b)])), (ids["ratio"][(c, b)],)
    return None, ()


def ratio_matrix(measurements: Measurements, nodes: Sequence[int], *, return_records: bool = False):
    """Squared-distance matrix of ``nodes`` up to scale, from measurements only.

    Parameters
    ----------
    measurements : Measurements
        The network's measurements.
    nodes : sequence of int
        A set of mutually adjacent nodes.
    return_records : bool
        Also return the global ids of the records the estimate used (module
        docstring).

    Returns
    -------
    numpy.ndarray or None
        ``(s, s)`` matrix ``d_ab^2 / d_01^2`` (``D_r`` of eq. (34)), or None
        when the measurements do not fix every ratio.
    records : numpy.ndarray
        Only with ``return_records``: increasing record ids (empty with None).

    Examples
    --------
    >>> from optloc.network import Network
    >>> from optloc.measurements import simulate
    >>> net = Network([[0, 0, 0], [3, 0, 0], [0, 4, 0]], [(0, 1), (1, 2), (0, 2)],
    ...               anchors=[0], sensors="angle", seed=0)
    >>> d2 = ratio_matrix(simulate(net), [0, 1, 2])
    >>> bool(np.allclose(d2[1, 2], 25 / 9))
    True
    >>> _, ids = ratio_matrix(simulate(net), [0, 1, 2], return_records=True)
    >>> ids.tolist()  # the angle record at each vertex (sine rule)
    [0, 1, 2]
    """
    nodes = list(nodes)
    s = len(nodes)
    pairs = list(combinations(range(s), 2))
    col = {p: c for c, p in enumerate(pairs)}

    def edge(a: int, b: int) -> int:
        return col[(a, b) if a < b else (b, a)]

    rows: list[tuple[int, int, float]] = []  # x_e1 - x_e2 = value
    locals_ = [measurements.local(v) for v in nodes]
    angles = {}
    used: list = []  # ids of the records the equations read
    angle_ids = {}
    for a in range(s):
        others = [b for b in range(s) if b != a]
        for b, c in combinations(others, 2):
            lr, lr_ids = _log_ratio(locals_[a], nodes[b], nodes[c])
            if lr is not None:
                rows.append((edge(a, b), edge(a, c), lr))
                used += lr_ids
            th, th_ids = _angle(locals_[a], nodes[b], nodes[c])
            if th is not None:
                angles[(a, b, c)] = angles[(a, c, b)] = th
                angle_ids[(a, b, c)] = angle_ids[(a, c, b)] = th_ids
                if lr is not None:  # side-angle-side at one vertex
                    used += th_ids
                    rho = np.exp(-lr)  # d_ac / d_ab
                    third = 1.0 + rho * rho - 2.0 * rho * np.cos(th)
                    if third > MIN_SINE:
                        rows.append((edge(b, c), edge(a, b), 0.5 * float(np.log(third))))
    for a, b, c in combinations(range(s), 3):
        th = [angles.get((a, b, c)), angles.get((b, a, c)), angles.get((c, a, b))]
        known = [t is not None for t in th]
        if sum(known) < 2:
            continue
        for key in ((a, b, c), (b, a, c), (c, a, b)):
            used += angle_ids.get(key, ())
        if all(known):
            shift = (sum(th) - np.pi) / 3.0
            th = [t - shift for t in th]
        else:
            missing = known.index(False)
            th[missing] = np.pi - sum(t for t in th if t is not None)
        sines = np.sin(np.asarray(th, dtype=float))
        if min(th) <= 0 or sines.min() < MIN_SINE:
            continue
        # side opposite a is (b, c), opposite b is (a, c), opposite c is (a, b)
        rows.append((edge(b, c), edge(a, b), float(np.log(sines[0] / sines[2]))))
        rows.append((edge(a, c), edge(a, b), float(np.log(sines[1] / sines[2]))))
    d2 = _solve(rows, pairs, col, s)
    if not return_records:
        return d2
    return d2, (np.unique(np.asarray(used, dtype=np.int64)) if d2 is not None else np.empty(0, np.int64))


def _solve(rows: list, pairs: list, col: dict, s: int) -> np.ndarray | None:
    """Least-squares log side lengths from the equations ``rows`` (None when they do not fix all ratios)."""
    if not rows:
        return None if s > 1 else np.zeros((1, 1))
    # Every row reads x_e1 - x_e2 = v: an incidence matrix, so the normal
    # matrix is the Laplacian of the graph on sides linked by a fact, and all
    # ratios are fixed exactly when that graph is connected.
    n_e = len(pairs)
    e1 = np.array([r[0] for r in rows])
    e2 = np.array([r[1] for r in rows])
    v = np.array([r[2] for r in rows])
    lap = np.zeros((n_e, n_e))
    np.add.at(lap, (e1, e1), 1.0)
    np.add.at(lap, (e2, e2), 1.0)
    np.add.at(lap, (e1, e2), -1.0)
    np.add.at(lap, (e2, e1), -1.0)
    ncomp, _ = connected_components(csr_matrix(lap != 0), directed=False)
    if ncomp > 1:
        return None
    b = np.zeros(n_e)
    np.add.at(b, e1, v)
    np.add.at(b, e2, -v)
    x = np.zeros(n_e)
    x[1:] = np.linalg.solve(lap[1:, 1:], b[1:])  # gauge: d_01 = 1
    d2 = np.zeros((s, s))
    for (a, b), c in col.items():
        d2[a, b] = d2[b, a] = np.exp(2.0 * x[c])
    return d2

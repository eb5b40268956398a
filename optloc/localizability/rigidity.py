"""Angle constraints among anchors and the angle-displacement rigidity matrix.

fang2020-mixed-measurements section II: for a triangle ``(i, j, k)`` of
mutually adjacent anchors, the angle constraints (1)-(3)

    w_ik e_ik^T e_ij + w_ki e_ki^T e_kj = 0          (1)
    w_ij e_ij^T e_ik + w_ji e_ji^T e_jk = 0          (2)
    w_jk e_jk^T e_ji + w_kj e_kj^T e_ki = 0          (3)

with the parameters ``w`` of (5) computed from the known anchor positions.
Each is written here for an ordered vertex triple ``(a, b, c)`` as
``w_a e_ab^T e_ac + w_b e_ba^T e_bc = 0``: (1) is ``(i, k, j)``, (2) is
``(i, j, k)``, (3) is ``(j, k, i)``.  Its gradient is the row (12) of the
rigidity matrix ``R(p)``; displacement constraints give the rows (11), which
are the rows of ``ConstraintSystem.R``.

All three constraints (1)-(3) of a triangle are used: the angle function (6)
read literally has one entry per triangle, and one row per triangle cannot
make a triangle rigid (its shape has two degrees of freedom; the three rows
have rank 2).
"""

from __future__ import annotations

from itertools import combinations

import numpy as np
import scipy.sparse as sp

from ..data_types import AnchorSpec, ArrayLike, Edges, Positions
from ..exceptions import InputError
from ..system import ConstraintSystem

__all__ = ["anchor_triangles", "angle_weights", "angle_rows", "rigidity_matrix", "ORDERED_TRIPLES",
           "ORTHOGONALITY_TOL"]

#: Vertex order ``(a, b, c)`` of the constraints (1), (2), (3) within a triangle ``(i, j, k)``.
ORDERED_TRIPLES = ((0, 2, 1), (0, 1, 2), (1, 2, 0))
#: ``e_ab^T e_ac`` counts as zero (a right angle at ``a``) below this
#: fraction of ``|e_ab| |e_ac|``: the second and third lines of (5).
ORTHOGONALITY_TOL = 1e-12


def anchor_triangles(edges: Edges, anchors: AnchorSpec, *, complete: bool = False) -> np.ndarray:
    """Triples ``i < j < k`` of anchors that are mutual neighbours (the set of (6)).

    Parameters
    ----------
    edges : array_like of shape (m, 2) or networkx graph
        Measurement graph (direction ignored).
    anchors : array_like
        Anchor indices or boolean mask.
    complete : bool
        Every anchor triple instead (anchor positions are known, so their
        angle constraints need no edge).

    Examples
    --------
    >>> anchor_triangles([(0, 1), (1, 2), (0, 2), (2, 3)], [0, 1, 2, 3]).tolist()
    [[0, 1, 2]]
    """
    a = np.asarray(anchors)
    idx = np.flatnonzero(a) if a.dtype == bool else np.unique(a.astype(np.int64))
    if complete:
        tri = list(combinations(idx.tolist(), 3))
        return np.array(tri, np.int64).reshape(-1, 3)
    if hasattr(edges, "edges"):
        edges = list(edges.edges())
    e = np.asarray(edges, np.int64).reshape(-1, 2)
    aset = set(idx.tolist())
    adj: dict = {}
    for u, v in e.tolist():
        if u in aset and v in aset and u != v:
            adj.setdefault(u, set()).add(v)
            adj.setdefault(v, set()).add(u)
    out = set()
    for u, nb in adj.items():
        for v in nb:
            if v > u:
                for w in nb & adj[v]:
                    if w > v:
                        out.add((u, v, w))
    return np.array(sorted(out), np.int64).reshape(-1, 3)


def angle_weights(positions: Positions, triangles: ArrayLike, *, tol: float = ORTHOGONALITY_TOL) -> np.ndarray:
    """The parameters (5) of the three angle constraints of each triangle.

    Returns ``(t, 3, 2)``: for constraint ``c`` of triangle ``t`` with ordered
    vertices ``(a, b, c) = ORDERED_TRIPLES[c]``, ``(w_a, w_b)``.

    Raises
    ------
    InputError
        If two vertices of a triangle are collocated (Remark 1).

    Examples
    --------
    >>> p = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    >>> angle_weights(p, [[0, 1, 2]])[0].tolist()  # right angle at node 0
    [[1.0, 0.0], [1.0, 0.0], [1.0, -1.0]]
    """
    p = np.asarray(positions, float)
    tri = np.asarray(triangles, np.int64).reshape(-1, 3)
    out = np.zeros((tri.shape[0], 3, 2))
    for c, (ia, ib, ic) in enumerate(ORDERED_TRIPLES):
        pa, pb, pc = p[tri[:, ia]], p[tri[:, ib]], p[tri[:, ic]]
        eab, eac, ebc = pb - pa, pc - pa, pc - pb
        da = np.einsum("ij,ij->i", eab, eac)
        db = np.einsum("ij,ij->i", -eab, ebc)
        la, lb = np.linalg.norm(eab, axis=1), np.linalg.norm(ebc, axis=1)
        if (la == 0).any() or (lb == 0).any() or (np.linalg.norm(eac, axis=1) == 0).any():
            t = int(np.flatnonzero((la == 0) | (lb == 0) | (np.linalg.norm(eac, axis=1) == 0))[0])
            raise InputError(f"anchor triangle {tri[t].tolist()}: two vertices are collocated")
        za = np.abs(da) <= tol * la * np.linalg.norm(eac, axis=1)
        zb = np.abs(db) <= tol * la * lb
        w = np.stack([1.0 / np.where(za, 1.0, da), -1.0 / np.where(zb, 1.0, db)], axis=1)
        w[za] = [1.0, 0.0]
        w[zb & ~za] = [0.0, 1.0]
        out[:, c] = w
    return out


def angle_rows(positions: Positions, triangles: ArrayLike, n: int, *, normalize: bool = True) -> sp.csr_matrix:
    """Rows (12) of the rigidity matrix: gradients of the angle constraints (1)-(3).

    ``(3 t, 3 n)``; with ``normalize`` each row is scaled to unit norm (the
    rank is unchanged and the rows become commensurate with displacement rows).

    Examples
    --------
    >>> p = np.array([[0.0, 0, 0], [2, 0, 0], [0, 1, 0]])
    >>> rows = angle_rows(p, [[0, 1, 2]], 3, normalize=False)
    >>> np.allclose(rows @ p.ravel(), 0)  # (13): R p = 2 B(p) = 0
    True
    """
    p = np.asarray(positions, float)
    tri = np.asarray(triangles, np.int64).reshape(-1, 3)
    w = angle_weights(p, tri)
    t = tri.shape[0]
    vals = np.zeros((t, 3, 3, 3))  # triangle, constraint, vertex slot (a, b, c), coordinate
    for c, (ia, ib, ic) in enumerate(ORDERED_TRIPLES):
        pa, pb, pc = p[tri[:, ia]], p[tri[:, ib]], p[tri[:, ic]]
        wa, wb = w[:, c, :1], w[:, c, 1:]
        vals[:, c, 0] = wa * (2 * pa - pb - pc) + wb * (pc - pb)
        vals[:, c, 1] = wa * (pc - pa) + wb * (2 * pb - pa - pc)
        vals[:, c, 2] = (wa - wb) * (pb - pa)
    nodes = np.stack([tri[:, list(o)] for o in ORDERED_TRIPLES], axis=1)  # (t, 3, 3)
    if normalize:
        norm = np.sqrt((vals**2).sum(axis=(2, 3), keepdims=True))
        vals = vals / np.where(norm > 0, norm, 1.0)
    rows = np.broadcast_to(np.arange(3 * t).reshape(t, 3, 1, 1), vals.shape)
    cols = 3 * nodes[..., None] + np.arange(3)
    m = sp.coo_matrix((vals.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * t, 3 * n)).tocsr()
    m.eliminate_zeros()
    return m


def rigidity_matrix(system: ConstraintSystem, positions: Positions, triangles: ArrayLike) -> sp.csr_matrix:
    """Angle-displacement rigidity matrix ``R(p)`` (9): rows (11) then rows (12).

    Only scalar (displacement) constraints have rows (11); other constraint
    kinds have other trivial motions and are not part of this theory.

    Raises
    ------
    InputError
        If ``positions`` has the wrong shape or the system has non-scalar constraints.
    """
    p = np.asarray(positions, float)
    if p.shape != (system.n, 3) or not np.isfinite(p).all():
        raise InputError(f"positions: expected finite values of shape ({system.n}, 3), got {p.shape}")
    if not system.is_scalar:
        raise InputError("rigidity_matrix: angle-displacement rigidity covers displacement (scalar) constraints only")
    disp = sp.kron(system.C, sp.identity(3, format="csr"), format="csr")
    return sp.vstack([disp, angle_rows(p, triangles, system.n)], format="csr")

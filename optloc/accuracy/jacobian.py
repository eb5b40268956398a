"""Sparse Jacobian of every measurement record with respect to the free positions and the local frames.

The measurement model is :func:`optloc.measurements.exact_values` (the one
:func:`~optloc.measurements.simulate` and
:meth:`~optloc.measurements.Measurements.replay` use).  Unknowns, in column
order:

* the position of every free node, ``3 u .. 3 u + 2`` for ``free[u]``
  (anchors are known and have no columns);
* a rotation ``w`` (3 parameters) for every *frame node*: a node, anchor or
  free, that measures a frame-dependent record.  The frame is perturbed on
  the right, ``Q_i -> Q_i exp([w]_x)``, so ``w`` is a rotation in the node's
  own frame; column ``n_position + 3 v .. + 2`` for ``frame_nodes[v]``.

Frame-dependent kinds (:data:`FRAME_KINDS`): ``relative_position``,
``bearing`` (vectors in the measuring node's frame) and ``gravity`` (the
down direction in that frame).  Frame-free kinds: ``distance``, ``angle``
and ``ratio`` are functions of inner products of local vectors, invariant
under any rotation of the measuring frame; ``z_angle`` is measured against
the global Z axis, which the ``knows_z`` node knows by definition; and
``ray_plane_angle`` is an angle between a ray and a plane, invariant under
rotations (its sign under proper rotations too).

Rows: record after record in global id order (module docstring of
:mod:`optloc.measurements`), three rows for ``relative_position``,
``bearing`` and ``gravity``, one for the others.  Bearing and gravity rows
are derivatives of unit vectors, so they lie in the tangent plane of the
value: ``g^T J = 0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .._utils.checks import as_float_array, check_finite, choice
from ..data_types import ArrayLike
from ..exceptions import DegenerateNeighbourhoodError, InputError
from ..measurements import Measurements, MeasurementTable, exact_values

__all__ = ["MeasurementJacobian", "measurement_jacobian", "FRAME_KINDS", "FRAME_FREE_KINDS", "VALUE_DIM",
           "DEGENERATE_SIN", "skew"]

#: Kinds whose value is expressed in the measuring node's frame.
FRAME_KINDS = ("relative_position", "bearing", "gravity")
#: Kinds whose value does not depend on the measuring node's frame (module docstring).
FRAME_FREE_KINDS = ("distance", "angle", "ratio", "z_angle", "ray_plane_angle")
#: Rows per record.
VALUE_DIM = {"relative_position": 3, "bearing": 3, "gravity": 3, "distance": 1, "angle": 1, "ratio": 1,
             "z_angle": 1, "ray_plane_angle": 1}
#: An angle record whose sine is below this is at 0 or pi, where ``arccos``
#: has no derivative: :class:`DegenerateNeighbourhoodError`.
DEGENERATE_SIN = 1e-12


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices ``[v]_x`` (``[v]_x w = v x w``) of the rows of ``v`` (m, 3).

    Examples
    --------
    >>> skew(np.array([[0.0, 0, 1]]))[0] @ np.array([1.0, 0, 0])
    array([0., 1., 0.])
    """
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


@dataclass
class MeasurementJacobian:
    """The Jacobian of the record values and its index maps.

    Attributes
    ----------
    matrix : scipy.sparse.csr_matrix
        ``(n_rows, n_position + 3 * frame_nodes.size)``.
    free : numpy.ndarray
        Free node indices; ``free[u]`` has position columns ``3u .. 3u+2``.
    frame_nodes : numpy.ndarray
        Nodes with a frame nuisance (increasing); ``frame_nodes[v]`` has
        columns ``n_position + 3v .. + 2``.
    row_record : numpy.ndarray
        Global record id of each row.
    record_rows : numpy.ndarray
        ``(n_records + 1,)``: rows of record ``r`` are ``record_rows[r] : record_rows[r + 1]``.
    values : numpy.ndarray
        The model values at the placement, one per row (flattened records).
    """

    matrix: sp.csr_matrix
    free: np.ndarray
    frame_nodes: np.ndarray
    row_record: np.ndarray
    record_rows: np.ndarray
    values: np.ndarray

    @property
    def n_position(self) -> int:
        """Number of position columns (``3 * free.size``)."""
        return 3 * int(self.free.size)

    @property
    def position_part(self) -> sp.csr_matrix:
        """Columns of the free positions."""
        return self.matrix[:, : self.n_position]

    @property
    def frame_part(self) -> sp.csr_matrix:
        """Columns of the frame rotations."""
        return self.matrix[:, self.n_position :]


def _cat(xs: list, dtype) -> np.ndarray:
    return np.concatenate(xs).astype(dtype) if xs else np.empty(0, dtype)


def _placement(meas: Measurements, positions, frames) -> tuple[np.ndarray, np.ndarray]:
    net = meas.network
    p = net.positions if positions is None else as_float_array(positions, "positions", (net.n, 3))
    check_finite(p, "positions", net.labels)  # every node needs a position (real data: pass an estimate)
    q = net.frames if frames is None else as_float_array(frames, "frames", (net.n, 3, 3))
    return p, q


def _unit(e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.linalg.norm(e, axis=-1)
    return e / d[..., None], d


def _darccos(cos: np.ndarray, t: MeasurementTable, net, colinear: str = "raise") -> np.ndarray:
    """``d arccos / d cos = -1 / sin``, refusing records at 0 or pi (no derivative) unless ``colinear="clip"``."""
    sin = np.sqrt(np.clip(1.0 - cos**2, 0.0, None))
    if colinear == "clip":  # an iterate, not a verdict: a large finite slope lets the fit move off the cone point
        return -1.0 / np.maximum(sin, DEGENERATE_SIN)
    bad = np.flatnonzero(sin < DEGENERATE_SIN)
    if bad.size:
        r = int(bad[0])
        raise DegenerateNeighbourhoodError(
            f"{t.kind} at {net.labels[t.at[r]]!r} (row {r}): the rays are colinear (angle 0 or pi), "
            f"where the angle has no derivative")
    return -1.0 / sin


def _kind_blocks(t: MeasurementTable, p: np.ndarray, q: np.ndarray, net,
                 colinear: str = "raise") -> tuple[list, np.ndarray | None]:
    """Position blocks ``[(nodes (m,), d value / d p_node (m, dim, 3))]`` and the frame block (m, dim, 3)."""
    at, to, kind = t.at, t.to, t.kind
    eye = np.eye(3)
    if kind == "gravity":
        return [], skew(exact_values(kind, at, to, p, q))
    if kind in ("relative_position", "bearing"):
        qt = q[at].transpose(0, 2, 1)  # Q_i^T
        v = np.einsum("nij,nj->ni", qt, p[to] - p[at])
        if kind == "relative_position":
            return [(to, qt), (at, -qt)], skew(v)
        g, d = _unit(v)
        proj = (eye - g[:, :, None] * g[:, None, :]) / d[:, None, None]
        blk = proj @ qt
        return [(to, blk), (at, -blk)], skew(g)
    if kind == "distance":
        u, _ = _unit(p[to] - p[at])
        return [(to, u[:, None, :]), (at, -u[:, None, :])], None
    if kind in ("angle", "ratio"):
        u1, d1 = _unit(p[to[:, 0]] - p[at])
        u2, d2 = _unit(p[to[:, 1]] - p[at])
        if kind == "ratio":
            r = d1 / d2
            g1, g2 = (r / d1)[:, None] * u1, -(r / d2)[:, None] * u2
        else:
            c = np.einsum("ij,ij->i", u1, u2)
            f = _darccos(c, t, net, colinear)[:, None]
            g1 = f * (u2 - c[:, None] * u1) / d1[:, None]
            g2 = f * (u1 - c[:, None] * u2) / d2[:, None]
        return [(to[:, 0], g1[:, None, :]), (to[:, 1], g2[:, None, :]), (at, -(g1 + g2)[:, None, :])], None
    if kind == "z_angle":
        u, d = _unit(p[to] - p[at])
        c = u[:, 2]
        g = _darccos(c, t, net, colinear)[:, None] * (eye[2] - c[:, None] * u) / d[:, None]
        return [(to, g[:, None, :]), (at, -g[:, None, :])], None
    if kind == "ray_plane_angle":  # to = (ray a, k, m): cos = b_a . n / |n|, n = b_k x b_m
        b, d = _unit(p[to] - p[at][:, None, :])
        ba, bk, bm = b[:, 0], b[:, 1], b[:, 2]
        nn, nlen = _unit(np.cross(bk, bm))
        c = np.einsum("ij,ij->i", ba, nn)
        f = _darccos(c, t, net, colinear)[:, None]

        def dunit(bx, dx):  # d b / d e = (I - b b^T) / |e|
            return (eye - bx[:, :, None] * bx[:, None, :]) / dx[:, None, None]

        ga = np.einsum("nj,njk->nk", nn, dunit(ba, d[:, 0]))
        # d(n/|n|) = (I - nn nn^T) / |n| dn;  dn = -[b_m]_x db_k + [b_k]_x db_m
        s = ba - c[:, None] * nn  # (I - nn nn^T) b_a
        s = s / nlen[:, None]
        gk = -np.einsum("nj,njk->nk", s, skew(bm))
        gk = np.einsum("nj,njk->nk", gk, dunit(bk, d[:, 1]))
        gm = np.einsum("nj,njk->nk", s, skew(bk))
        gm = np.einsum("nj,njk->nk", gm, dunit(bm, d[:, 2]))
        ga, gk, gm = f * ga, f * gk, f * gm
        return [(to[:, 0], ga[:, None, :]), (to[:, 1], gk[:, None, :]), (to[:, 2], gm[:, None, :]),
                (at, -(ga + gk + gm)[:, None, :])], None
    raise InputError(f"measurement_jacobian: unknown kind {kind!r}")


def measurement_jacobian(measurements: Measurements, positions: ArrayLike | None = None,
                         frames: ArrayLike | None = None, *, colinear: str = "raise") -> MeasurementJacobian:
    """Sparse Jacobian of every record's value at a placement (module docstring for the layout).

    Parameters
    ----------
    measurements : Measurements
        The records (their values are not used, only which node measured what).
    positions : array_like, shape (n, 3), optional
        Placement of every node (default: the network's positions, which must
        all be known).
    frames : array_like, shape (n, 3, 3), optional
        Local-to-global rotations (default: the network's).
    colinear : {"raise", "clip"}
        An angle record at exactly 0 or pi has no derivative (a cone point):
        ``"raise"`` refuses it (bounds and verdicts), ``"clip"`` uses the
        slope at ``sin = DEGENERATE_SIN`` (iterates of a fit, which must move on).

    Returns
    -------
    MeasurementJacobian

    Raises
    ------
    InputError
        For a missing position or a wrong shape.
    DegenerateNeighbourhoodError
        For an angle record at exactly 0 or pi (no derivative), with ``colinear="raise"``.

    Examples
    --------
    >>> from optloc.network import Network
    >>> from optloc.measurements import simulate
    >>> net = Network([[0, 0, 0], [3, 0, 0], [0, 4, 0]], [(0, 1), (0, 2)], anchors=[1, 2],
    ...               sensors={0: "distance"}, seed=0)
    >>> jac = measurement_jacobian(simulate(net))   # node 0 measures d_01, d_02; nodes 1, 2 are anchors
    >>> (jac.matrix.toarray() + 0.0).round(3).tolist()
    [[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]
    """
    net = measurements.network
    choice(colinear, "colinear", ("raise", "clip"))
    p, q = _placement(measurements, positions, frames)
    free = net.free
    pos_col = np.full(net.n, -1, np.int64)
    pos_col[free] = 3 * np.arange(free.size)
    frame_nodes = np.unique(np.concatenate(
        [measurements.tables[k].at for k in FRAME_KINDS if k in measurements.tables] + [np.empty(0, np.int64)]))
    frame_col = np.full(net.n, -1, np.int64)
    frame_col[frame_nodes] = 3 * free.size + 3 * np.arange(frame_nodes.size)
    ncol = 3 * (free.size + frame_nodes.size)

    rows, cols, vals, row_record, values, counts = [], [], [], [], [], []
    r0 = 0
    for (kind, t), off in zip(measurements.tables.items(), measurements.offsets.values()):
        dim, m = VALUE_DIM[kind], len(t)
        rr = r0 + dim * np.arange(m)[:, None] + np.arange(dim)[None, :]  # (m, dim)
        pos_blocks, frame_block = _kind_blocks(t, p, q, net, colinear)
        blocks = [(pos_col[nodes], blk) for nodes, blk in pos_blocks]
        if frame_block is not None:
            blocks.append((frame_col[t.at], frame_block))
        for c0, blk in blocks:
            keep = c0 >= 0
            if not keep.any():
                continue
            c = c0[keep][:, None, None] + np.arange(3)[None, None, :]
            rows.append(np.broadcast_to(rr[keep][:, :, None], c.shape[:1] + (dim, 3)).ravel())
            cols.append(np.broadcast_to(c, c.shape[:1] + (dim, 3)).ravel())
            vals.append(blk[keep].ravel())
        row_record.append(np.repeat(off + np.arange(m), dim))
        values.append(exact_values(kind, t.at, t.to, p, q).reshape(-1))
        counts.append(np.full(m, dim))
        r0 += dim * m
    mat = sp.csr_matrix((_cat(vals, float), (_cat(rows, np.int64), _cat(cols, np.int64))), shape=(r0, ncol))
    record_rows = np.concatenate([[0], np.cumsum(_cat(counts, np.int64))]).astype(np.int64)
    return MeasurementJacobian(mat, free, frame_nodes, _cat(row_record, np.int64), record_rows, _cat(values, float))

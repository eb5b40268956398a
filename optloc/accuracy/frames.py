"""Least-squares local frames from given positions (Kabsch / orthogonal Procrustes per node)."""

from __future__ import annotations

import numpy as np

from .._utils.checks import as_float_array, check_finite
from ..data_types import ArrayLike
from ..measurements import Measurements

__all__ = ["estimate_frames"]

#: A node's frame is determined when the second singular value of its
#: cross-covariance exceeds this fraction of the first (two independent directions).
FRAME_RANK_RTOL = 1e-9


def estimate_frames(measurements: Measurements, positions: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Per node, the rotation ``Q_i`` that best maps its local vectors onto the global ones.

    Minimizes ``sum_k w_k ||Q_i a_k - b_k||^2`` over rotations, where each
    frame-dependent record of node ``i`` gives a pair: ``relative_position``
    (``a`` the measured vector, ``b = p_j - p_i``), ``bearing`` (``a`` the
    measured unit vector, ``b`` the unit vector of ``p_j - p_i``) and
    ``gravity`` (``a`` the measured down direction, ``b = (0, 0, -1)``).
    Weights ``w = 1 / sigma^2`` (bearing and gravity ``2 / sigma^2``, their
    per-direction information) when every record of the node has a positive
    sigma; otherwise every pair is made unit length with weight 1 (so lengths
    and directions mix without units).  Solved by the SVD of the 3 x 3
    cross-covariance (Kabsch), batched over nodes.

    Parameters
    ----------
    measurements : Measurements
    positions : array_like, shape (n, 3)
        Positions of every node (e.g. an estimate; anchors at their positions).

    Returns
    -------
    frames : numpy.ndarray, shape (n, 3, 3)
        The estimate; the network's own frame for nodes with no frame-dependent record.
    determined : numpy.ndarray of bool, shape (n,)
        Nodes whose records fix their frame (two independent directions).

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> from optloc.measurements import simulate
    >>> net = random_network(20, sensors="relative_position", seed=0)
    >>> q, ok = estimate_frames(simulate(net), net.positions)
    >>> bool(ok.all()), bool(np.allclose(q, net.frames))
    (True, True)
    """
    net = measurements.network
    p = as_float_array(positions, "positions", (net.n, 3))
    check_finite(p, "positions", net.labels)
    ats, aa, bb, ww, ss = [], [], [], [], []
    for kind in ("relative_position", "bearing", "gravity"):
        t = measurements.tables.get(kind)
        if t is None:
            continue
        a = t.value
        if kind == "gravity":
            b = np.broadcast_to([0.0, 0.0, -1.0], a.shape)
        else:
            b = p[t.to] - p[t.at]
            if kind == "bearing":
                b = b / np.linalg.norm(b, axis=1, keepdims=True)
        s = t.sigma.astype(float)
        w = np.where(s > 0, (1.0 if kind == "relative_position" else 2.0) / np.where(s > 0, s, 1.0) ** 2, np.nan)
        ats.append(t.at)
        aa.append(a)
        bb.append(b)
        ww.append(w)
        ss.append(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    frames = np.array(net.frames, float)
    determined = np.zeros(net.n, bool)
    if not ats:
        return frames, determined
    at, a, b, w, scale = (np.concatenate(x) for x in (ats, aa, bb, ww, ss))
    # per node: sigma weights only when all its records have a positive sigma
    bad = np.zeros(net.n, bool)
    np.logical_or.at(bad, at, ~np.isfinite(w))
    unit = bad[at]
    w = np.where(unit, 1.0 / np.where(scale > 0, scale, 1.0), w)  # unit pairs: w |a||b| = 1
    h = np.zeros((net.n, 3, 3))
    np.add.at(h, at, w[:, None, None] * b[:, :, None] * a[:, None, :])
    nodes = np.unique(at)
    u, sv, vt = np.linalg.svd(h[nodes])
    det = np.sign(np.linalg.det(u @ vt))
    fix = np.ones((nodes.size, 3))
    fix[:, 2] = det
    frames[nodes] = (u * fix[:, None, :]) @ vt
    determined[nodes] = sv[:, 1] > FRAME_RANK_RTOL * sv[:, 0]
    return frames, determined

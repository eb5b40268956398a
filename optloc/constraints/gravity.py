"""Gravity-projected relative-position constraints (wu-gravity-relative-position).

A node ``i`` that measures the gravity direction ``g`` and the relative
positions ``q_ij = Q_i^T (p_j - p_i)`` of its in-neighbours rotates its frame
so that the z axis points up (section 4.2): ``q'_ij = R_i^cor q_ij`` with
``R_i^cor (-g / |g|) = e_z``.  Then ``q'_ij = R_z(-theta_i) (p_j - p_i)`` for
an unknown heading ``theta_i``, so

* x-y (section 4.3): with ``r_ij = x'_ij + i y'_ij`` and complex weights
  ``sum_j w_ij r_ij = 0``, ``sum_j w_ij (p_j - p_i) = 0`` in the complex
  plane, i.e. blocks ``[[a, -b, 0], [b, a, 0]]`` for ``w = a + b i``;
* z (section 4.4): ``z'_ij = z_j - z_i`` exactly, and real weights with
  ``sum_j w_ij z'_ij = 0`` give ``sum_j w_ij (z_j - z_i) = 0``, blocks
  ``[0, 0, w]``.

Weights (``weights=``):

``"nullspace"`` (default)
    An orthonormal basis of all weight vectors: the null space of the node's
    ``1 x d`` row ``[r_ij]`` (complex, ``d - 1`` constraints) and of
    ``[z'_ij]`` (real).  It uses every independent combination, is well
    conditioned (unit weights, no division by a measurement) and needs no
    special case when in-neighbours are at the node's height (``z'_ij = 0``
    simply puts ``e_j``, i.e. ``z_j = z_i``, in the null space).
``"paper"``
    One constraint per node and part: for two in-neighbours
    ``(1 / r_ij, -1 / r_ik)`` and ``(1 / z'_ij, -1 / z'_ik)``; for more, all
    weights 1 except the one of the largest ``|r|`` (``|z'|``), solved from
    the zero sum.  The printed x-y pair ``(e^{-i theta_ij} / rho_ij,
    -e^{+i theta_ik} / rho_ik)`` is a conjugation slip (its sum is ``1 -
    e^{2 i theta_ik}``); ``1 / z'`` breaks at equal heights, where this mode
    uses the division-free ``(z'_ik, -z'_ij)`` instead.

The printed rotation of section 4.2 has slips too (``cos alpha = n . g_inv``
should be ``z . g_inv``; ``||n|| = sqrt(y_g^2 + x_g^2)``, not ``sqrt(y_g^2 +
z_g^2)``; undefined when ``g`` is parallel to ``z``); :func:`gravity_alignment`
builds the same minimal rotation without them.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping

import numpy as np

from .._utils.checks import choice
from ..data_types import ArrayLike
from ..exceptions import DegenerateNeighbourhoodError, InputError
from ..geometry import DEGENERACY_TOL, null_space_batch
from ..measurements import Measurements
from .base import ConstraintBatch, csr_rows, csr_shared
from .degeneracy import (
    DEFAULT_POLICY,
    NEAR_DEGENERACY_TOL,
    BuilderResult,
    Degeneracy,
    noise_floor,
    relative_sigma,
    repair_blocks,
)

__all__ = ["gravity_constraints", "gravity_alignment", "xy_weights", "z_weights", "GRAVITY_WEIGHTS"]

GRAVITY_WEIGHTS = ("nullspace", "paper")


def gravity_alignment(gravity: ArrayLike) -> np.ndarray:
    """Rotations ``R^cor`` taking the measured up direction ``-g / |g|`` to ``e_z``.

    The minimal rotation (about ``u x e_z``), which is the inverse of the
    printed ``R = phi(v)`` once its slips are fixed; for ``g`` along ``+z``
    (nearly upside down, ``u_z < -1/2``) a half turn about x first, which
    keeps Rodrigues' formula away from its singularity at ``u = -e_z``.

    Parameters
    ----------
    gravity : array_like, shape (m, 3)
        Gravity vectors in the local frames (any length, pointing down).

    Returns
    -------
    numpy.ndarray
        ``(m, 3, 3)`` proper rotations.

    References
    ----------
    wu-gravity-relative-position section 4.2.

    Examples
    --------
    >>> r = gravity_alignment([[0.0, 0.0, -9.8], [1.0, 0.0, 0.0]])
    >>> np.round(r @ -np.array([[0, 0, -1.0], [1, 0, 0]])[..., None], 12)[..., 0].tolist()
    [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]
    """
    g = np.asarray(gravity, dtype=float).reshape(-1, 3)
    norm = np.linalg.norm(g, axis=1)
    if not np.isfinite(g).all():
        raise InputError("gravity: NaN or infinite value")
    if (norm <= 0).any():
        raise InputError(f"gravity: zero gravity vector at row {int(np.argmax(norm <= 0))}")
    u = -g / norm[:, None]
    flip = u[:, 2] < -0.5
    pre = np.where(flip[:, None, None], np.diag([1.0, -1.0, -1.0]), np.eye(3))
    u = np.einsum("mij,mj->mi", pre, u)
    v = np.stack([u[:, 1], -u[:, 0], np.zeros(len(u))], 1)  # u x e_z
    c = u[:, 2]
    vx = np.zeros((len(u), 3, 3))
    vx[:, 0, 1], vx[:, 0, 2], vx[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    vx -= np.transpose(vx, (0, 2, 1))
    rot = np.eye(3) + vx + vx @ vx / (1.0 + c)[:, None, None]  # Rodrigues: u -> e_z
    return rot @ pre


def xy_weights(r: ArrayLike, *, mode: str = "nullspace", tol: float = DEGENERACY_TOL) -> tuple[np.ndarray, np.ndarray]:
    """Complex weights with ``sum_j w_j r_j = 0`` for rows ``r`` of shape ``(b, d)``.

    Returns ``(w, owner)``: ``w`` of shape ``(q, d)`` and the row of ``r`` each
    weight vector belongs to.

    Examples
    --------
    >>> w, own = xy_weights(np.array([[1 + 1j, 2 - 1j, -1 + 0.5j]]))
    >>> w.shape, bool(np.allclose(w @ [1 + 1j, 2 - 1j, -1 + 0.5j], 0))
    ((2, 3), True)
    """
    r = np.asarray(r, dtype=complex)
    if mode == "nullspace":
        _, s, vh = np.linalg.svd(r[:, None, :], full_matrices=True)
        keep = np.arange(r.shape[1])[None, :] >= (s > tol * np.max(np.abs(r), axis=1, keepdims=True)).sum(1)[:, None]
        which, col = np.nonzero(keep)
        return np.conj(vh[which, col, :]), which  # A v = 0 for v = conj(row of vh) beyond the rank
    return _paper_weights(r, tol)


def z_weights(z: ArrayLike, *, mode: str = "nullspace", tol: float = DEGENERACY_TOL) -> tuple[np.ndarray, np.ndarray]:
    """Real weights with ``sum_j w_j z_j = 0`` for rows ``z`` of shape ``(b, d)`` (see :func:`xy_weights`).

    Examples
    --------
    >>> w, _ = z_weights(np.array([[0.0, 2.0]]))  # in-neighbour 0 at the node's height
    >>> np.abs(np.round(w, 12)).tolist()
    [[1.0, 0.0]]
    """
    z = np.asarray(z, dtype=float)
    if mode == "nullspace":
        basis, mask = null_space_batch(z[:, None, :], tol)
        which, col = np.nonzero(mask)
        return basis[which, :, col], which
    w, own = _paper_weights(z.astype(complex), tol)
    return w.real, own


def _paper_weights(r: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """The paper's choice, with the conjugation slip fixed and division by zero avoided."""
    b, d = r.shape
    mag = np.abs(r)
    big = mag.max(axis=1)
    w = np.ones((b, d), dtype=complex)
    if d == 2:
        ok = (mag > tol * big[:, None]).all(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            w[:, 0], w[:, 1] = np.where(ok, 1 / r[:, 0], r[:, 1]), np.where(ok, -1 / r[:, 1], -r[:, 0])
    else:
        last = np.argmax(mag, axis=1)
        rows = np.arange(b)
        with np.errstate(divide="ignore", invalid="ignore"):
            w[rows, last] = -(r.sum(axis=1) - r[rows, last]) / r[rows, last]
    dead = np.flatnonzero(big <= np.finfo(float).tiny)  # every in-neighbour on the vertical: p_j = p_i
    out = [w[np.setdiff1d(np.arange(b), dead)]]
    own = [np.setdiff1d(np.arange(b), dead)]
    if dead.size:
        out.append(np.tile(np.eye(d, dtype=complex), (dead.size, 1)))
        own.append(np.repeat(dead, d))
    order = np.argsort(np.concatenate(own), kind="stable")
    return np.concatenate(out)[order], np.concatenate(own)[order]


def gravity_constraints(
    measurements: Measurements,
    *,
    weights: str = "nullspace",
    variances: ArrayLike | Mapping | None = None,
    variances_z: ArrayLike | Mapping | None = None,
    tol: float = DEGENERACY_TOL,
    degenerate: str = DEFAULT_POLICY,
    near_tol: float = NEAR_DEGENERACY_TOL,
    skip: Collection | None = None,
) -> BuilderResult:
    """x-y and z constraints of every node with a gravity record and relative positions.

    Parameters
    ----------
    measurements : Measurements
        ``gravity`` and ``relative_position`` records (directed or not).
    weights : {"nullspace", "paper"}
        Weight choice (module docstring); the null space is the default
        because it keeps every independent combination and is orthonormal.
    variances, variances_z : array_like of shape (n,) or mapping label -> float, optional
        Per-node variances ``sigma_i`` of the x-y and z equation errors
        (sections 3.4, 4.3, 4.4; ``variances_z`` defaults to ``variances``).
        Node ``i``'s rows are scaled by ``1 / sqrt(sigma_i)``, so the closed
        form on the system is the weighted least squares ``p = Phi^{-1}
        theta`` with ``Phi = H^* Sigma^{-1} H``.
    tol : float
        Relative tolerance of the null spaces, and of the exact degenerate
        branches: a node's x-y part is degenerate when ``||r|| <= tol
        max_j ||q'_ij||`` (every in-neighbour on the vertical through it:
        constraints ``x_j = x_i, y_j = y_i``), its z part when ``max |z'| <=
        tol max ||q'||`` (all at its height: ``z_j = z_i``); both listed in
        ``degenerate``.
    degenerate : {"weight", "skip", "raise"}
        Near-degenerate parts (:mod:`~optloc.constraints.degeneracy`); only
        ``weights="paper"`` has any, whose weights divide by ``r`` (``z'``):
        measure ``min_j |r_j| / max ||q'||`` for two in-neighbours (unless
        one is at rounding level: the division-free pair is exact), ``max_j
        |r_j| / max ||q'||`` for more (the division), against ``max(near_tol,
        3 s)``, ``s`` the largest relative sigma of the node's records.  The
        null-space weights are orthonormal and never near degenerate.
    near_tol : float
        Near-degeneracy threshold before the noise floor (default 0.02).
    skip : collection of keys, optional
        ``("gravity", i, "xy")``, ``("gravity", i, "z")`` or ``("gravity", i)``
        (both parts) to leave out whatever the data.

    Returns
    -------
    BuilderResult
        Iterates over its batches (``list(result)`` is the old list);
        ``skipped``, ``weighted`` and ``degenerate`` hold keys ``("gravity",
        i, "xy" | "z")``.  Batches: ``source="gravity_xy"`` (blocks ``(m, k, 2, 3)``) and
        ``source="gravity_z"`` (``(m, k, 1, 3)``), nodes ``[i, j_1 .. j_d]``,
        owner ``i``; provenance (``records``): the gravity record of ``i``
        and its ``d`` relative-position records, which together fixed the
        rotated vectors whose null space (or paper weights) gave every
        constraint of ``i``.

    Raises
    ------
    DegenerateNeighbourhoodError
        A free node with a gravity record and fewer than two relative-position
        in-neighbours.
    InputError
        Bad ``weights`` or variances.

    References
    ----------
    wu-gravity-relative-position sections 3.3, 3.4, 4.2-4.4.

    Examples
    --------
    >>> from optloc.network import Network
    >>> from optloc.measurements import simulate
    >>> p = [[0, 0, 0], [4, 0, 1], [1, 3, 2]]
    >>> net = Network(p, [(0, 2), (1, 2)], anchors=[0, 1], sensors="relative_position",
    ...               knows_gravity=True, directed=True, seed=0)
    >>> bs = gravity_constraints(simulate(net, seed=0))
    >>> [(b.source, b.blocks.shape) for b in bs]
    [('gravity_xy', (1, 3, 2, 3)), ('gravity_z', (1, 3, 1, 3))]
    >>> max(float(np.abs(b.residuals(net.positions)).max()) for b in bs) < 1e-12
    True
    >>> bs[0].records_of(0).tolist()  # node 2's two relative positions (ids 0, 1) and gravity record (id 2 + 2)
    [0, 1, 4]
    """
    choice(weights, "weights", GRAVITY_WEIGHTS)
    net = measurements.network
    deg = Degeneracy(degenerate, near_tol, skip=skip, labels=net.labels, builder="gravity_constraints")
    result = BuilderResult()
    gt, rp = measurements.tables.get("gravity"), measurements.tables.get("relative_position")
    if gt is None:
        return deg.finish(result)
    var_xy = _variances(variances, net, "variances")
    var_z = var_xy if variances_z is None else _variances(variances_z, net, "variances_z")
    n = net.n
    deg_in = np.bincount(rp.at, minlength=n) if rp is not None else np.zeros(n, np.int64)
    nodes = gt.at
    sensors = np.array([s == "relative_position" for s in net.sensors])
    forced_both = deg.forced_mask([("gravity", int(i)) for i in nodes]) if deg.skip else np.zeros(nodes.size, bool)
    bad = nodes[~net.anchors[nodes] & (deg_in[nodes] < 2) & ((deg_in[nodes] > 0) | sensors[nodes]) & ~forced_both]
    if bad.size:
        i = int(bad[0])
        raise DegenerateNeighbourhoodError(
            f"node {net.labels[i]!r} knows gravity but measures {int(deg_in[i])} in-neighbour(s) by relative "
            f"position; the gravity constraints need at least 2 (wu-gravity-relative-position Theorem 1)")
    use = nodes[deg_in[nodes] >= 2]
    if not use.size:
        return deg.finish(result)
    gvec = np.zeros((n, 3))
    gvec[gt.at] = gt.value
    gid = np.full(n, -1, np.int64)
    gid[gt.at] = measurements.record_ids("gravity")
    rp_first = measurements.offsets["relative_position"]
    order = np.argsort(rp.at, kind="stable")
    ptr = np.searchsorted(rp.at[order], np.arange(n + 1))
    rel = relative_sigma(measurements)
    out = []
    for d in np.unique(deg_in[use]).tolist():
        grp = use[deg_in[use] == d]
        rows = order[ptr[grp][:, None] + np.arange(d)[None, :]]
        ids = np.concatenate([rp_first + rows, gid[grp][:, None]], axis=1)
        rec = csr_rows(ids)  # one row per node
        qp = np.einsum("bij,bdj->bdi", gravity_alignment(gvec[grp]), rp.value[rows])
        scale = np.linalg.norm(qp, axis=2).max(axis=1)  # the in-neighbourhood's extent
        threshold = np.maximum(near_tol, noise_floor(rel[ids].max(axis=1), "linear"))
        r, z = qp[..., 0] + 1j * qp[..., 1], qp[..., 2].copy()
        for part, vals in (("xy", r), ("z", z)):
            size = np.linalg.norm(vals, axis=1)
            exact = size <= tol * scale  # every in-neighbour on the vertical (xy) / at the node's height (z)
            vals[exact] = 0.0  # the exact branch: the whole null space (paper mode: p_j = p_i per coordinate)
            keys = [("gravity", int(i), part) for i in grp]
            deg.degenerate += [k for k, e in zip(keys, exact) if e]
            live = ~deg.forced_mask(keys) if deg.skip else np.ones(len(grp), bool)
            factor = np.ones(len(grp))
            if weights == "paper":
                mag = np.abs(vals)
                measure = (mag.min(axis=1) if d == 2 else mag.max(axis=1)) / scale
                # two in-neighbours, one at rounding level: the division-free pair, an exact branch
                divides = mag.min(axis=1) > tol * mag.max(axis=1) if d == 2 else np.ones(len(grp), bool)
                for b in np.flatnonzero(live & ~exact & divides & (measure < threshold)).tolist():
                    f = deg.judge(keys[b], float(measure[b]), float(threshold[b]), [int(grp[b]), *rp.to[rows[b]]],
                                  f"gravity node {net.labels[grp[b]]!r} ({part} part, paper weights)")
                    live[b], factor[b] = f is not None, f or 0.0
            sel = np.flatnonzero(live)
            if not sel.size:
                continue
            if part == "xy":
                w, own = xy_weights(vals[sel], mode=weights, tol=tol)
                own = sel[own]
                w = w * (factor[own] / np.sqrt(var_xy[grp[own]]))[:, None]
                blk = np.zeros((w.shape[0], d, 2, 3))
                blk[:, :, 0, 0] = blk[:, :, 1, 1] = w.real
                blk[:, :, 0, 1], blk[:, :, 1, 0] = -w.imag, w.imag
            else:
                wz, own = z_weights(vals[sel], mode=weights, tol=tol)
                own = sel[own]
                blk = np.zeros((wz.shape[0], d, 1, 3))
                blk[:, :, 0, 2] = wz * (factor[own] / np.sqrt(var_z[grp[own]]))[:, None]
            out.append(_batch(grp[own], rp.to[rows][own], blk, f"gravity_{part}", csr_shared(*rec, own), deg, part))
    result.batches = [b for b in ConstraintBatch.concatenate(out) if b.m]
    return deg.finish(result)


def _batch(owner: np.ndarray, nbrs: np.ndarray, blocks: np.ndarray, source: str, records, deg: Degeneracy,
           part: str) -> ConstraintBatch:
    full, bad = repair_blocks(np.concatenate([-blocks.sum(axis=1, keepdims=True), blocks], axis=1))
    out = ConstraintBatch(np.concatenate([owner[:, None], nbrs], 1), blocks=full, source=source, owner=owner,
                          records=records, check=False)
    if bad.any():
        deg.invalid(sorted({("gravity", int(i), part) for i in owner[bad]}))
        out = out.select(~bad)
    out.validate(labels=deg.labels)
    return out


def _variances(value, net, name: str) -> np.ndarray:
    if value is None:
        return np.ones(net.n)
    if isinstance(value, Mapping):
        out = np.ones(net.n)
        for lab, v in value.items():
            out[net.index(lab)] = v
    else:
        out = np.asarray(value, dtype=float)
        if out.shape != (net.n,):
            raise InputError(f"{name}: expected one variance per node ({net.n}), got shape {out.shape}")
    bad = np.flatnonzero(~np.isfinite(out) | (out <= 0))
    if bad.size:
        raise InputError(f"{name}: expected positive finite variances, got {out[bad[0]]!r} at node "
                         f"{net.labels[bad[0]]!r}")
    return out

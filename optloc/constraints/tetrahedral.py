"""Angle-induced tetrahedral constraints, one vertex knowing the global Z axis.

chen2022-angle-tetrahedra Algorithm 1.  For a tetrahedron ``1234`` whose
vertex 1 knows the direction of the global Z axis, the similar tetrahedron
``q1' .. q4'`` is built from angles only (eqs. (3)-(9)) in the frame
``1'-X0Y0Z0`` (Z0 = global Z, vertex 2' in the half-plane Y0 > 0 of
``P_{Y0 1' Z0}``, X0 by the right-hand rule).  The rows ``[b, c, d]`` of an
orthonormal basis of the 6-dimensional null space of the ``3 x 9`` matrix
``S`` (after (17)) give the ``6 x 3`` blocks of (19),
``A p_1 + B p_2 + C p_3 + D p_4 = 0`` with ``A = -(B + C + D)``.

The constraint is invariant under translations, rotations about Z and
scalings (Lemma 2), and in fact under separate scalings of the horizontal
and the vertical coordinates (columns 4 and 6 of ``K_A`` in (26)), which is
why two anchors at the same height, or one above the other, do not
localize any network although ``Rank(R_A) = 3n - 6`` can hold (the paper's
Theorem 2 overlooks this; ``tests/test_tetrahedral.py`` shows it).

Sign rules.  (5) and (8) need the sign of ``b_1j . (b_12 x Z)``; with only
node-to-node angles it follows from the Gram matrix ``G`` of the unit rays
``b_12, b_13, b_14`` and their Z angles ``c_z``: ``Z = [b_12 b_13 b_14] w``
with ``w = G^{-1} c_z``, so ``b_13 . (b_12 x Z) = -w_3 V`` and
``b_14 . (b_12 x Z) = w_2 V`` where ``V = det[b_12 b_13 b_14]``; ``|V| =
sqrt(det G)`` and its sign is the orientation that the ray-plane angle at
vertex 1 measures.  (6) and (9) use ``b_1j . Y0 = (cos a_2j - cos a_2Z cos
a_jZ) / sin a_2Z``.
"""

from __future__ import annotations

from collections.abc import Collection
from typing import Any

import numpy as np

from ..data_types import ArrayLike
from ..exceptions import DegenerateNeighbourhoodError, InputError, MeasurementError
from ..geometry import DEGENERACY_TOL, null_space_batch
from ..measurements import Measurements
from .base import ConstraintBatch, csr_rows
from .degeneracy import DEFAULT_POLICY, NEAR_DEGENERACY_TOL, Degeneracy, noise_floor, relative_sigma, repair_blocks

__all__ = ["tetrahedral_constraints", "similar_tetrahedra", "tetrahedral_blocks", "s_matrix", "ZLINE_TOL",
           "TetrahedralBatch"]

#: Vertex 2 counts as on the Z line through vertex 1 when the sine of its Z
#: angle is below this; another vertex then takes its place (Step 1).
ZLINE_TOL = 1e-3


def similar_tetrahedra(z_angles: ArrayLike, angles: ArrayLike, scales: ArrayLike,
                       orientation: ArrayLike, volume: ArrayLike | None = None, robust: bool = True) -> np.ndarray:
    """Coordinates ``q1' .. q4'`` of the similar tetrahedra, eqs. (3)-(9).

    Parameters
    ----------
    z_angles : array_like, shape (m, 3)
        Angles between the global Z axis and the rays ``1->2, 1->3, 1->4``.
    angles : array_like, shape (m, 3)
        Interior angles at vertex 1: ``alpha_213, alpha_214, alpha_314``.
    scales : array_like, shape (m, 2)
        ``l_13 / l_12`` and ``l_14 / l_12`` (law of sines).
    orientation : array_like, shape (m,)
        Sign of ``det[b_12, b_13, b_14]`` (from a ray-plane angle at vertex 1).
    volume : array_like, shape (m,), optional
        ``|det[b_12, b_13, b_14]|`` if known otherwise (the builder takes it
        from the ray-plane angle); default ``sqrt(|det G|)`` from the
        interior angles.  Either way ``w V`` of the sign rules is computed as
        ``adj(G) c_z / V`` (no ``G^-1``, whose noise a flat tetrahedron
        amplifies by ``1 / V^2``).
    robust : bool
        True (default): ``x_j`` is the inverse-variance mean of ``sqrt(1 -
        (b_1j.Z)^2 - (b_1j.Y0)^2)`` (with the sign of (5), (8); error about
        noise / ``|x_j|``) and of (5), (8) (error about noise / ``V``), weights
        ``x_j^2`` and ``V^2``; ``y_j`` from ``b_1j . Y0`` directly.  False:
        the printed order, ``x`` from (5), (8) and ``y`` from the norm.  Equal
        without noise; at 0.01 rad on chen2022 Fig. 2 the printed order gives
        a median RMSE of 0.76, the robust one 0.15 (40 seeds).

    Returns
    -------
    numpy.ndarray
        ``(m, 4, 3)``; ``q1' = 0`` and ``||q2'|| = 1``.

    References
    ----------
    chen2022-angle-tetrahedra eqs. (3)-(9), Fig. 1.

    Examples
    --------
    >>> p = np.array([[0.0, 0, 0], [1, 0, 1], [0, 2, 0], [0, 0, 3]])
    >>> e = p[1:] - p[0]; b = e / np.linalg.norm(e, axis=1)[:, None]
    >>> za = np.arccos(b[:, 2]); ang = np.arccos([b[0] @ b[1], b[0] @ b[2], b[1] @ b[2]])
    >>> l = np.linalg.norm(e, axis=1)
    >>> q = similar_tetrahedra([za], [ang], [l[1:] / l[0]], [np.sign(np.linalg.det(b))])
    >>> np.round(q[0, 1], 4).tolist()  # q2' = [0, sin a_2Z, cos a_2Z]
    [0.0, 0.7071, 0.7071]
    """
    za = _angles(z_angles, "z_angles", 3)
    ang = _angles(angles, "angles", 3)
    sc = np.asarray(scales, dtype=float).reshape(-1, 2)
    sgn = np.sign(np.asarray(orientation, dtype=float).reshape(-1))
    if not (np.isfinite(sc).all() and (sc > 0).all()):
        raise InputError("scales: expected positive finite length ratios")
    cz, sz = np.cos(za), np.sin(za)
    c23, c24, c34 = np.cos(ang).T
    m = za.shape[0]
    gram = np.empty((m, 3, 3))
    gram[:, [0, 1, 2], [0, 1, 2]] = 1.0
    gram[:, 0, 1] = gram[:, 1, 0] = c23
    gram[:, 0, 2] = gram[:, 2, 0] = c24
    gram[:, 1, 2] = gram[:, 2, 1] = c34
    det_g = np.linalg.det(gram)
    absvol = np.sqrt(np.abs(det_g)) if volume is None else np.abs(np.asarray(volume, float).reshape(-1))
    vol = sgn * absvol
    # w V with w = G^-1 c_z = adj(G) c_z / det G and det G = V^2: adj(G) c_z / V, so a noisy (even
    # negative) det G of a flat tetrahedron does not enter; the adjugate is smooth in the angles
    adj = np.cross(gram[:, [1, 2, 0], :], gram[:, [2, 0, 1], :])  # rows: cofactors of the symmetric G
    adj_cz = np.einsum("mij,mj->mi", adj, cz)
    with np.errstate(divide="ignore", invalid="ignore"):
        # b_1j . (b_12 x Z) / sin a_2Z
        sin_plane = np.stack([-adj_cz[:, 2], adj_cz[:, 1]], axis=1) / (vol * sz[:, 0])[:, None]
    y_dir = (np.stack([c23, c24], 1) - cz[:, :1] * cz[:, 1:]) / sz[:, :1]  # b_1j . Y0
    q = np.zeros((m, 4, 3))
    q[:, 1] = np.stack([np.zeros(m), sz[:, 0], cz[:, 0]], 1)  # (3)
    z = sc * cz[:, 1:]  # (4), (7)
    if robust:
        # x_j two ways: from the unit norm of b_1j (error ~ noise / |x_j|) with the sign of (5), (8), and
        # (5), (8) themselves (error ~ noise / V); combined by inverse variances x_j^2 and V^2; y direct
        xs = np.sqrt(np.clip(1.0 - cz[:, 1:] ** 2 - y_dir**2, 0.0, None)) * np.where(sin_plane > 0, 1.0, -1.0)
        ok = np.isfinite(sin_plane)
        xp = np.where(ok, sin_plane, 0.0)
        a, b = xs**2, np.where(ok, (vol**2)[:, None], 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = sc * np.where(a + b > 0, (a * xs + b * xp) / (a + b), xs)
        y = sc * y_dir
    else:  # as printed
        x = sc * np.abs(sin_plane) * np.where(sin_plane > 0, 1.0, -1.0)  # (5), (8)
        y = np.where(y_dir > 0, 1.0, -1.0) * np.sqrt(np.clip(sc**2 - z**2 - x**2, 0.0, None))  # (6), (9)
    q[:, 2:] = np.stack([x, y, z], axis=-1)
    return q


def s_matrix(q: ArrayLike) -> np.ndarray:
    """The ``3 x 9`` matrices ``S`` of (17) for ``q`` of shape ``(m, 4, 3)``.

    Examples
    --------
    >>> s_matrix(np.arange(12.0).reshape(1, 4, 3)).shape
    (1, 3, 9)
    """
    q = np.asarray(q, dtype=float)
    x, y, z = q[:, 1:, 0], q[:, 1:, 1], q[:, 1:, 2]
    s = np.zeros((q.shape[0], 3, 3, 3))
    s[:, 0, :, 0], s[:, 0, :, 1] = x, y
    s[:, 1, :, 0], s[:, 1, :, 1] = -y, x
    s[:, 2, :, 2] = z
    return s.reshape(-1, 3, 9)


def tetrahedral_blocks(q: ArrayLike, *, tol: float = DEGENERACY_TOL) -> np.ndarray:
    """Blocks ``A, B, C, D`` of (19) from similar tetrahedra ``q`` (Algorithm 1, Step 3).

    Parameters
    ----------
    q : array_like, shape (m, 4, 3)
        Vertex coordinates in the frame ``1'-X0Y0Z0`` (any scale).
    tol : float
        Relative singular-value tolerance for ``Rank(S) = 3``.

    Returns
    -------
    numpy.ndarray
        ``(m, 4, 6, 3)``; rows of ``[B, C, D]`` are an orthonormal basis of
        ``Null(S)`` (rows 1, 2, 4, 5 horizontal, rows 3, 6 vertical, as
        printed in Example 1), and ``A = -(B + C + D)``.

    Raises
    ------
    DegenerateNeighbourhoodError
        When ``Rank(S) < 3`` (all vertices on the Z line or in one horizontal plane).

    References
    ----------
    chen2022-angle-tetrahedra eqs. (17)-(19), Lemma 1.

    Examples
    --------
    >>> q = np.array([[[0.0, 0, 0], [0, 1, 0], [1, 0, 0], [0, 0, 1]]])
    >>> blocks = tetrahedral_blocks(q)
    >>> blocks.shape, bool(np.allclose(np.einsum("mkrc,mkc->mr", blocks, q + 5.0), 0))
    ((1, 4, 6, 3), True)
    """
    blocks, bad = _blocks(q, tol)
    if bad.any():
        raise DegenerateNeighbourhoodError(f"tetrahedron {int(np.argmax(bad))}: Rank(S) < 3 (the vertices are "
                                           f"on the Z line or in one horizontal plane)")
    return blocks


def _blocks(q, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Blocks of (19) and the mask of tetrahedra with ``Rank(S) < 3`` (their blocks are meaningless).

    ``S`` splits into its x-y rows (on the x, y columns) and its z row (on the
    z columns), so ``Null(S)`` is the direct sum of a 4-dimensional x-y part
    and a 2-dimensional z part; taking their bases separately keeps every
    row either horizontal or vertical, as in the printed Example 1, and lets
    ``M`` decouple into x-y and z.
    """
    s = s_matrix(q)
    xy, z = np.array([0, 1, 3, 4, 6, 7]), np.array([2, 5, 8])
    b_xy, m_xy = null_space_batch(s[:, :2][:, :, xy], tol)
    b_z, m_z = null_space_batch(s[:, 2:][:, :, z], tol)
    bad = (m_xy.sum(axis=1) != 4) | (m_z.sum(axis=1) != 2)
    null = np.zeros((len(s), 6, 9))
    null[:, np.array([0, 1, 3, 4])[:, None], xy] = np.transpose(b_xy[:, :, 2:], (0, 2, 1))
    null[:, np.array([2, 5])[:, None], z] = np.transpose(b_z[:, :, 1:], (0, 2, 1))
    bcd = np.transpose(null.reshape(-1, 6, 3, 3), (0, 2, 1, 3))  # (m, vertex 2..4, 6 rows, 3)
    return np.concatenate([-bcd.sum(axis=1, keepdims=True), bcd], axis=1), bad


def _angles(value, name: str, width: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float).reshape(-1, width)
    if not np.isfinite(arr).all():
        raise InputError(f"{name}: NaN or infinite angle")
    if ((arr < 0) | (arr > np.pi)).any():
        raise InputError(f"{name}: expected angles in [0, pi] radians")
    return arr


def tetrahedral_constraints(
    measurements: Measurements,
    *,
    tol: float = DEGENERACY_TOL,
    zline_tol: float = ZLINE_TOL,
    degenerate: str = DEFAULT_POLICY,
    near_tol: float = NEAR_DEGENERACY_TOL,
    skip: Collection | None = None,
) -> TetrahedralBatch:
    """One angle-induced constraint per tetrahedron of the network (Algorithm 1).

    Vertex 1 is the tetrahedron's first (Z-aware) node; vertex 2 its second
    unless that one lies on the Z line through vertex 1 (``sin`` of its Z
    angle below ``zline_tol``), when the remaining vertex farthest from the
    line takes its place.  Per tetrahedron ``[z, a, b, c]`` the builder reads:
    ``z_angle`` records at ``z`` to ``a, b, c``; the three interior ``angle``
    records at ``z``; one ``ray_plane_angle`` at ``z`` over ``{a, b, c}``
    (any ray and plane order); and, for the law of sines, in triangles
    ``(z, 2, 3)`` and ``(z, 3, 4)`` (or ``(z, 2, 4)``) the angle at one more
    vertex (the third follows from the angle sum).

    Parameters
    ----------
    measurements : Measurements
        Its network's ``tetrahedra`` are the tetrahedral angle sets.
    tol : float
        Degeneracy measure (below) and rank tolerance of ``S`` at or below
        which a tetrahedron is exactly coplanar.
    zline_tol : float
        See above.
    degenerate : {"weight", "skip", "raise"}
        What to do with a degenerate or near-degenerate tetrahedron
        (:mod:`~optloc.constraints.degeneracy`).  The measure is ``nu =
        sqrt(2) |det[b_12, b_13, b_14]|`` (1 for a regular tetrahedron, 0
        for a coplanar one), with ``|det|`` taken from the most decisive
        ray-plane angle, ``|cos| sin(alpha_km)`` (linear in the angle errors;
        the Gram determinant of the interior angles is quadratic in ``det``,
        and at 0.01 rad noise it is negative half the time for chen2022
        Fig. 2's flat tetrahedron 6234, ``nu = 0.086``).  Near degenerate:
        ``nu < max(near_tol, 3 sqrt(2) s)``, ``s`` the largest sigma (rad) of
        its records; ``"weight"`` (default) scales its rows by ``nu / that``.
        Exactly degenerate (``nu <= tol``, all vertices on the Z line,
        ``Rank(S) < 3``): no constraint exists; ``"raise"`` raises, the
        others skip it.
    near_tol : float
        Near-degeneracy threshold before the noise floor (default 0.02).
    skip : collection of keys, optional
        Tetrahedra ``("tetrahedron", t)`` (``t`` indexes ``network.tetrahedra``)
        to leave out whatever the data (not even their records are read).

    Returns
    -------
    TetrahedralBatch
        A :class:`ConstraintBatch` with ``skipped`` (keys ``("tetrahedron",
        t)``), ``weighted`` and ``degenerate`` (see
        :class:`~optloc.constraints.degeneracy.BuilderResult`); ``batches``
        is ``[self]`` (empty when no constraint was built).
        ``source="tetrahedral"``, nodes ``(m, 4)`` in vertex order ``1..4``
        (Z-aware node first), blocks ``(m, 4, 6, 3)`` = ``A, B, C, D``, owner
        the Z-aware node (Algorithm 2, step 3).  Provenance (``records``):
        the three ``z_angle`` and the three interior ``angle`` records at
        vertex 1, every ``ray_plane_angle`` record at vertex 1 over the
        other three (all compete for the orientation, the most decisive
        wins), and the second-vertex angles of the law of sines that the
        length ratios took (those of triangles ``(1, 2, 3)`` and
        ``(1, 3, 4)``, and of ``(1, 2, 4)`` when one of those gave no ratio).

    Raises
    ------
    MeasurementError
        A needed angle is missing (the message names the tetrahedron and the angle).
    DegenerateGeometryError
        With ``degenerate="raise"``: a (near-)coplanar tetrahedron, named by labels.

    References
    ----------
    chen2022-angle-tetrahedra Algorithm 1, eqs. (3)-(19).

    Examples
    --------
    >>> from optloc.network import Network
    >>> from optloc.measurements import simulate
    >>> p = [[0, 0, 0], [1, 0, 0.3], [0, 1, 0.6], [0.2, 0.3, 1]]
    >>> net = Network(p, [], anchors=[0, 1], sensors="angle", knows_z=[True, False, False, False],
    ...               tetrahedra=[[0, 1, 2, 3]], seed=0)
    >>> batch = tetrahedral_constraints(simulate(net, seed=0))
    >>> batch.blocks.shape, float(np.abs(batch.residuals(net.positions)).max()) < 1e-12
    ((1, 4, 6, 3), True)
    >>> from collections import Counter
    >>> sorted(Counter(simulate(net).locate(batch.records_of(0))[0].tolist()).items())
    [('angle', 7), ('ray_plane_angle', 1), ('z_angle', 3)]
    """
    if not (0 < tol < 1) or not (0 < zline_tol < 1):
        raise InputError(f"tol, zline_tol: expected values in (0, 1), got {tol!r}, {zline_tol!r}")
    net = measurements.network
    deg = Degeneracy(degenerate, near_tol, skip=skip, labels=net.labels, builder="tetrahedral_constraints")
    all_tet = net.tetrahedra
    if not len(all_tet):
        return deg.finish(_empty())
    index = np.flatnonzero(~deg.forced_mask([("tetrahedron", t) for t in range(len(all_tet))]))
    tet = all_tet[index]
    if not len(tet):
        return deg.finish(_empty())
    look = _Lookups(measurements)
    rows = np.arange(len(tet))

    def need(vals: np.ndarray, what) -> np.ndarray:
        miss = np.argwhere(np.isnan(vals))
        if miss.size:
            t, c = (int(v) for v in miss[0])
            raise MeasurementError(f"tetrahedra[{int(index[t])}] (nodes {[net.labels[v] for v in tet[t]]}): "
                                   f"missing {what(t, c)}")
        return vals

    v1, others = tet[:, 0], tet[:, 1:].copy()
    za = need(look.z(v1[:, None], others), lambda t, c: f"z_angle at {net.labels[v1[t]]!r} to "
                                                          f"{net.labels[others[t, c]]!r}")
    sz = np.sin(za)
    pick = np.where(sz[:, 0] >= zline_tol, 0, np.argmax(sz, axis=1))
    on_zline = sz[rows, pick] < zline_tol
    order = np.array([[0, 1, 2], [1, 0, 2], [2, 0, 1]])[pick]
    others = np.take_along_axis(others, order, 1)
    za = np.take_along_axis(za, order, 1)
    pairs = [(0, 1), (0, 2), (1, 2)]
    at1 = need(np.stack([look.angle(v1, others[:, a], others[:, b]) for a, b in pairs], 1),
               lambda t, c: f"angle at {net.labels[v1[t]]!r} between "
                            f"{net.labels[others[t, pairs[c][0]]]!r} and {net.labels[others[t, pairs[c][1]]]!r}")
    orient = need(look.orientation(v1, others)[:, None],
                  lambda t, c: f"ray_plane_angle at {net.labels[v1[t]]!r} over {[net.labels[v] for v in others[t]]}")
    ratio, second = {}, {}
    for (a, b), ang1 in zip(pairs, at1.T):
        ratio[a, b] = _sine_rule(ang1, look.angle(others[:, a], v1, others[:, b]),
                                 look.angle(others[:, b], v1, others[:, a]))
        second[a, b] = np.stack([look.angle_id(others[:, a], v1, others[:, b]),
                                 look.angle_id(others[:, b], v1, others[:, a])], 1)
    # records: z angles and angles at vertex 1, the ray-plane angles, the second-vertex angles of the
    # ratios used: (0, 1) and (1, 2) always (l3, and l4 = l3 * r12, or l3 = l4 / r12), (0, 2) when
    # l3 * r12 is not finite
    use02 = ~np.isfinite(ratio[0, 1] * ratio[1, 2])
    rec = np.concatenate([look.z_id(v1[:, None], others), np.stack([look.angle_id(v1, others[:, a], others[:, b])
                                                                    for a, b in pairs], 1),
                          second[0, 1], second[1, 2], np.where(use02[:, None], second[0, 2], -1),
                          look.orientation_ids(v1, others)], axis=1)
    l3 = ratio[0, 1]
    l4 = np.where(np.isnan(l3 * ratio[1, 2]), ratio[0, 2], l3 * ratio[1, 2])
    l3 = np.where(np.isnan(l3), l4 / ratio[1, 2], l3)
    need(np.stack([l3, l4], 1), lambda t, c: f"an angle at a second vertex of triangle "
                                             f"({net.labels[v1[t]]!r}, {net.labels[others[t, 0]]!r}, "
                                             f"{net.labels[others[t, c + 1]]!r}) (law of sines)")
    # |det[b_12, b_13, b_14]| from the decisive ray-plane angle, |cos| sin(alpha_km) (parameter docs)
    cos_rp, plane = look.orientation_volume(v1, others)
    sin_km = np.sin(look.angle(v1, plane[:, 0], plane[:, 1]))
    absvol = np.where(np.isfinite(sin_km), cos_rp * sin_km, np.sqrt(np.abs(_gram_det(np.cos(at1)))))
    nu = np.sqrt(2.0) * absvol
    sig = np.where(rec >= 0, relative_sigma(measurements)[np.maximum(rec, 0)], 0.0).max(axis=1)
    threshold = np.maximum(near_tol, noise_floor(np.sqrt(2.0) * sig, "linear"))
    q = similar_tetrahedra(za, at1, np.stack([l3, l4], 1), orient[:, 0], volume=np.maximum(absvol, 1e-300))
    blocks, bad_s = _blocks(q, tol)
    exact = on_zline | (nu <= tol) | bad_s | ~np.isfinite(blocks).all(axis=(1, 2, 3))
    factor = np.ones(len(tet))
    for t in np.flatnonzero(exact | (nu < threshold)).tolist():
        why = ("all vertices on the Z line through the Z-aware node" if on_zline[t] else
               "Rank(S) < 3 (the vertices are in one horizontal plane)" if bad_s[t] and nu[t] > tol else
               "coplanar")
        f = deg.judge(("tetrahedron", int(index[t])), float(nu[t]), float(threshold[t]), tet[t].tolist(),
                      f"tetrahedra[{int(index[t])}] ({why})", exact=bool(exact[t]))
        factor[t] = np.nan if f is None else f
    keep = np.isfinite(factor)
    blocks = blocks * factor[:, None, None, None]
    nodes = np.concatenate([v1[:, None], others], axis=1)[keep]
    if not len(nodes):
        return deg.finish(_empty())
    blocks, bad = repair_blocks(blocks[keep])
    if bad.any():
        deg.invalid([("tetrahedron", int(t)) for t in index[keep][bad]])
    out = TetrahedralBatch(nodes[~bad], blocks=blocks[~bad], source="tetrahedral", owner=v1[keep][~bad],
                           records=csr_rows(rec[keep][~bad]), check=False)
    out.validate(labels=net.labels)
    return deg.finish(out)


class TetrahedralBatch(ConstraintBatch):
    """The tetrahedral builder's :class:`ConstraintBatch`, with what it skipped, down-weighted and found degenerate.

    Attributes
    ----------
    skipped : list
        Keys ``("tetrahedron", t)`` left out.
    weighted : dict
        Key -> row factor (``degenerate="weight"``).
    degenerate : list
        Always empty (a coplanar tetrahedron has no degenerate branch); kept
        for the builders' common interface.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.skipped: list = []
        self.weighted: dict = {}
        self.degenerate: list = []

    @property
    def batches(self) -> list:
        """``[self]``, or ``[]`` without constraints (the common interface of builder results)."""
        return [self] if self.m else []

    @property
    def n_constraints(self) -> int:
        """Number of constraints."""
        return self.m


def _empty() -> TetrahedralBatch:
    # check=False: ConstraintBatch.validate cannot reshape an empty block array
    return TetrahedralBatch(np.empty((0, 4), np.int64), blocks=np.empty((0, 4, 6, 3)), source="tetrahedral",
                           check=False, records=(np.zeros(1, np.int64), np.empty(0, np.int64)))


def _sine_rule(ang1: np.ndarray, ang_a: np.ndarray, ang_b: np.ndarray) -> np.ndarray:
    """``l_1b / l_1a = sin(angle at a) / sin(angle at b)``; a missing angle from the angle sum."""
    ang_a = np.where(np.isnan(ang_a), np.pi - ang1 - ang_b, ang_a)
    ang_b = np.where(np.isnan(ang_b), np.pi - ang1 - ang_a, ang_b)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.sin(ang_a) / np.sin(ang_b)
    return np.where(np.isfinite(out) & (out > 0), out, np.nan)


def _gram_det(c: np.ndarray) -> np.ndarray:
    c23, c24, c34 = c.T
    return 1 + 2 * c23 * c24 * c34 - c23**2 - c24**2 - c34**2


class _Lookups:
    """Vectorized look-ups of angle records by node triple (NaN where absent)."""

    def __init__(self, meas: Measurements) -> None:
        self.n = n = meas.network.n
        if n >= 2_000_000:  # keys are at * n^2 + j * n + k in int64
            raise InputError(f"tetrahedral_constraints: at most 2,000,000 nodes, got {n}")
        self._ang = self._table(meas, "angle")
        self._z = self._table(meas, "z_angle")
        self._rp: dict = {}
        self._rp_vol: dict = {}  # key -> (|cos|, k, m) of the decisive record
        self._rp_ids: dict = {}
        t = meas.tables.get("ray_plane_angle")
        if t is not None:
            cos = np.cos(t.value)
            first = meas.offsets["ray_plane_angle"]
            order = np.argsort(-np.abs(cos), kind="stable")  # the most decisive record of a set wins
            for r in order.tolist():
                ray, k, m = t.to[r].tolist()
                trip = (k, m, ray)  # sign of cos = sign det[b_k, b_m, b_ray]
                key = (int(t.at[r]), *sorted(trip))
                self._rp.setdefault(key, np.sign(cos[r]) * _parity(trip))
                self._rp_vol.setdefault(key, (abs(float(cos[r])), k, m))
                self._rp_ids.setdefault(key, []).append(first + r)

    def _table(self, meas, kind):
        t = meas.tables.get(kind)
        if t is None:
            return np.empty(0, np.int64), np.empty(0), np.empty(0, np.int64)
        to = t.to if t.to.ndim == 2 else np.stack([t.to, t.to], 1)
        keys = (t.at * self.n + to.min(axis=1)) * self.n + to.max(axis=1)
        order = np.argsort(keys)
        return keys[order], t.value[order], meas.offsets[kind] + order

    @staticmethod
    def _find(table, keys) -> tuple[np.ndarray, np.ndarray]:
        """Positions in ``table`` of ``keys`` and whether each is there."""
        k = table[0]
        if not k.size:
            return np.zeros(keys.shape, np.int64), np.zeros(keys.shape, bool)
        pos = np.clip(np.searchsorted(k, keys), 0, k.size - 1)
        return pos, k[pos] == keys

    def _get(self, table, keys) -> np.ndarray:
        pos, hit = self._find(table, keys)
        return np.where(hit, table[1][pos], np.nan) if table[0].size else np.full(keys.shape, np.nan)

    def _get_id(self, table, keys) -> np.ndarray:
        pos, hit = self._find(table, keys)
        return np.where(hit, table[2][pos], -1) if table[0].size else np.full(keys.shape, -1, np.int64)

    @staticmethod
    def _angle_key(n, at, a, b):
        return (at * n + np.minimum(a, b)) * n + np.maximum(a, b)

    def angle(self, at, a, b) -> np.ndarray:
        """Interior angle at ``at`` between the rays to ``a`` and ``b``."""
        return self._get(self._ang, self._angle_key(self.n, at, a, b))

    def angle_id(self, at, a, b) -> np.ndarray:
        """Global id of the record behind :meth:`angle` (-1: none)."""
        return self._get_id(self._ang, self._angle_key(self.n, at, a, b))

    def z(self, at, to) -> np.ndarray:
        """Angle between the global Z axis and the ray ``at -> to``."""
        return self._get(self._z, (at * self.n + to) * self.n + to)

    def z_id(self, at, to) -> np.ndarray:
        """Global id of the record behind :meth:`z` (-1: none)."""
        return self._get_id(self._z, (at * self.n + to) * self.n + to)

    def orientation_ids(self, at, rays) -> np.ndarray:
        """Ids of every ray-plane record at ``at`` over the three rays, ``(len(at), w)`` padded with -1."""
        found = [self._rp_ids.get((i, *sorted(trip)), ()) for i, trip in zip(at.tolist(), rays.tolist())]
        out = np.full((len(at), max((len(f) for f in found), default=0)), -1, np.int64)
        for t, f in enumerate(found):
            out[t, : len(f)] = f
        return out

    def orientation_volume(self, at, rays) -> tuple[np.ndarray, np.ndarray]:
        """``|cos|`` of the decisive ray-plane record over the three rays and its plane pair ``(k, m)``.

        ``|det[b_1, b_2, b_3]| = |cos| sin(angle between b_k and b_m)``; NaN and ``(-1, -1)`` without a record.
        """
        cos = np.full(len(at), np.nan)
        plane = np.full((len(at), 2), -1, np.int64)
        for t, (i, trip) in enumerate(zip(at.tolist(), rays.tolist())):
            v = self._rp_vol.get((i, *sorted(trip)))
            if v is not None:
                cos[t], plane[t] = v[0], v[1:]
        return cos, plane

    def orientation(self, at, rays) -> np.ndarray:
        """Sign of ``det[b_r1, b_r2, b_r3]`` at ``at`` (NaN when no record covers the three rays)."""
        out = np.full(len(at), np.nan)
        for t, (i, trip) in enumerate(zip(at.tolist(), rays.tolist())):
            s = self._rp.get((i, *sorted(trip)))
            if s is not None:
                out[t] = s * _parity(trip)
        return out


def _parity(trip) -> int:
    """Sign of the permutation sorting three distinct numbers."""
    a, b, c = trip
    return 1 if (a < b) + (b < c) + (a < c) in (3, 1) else -1

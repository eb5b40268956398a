"""Algorithm 3 of fang2020-mixed-measurements: a displacement constraint from
the (ratio-of-)distance matrix of five nodes, with every degenerate branch.

Nodes are ordered ``(i, j, k, h, l)``; distances may carry any common scale
(``D_r`` of eq. (34) works as well as ``D`` of eq. (17)).

Slip in the paper: eq. (21) assigns ``mu_ih = V_jkil / V_jklh`` and
``mu_il = V_jkli / V_jklh``, but by (22) ``V_jkil`` is the volume with ``q_l``
replaced by ``q_i`` and ``V_jkli`` the one with ``q_h`` replaced.  The
barycentric coordinate of ``i`` for vertex ``x`` is the volume with ``q_x``
replaced by ``q_i``, so the two are swapped in print; this module uses the
correct assignment (see ``tests/test_algorithm3.py``).
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import product

import numpy as np

from ..data_types import ArrayLike
from ..exceptions import DegenerateNeighbourhoodError
from ..geometry import (
    DEGENERACY_TOL,
    affine_distance_sq,
    cayley_menger_area_sq,
    classical_mds,
    normalized_area,
    normalized_volume,
    signed_volume,
)

__all__ = ["algorithm3", "coplanar_constraint", "barycentric_coplanar", "colinear_weights"]


def _check(d2: np.ndarray, labels=None) -> float:
    s = d2.shape[0]
    off = d2[~np.eye(s, dtype=bool)]
    if not np.isfinite(off).all():
        raise DegenerateNeighbourhoodError("distance matrix has NaN or inf entries")
    if (off <= 0).any():
        a, b = np.argwhere((d2 <= 0) & ~np.eye(s, dtype=bool))[0]
        who = (labels[a], labels[b]) if labels is not None else (int(a), int(b))
        raise DegenerateNeighbourhoodError(f"nodes {who[0]!r} and {who[1]!r} are collocated (zero distance)")
    return float(off.max())


def _is_flat_volume(d2, idx, dmax2, tol) -> bool:
    # scale-free, and |V^2|: noisy distances can give V^2 < 0, which is noise, not exact flatness
    return normalized_volume(d2, idx) <= tol


def _is_flat_area(d2, idx, dmax2, tol) -> bool:
    return normalized_area(d2, idx) <= tol


def barycentric_coplanar(d2: np.ndarray, x: int, tri: Sequence[int]) -> np.ndarray:
    """Barycentric coordinates of ``x`` in the plane triangle ``tri`` (Algorithm 2).

    The absolute values are area ratios (26) from Cayley-Menger areas (23);
    the signs (27) are the ones whose affine combination reproduces the
    measured distances from ``x`` to the triangle's vertices (the distance-only
    sign test of Diao et al.), with ``sum mu = 1``.  Noisy area ratios do not
    sum to 1 exactly; the result is projected onto ``sum mu = 1`` (the
    nearest barycentric vector), so the constraint is translation invariant.

    Returns
    -------
    numpy.ndarray
        ``(3,)`` weights ``mu`` with ``p_x = sum mu_t p_t``.
    """
    a, b, c = tri
    # |S^2|: noisy distances can give S^2 < 0 (the measure of normalized_area reads the same)
    area = np.sqrt(abs(cayley_menger_area_sq(d2, a, b, c)))
    mags = np.array(
        [
            np.sqrt(abs(cayley_menger_area_sq(d2, x, b, c))),
            np.sqrt(abs(cayley_menger_area_sq(d2, x, c, a))),
            np.sqrt(abs(cayley_menger_area_sq(d2, x, a, b))),
        ]
    ) / area
    scale = d2[np.ix_(list(tri) + [x], list(tri) + [x])].max()
    best, best_score = None, np.inf
    for signs in product((1.0, -1.0), repeat=3):
        mu = mags * np.asarray(signs)
        score = abs(mu.sum() - 1.0) + sum(
            abs(affine_distance_sq(d2, mu, tri, t) - d2[x, t]) for t in tri
        ) / scale
        if score < best_score - 1e-12:
            best, best_score = mu, score
    return best + (1.0 - best.sum()) / 3.0


def colinear_weights(d2: np.ndarray, tri: Sequence[int]) -> tuple[tuple[int, int, int], np.ndarray]:
    """The colinear constraint (28)-(29) among three colinear points.

    With ``b`` the middle point of ``(a, b, c)`` (the one outside the longest
    pair), ``e_ab = (d_ab / d_bc) e_bc``, i.e. weights ``(-1, 1 + rho, -rho)`` on
    ``(a, b, c)``.
    """
    t = list(tri)
    pairs = [(t[0], t[1], t[2]), (t[0], t[2], t[1]), (t[1], t[2], t[0])]  # (end, end, middle)
    a, c, b = max(pairs, key=lambda p: d2[p[0], p[1]])
    rho = np.sqrt(d2[a, b] / d2[b, c])
    return (a, b, c), np.array([-1.0, 1.0 + rho, -rho])


def algorithm3(d2: ArrayLike, tol: float = DEGENERACY_TOL, labels: Sequence | None = None, *,
               return_measure: bool = False) -> tuple:
    """Displacement constraint of node 0 from the distances among five nodes.

    Parameters
    ----------
    d2 : array_like, shape (5, 5)
        Squared (ratio-of-)distances among ``(i, j, k, h, l)``.
    tol : float
        Scale-free flatness (:func:`~optloc.geometry.normalized_volume`,
        :func:`~optloc.geometry.normalized_area` of ``j, k, h, l`` and ``j, k,
        h``) at or below which the set counts as exactly coplanar or colinear.
    labels : sequence, optional
        Node names for error messages.
    return_measure : bool
        Also return the branch's degeneracy measure: the normalized volume
        of the MDS-embedded ``j, k, h, l`` (non-coplanar), the normalized
        area of ``j, k, h`` (coplanar), 0 (colinear).

    Returns
    -------
    weights : numpy.ndarray
        ``(5,)`` weights ``w`` with ``sum_x w_x p_x = 0`` and ``sum w = 0``.
    branch : str
        ``"non-coplanar"`` (20)-(22), ``"coplanar"`` (24)-(27) or ``"colinear"`` (28)-(29).
    measure : float
        Only with ``return_measure``.

    Raises
    ------
    DegenerateNeighbourhoodError
        When two nodes coincide.

    Examples
    --------
    >>> p = np.array([[.2, .2, .2], [0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> w, branch = algorithm3(((p[:, None] - p[None]) ** 2).sum(-1))
    >>> branch, bool(np.allclose(w @ p, 0))
    ('non-coplanar', True)
    """
    d2 = np.asarray(d2, dtype=float)
    if d2.shape != (5, 5):
        raise DegenerateNeighbourhoodError(f"expected a 5 x 5 distance matrix, got {d2.shape}")
    dmax2 = _check(d2, labels)
    i, j, k, h, l = range(5)
    if not _is_flat_volume(d2, (j, k, h, l), dmax2, tol):
        q, _ = classical_mds(d2)
        verts = [j, k, h, l]
        # the weights are ratios of embedded volumes, so the embedded one is the measure (noisy,
        # inconsistent distances can embed flatter than their Cayley-Menger |V^2| says)
        e2 = ((q[verts][:, None] - q[verts][None]) ** 2).sum(-1)
        nu = normalized_volume(e2)
        if nu > tol:
            v_all = signed_volume(q[verts])
            mu = []
            for slot in range(4):
                swapped = list(verts)
                swapped[slot] = i
                mu.append(signed_volume(q[swapped]) / v_all)
            return _out(np.concatenate([[-1.0], mu]), "non-coplanar", nu, return_measure)
    if not _is_flat_area(d2, (j, k, h), dmax2, tol):
        mu_l = barycentric_coplanar(d2, l, (j, k, h))
        return _out(np.concatenate([[0.0], -mu_l, [1.0]]), "coplanar", normalized_area(d2, (j, k, h)),
                    return_measure)
    (a, b, c), w3 = colinear_weights(d2, (j, k, h))
    w = np.zeros(5)
    w[[a, b, c]] = w3
    return _out(w, "colinear", 0.0, return_measure)


def _out(w: np.ndarray, branch: str, measure: float, return_measure: bool) -> tuple:
    return (w, branch, measure) if return_measure else (w, branch)


def coplanar_constraint(d2: ArrayLike, tol: float = DEGENERACY_TOL,
                        labels: Sequence | None = None) -> tuple[np.ndarray | None, str]:
    """The relaxed 4-node constraint (technical details, section 7).

    For nodes ``(i, j, k, h)``: when ``j, k, h`` are colinear, the colinear
    constraint (29); otherwise, when ``i`` lies in their plane, its barycentric
    coordinates (Algorithm 2); a proper tetrahedron has no constraint (None).
    """
    d2 = np.asarray(d2, dtype=float)
    if d2.shape != (4, 4):
        raise DegenerateNeighbourhoodError(f"expected a 4 x 4 distance matrix, got {d2.shape}")
    dmax2 = _check(d2, labels)
    if _is_flat_area(d2, (1, 2, 3), dmax2, tol):
        (a, b, c), w3 = colinear_weights(d2, (1, 2, 3))
        w = np.zeros(4)
        w[[a, b, c]] = w3
        return w, "colinear"
    if not _is_flat_volume(d2, (0, 1, 2, 3), dmax2, tol):
        return None, "tetrahedron"
    mu = barycentric_coplanar(d2, 0, (1, 2, 3))
    return np.concatenate([[-1.0], mu]), "coplanar"

"""Shared geometry: rotations, null spaces, MDS, Cayley-Menger measures.

Everything here works on small dense arrays (one neighbourhood at a time or a
stack of equal-sized neighbourhoods); nothing grows with the network size.
"""

from __future__ import annotations

import numpy as np

from ._utils.checks import as_seed_rng
from .data_types import ArrayLike, Seed

__all__ = [
    "DEGENERACY_TOL",
    "random_rotations",
    "null_space_batch",
    "classical_mds",
    "cayley_menger_volume_sq",
    "cayley_menger_area_sq",
    "signed_volume",
    "affine_distance_sq",
    "normalized_volume",
    "normalized_area",
]

#: Default relative thickness below which a point set counts as coplanar or
#: colinear: the ratio of the smallest to the largest singular value of its
#: centred coordinates.  1e-6 sits well above double-precision round-off of an
#: MDS embedding (about 1e-8 in length) and well below any real geometry.
DEGENERACY_TOL = 1e-6


def random_rotations(n: int, seed: Seed = None) -> np.ndarray:
    """Draw ``n`` rotation matrices uniformly from SO(3).

    Parameters
    ----------
    n : int
        Number of rotations.
    seed : None, int or numpy.random.Generator
        Source of randomness.

    Returns
    -------
    numpy.ndarray
        ``(n, 3, 3)`` proper rotation matrices.

    Examples
    --------
    >>> Q = random_rotations(2, seed=0)
    >>> bool(np.allclose(Q[0] @ Q[0].T, np.eye(3)))
    True
    """
    rng = as_seed_rng(seed)
    q = rng.standard_normal((n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def null_space_batch(a: np.ndarray, tol: float = DEGENERACY_TOL) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal null-space bases of a stack of small matrices.

    Parameters
    ----------
    a : numpy.ndarray
        ``(b, r, d)`` stack of matrices.
    tol : float
        Singular values below ``tol * s_max`` count as zero.

    Returns
    -------
    basis : numpy.ndarray
        ``(b, d, d)``: the last columns of each ``V`` (right singular vectors);
        column ``c`` of matrix ``k`` is a null vector iff ``mask[k, c]``.
    mask : numpy.ndarray
        ``(b, d)`` boolean, which columns of ``basis`` span the null space.

    Examples
    --------
    >>> basis, mask = null_space_batch(np.array([[[1.0, 1.0]]]))
    >>> int(mask.sum()), bool(np.allclose(basis[0][:, mask[0]].T @ [1, 1], 0))
    (1, True)
    """
    a = np.asarray(a, dtype=float)
    b, r, d = a.shape
    _, s, vt = np.linalg.svd(a, full_matrices=True)
    smax = s[:, :1] if s.shape[1] else np.zeros((b, 1))
    rank = (s > tol * np.maximum(smax, np.finfo(float).tiny)).sum(axis=1)
    cols = np.arange(d)[None, :]
    mask = cols >= rank[:, None]
    return np.transpose(vt, (0, 2, 1)), mask


def classical_mds(dist_sq: np.ndarray, dim: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Embed points from squared distances (Algorithm 1 of fang2020-technical-details).

    Parameters
    ----------
    dist_sq : numpy.ndarray
        ``(m, m)`` symmetric matrix of squared distances.
    dim : int
        Embedding dimension.

    Returns
    -------
    coords : numpy.ndarray
        ``(m, dim)`` coordinates congruent to the original points.
    eigvals : numpy.ndarray
        The eigenvalues of ``X = -J D J / 2`` in decreasing order; their ratios
        tell the affine dimension of the point set.

    Examples
    --------
    >>> p = np.array([[0., 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3]])
    >>> q, _ = classical_mds(((p[:, None] - p[None]) ** 2).sum(-1))
    >>> d = np.linalg.norm(q[:, None] - q[None], axis=-1)
    >>> bool(np.allclose(d, np.linalg.norm(p[:, None] - p[None], axis=-1)))
    True
    """
    m = dist_sq.shape[0]
    j = np.eye(m) - np.full((m, m), 1.0 / m)
    x = -0.5 * j @ dist_sq @ j
    w, v = np.linalg.eigh((x + x.T) / 2)
    order = np.argsort(w)[::-1]
    w, v = w[order], v[:, order]
    coords = v[:, :dim] * np.sqrt(np.clip(w[:dim], 0.0, None))
    return coords, w


def cayley_menger_volume_sq(d2: np.ndarray, a: int, b: int, c: int, e: int) -> float:
    """``V^2`` of the tetrahedron ``(a, b, c, e)`` from squared distances.

    fang2020-mixed-measurements eq. (18): ``288 V^2 = det(2 G)`` with ``G`` the
    Gram matrix of the edges from vertex ``a``.
    """
    g = _gram(d2, a, (b, c, e))
    return float(np.linalg.det(2.0 * g) / 288.0)


def cayley_menger_area_sq(d2: np.ndarray, a: int, b: int, c: int) -> float:
    """``S^2`` of the triangle ``(a, b, c)`` from squared distances (eq. (23))."""
    g = _gram(d2, a, (b, c))
    return float(np.linalg.det(2.0 * g) / 16.0)


def _gram(d2: np.ndarray, a: int, others) -> np.ndarray:
    o = np.asarray(others)
    return 0.5 * (d2[a, o][:, None] + d2[a, o][None, :] - d2[np.ix_(o, o)])


def signed_volume(q: np.ndarray) -> float:
    """``det([[1, 1, 1, 1], [q_1, q_2, q_3, q_4]]) / 6`` for ``q`` of shape (4, 3)."""
    return float(np.linalg.det(np.vstack([np.ones(4), np.asarray(q, float).T])) / 6.0)


def affine_distance_sq(d2: np.ndarray, weights: np.ndarray, idx: ArrayLike, x: int) -> float:
    """Squared distance from point ``x`` to ``sum_y w_y p_y`` (``sum w = 1``).

    Uses only squared distances: ``||p_x - sum w_y p_y||^2 =
    sum_y w_y d_xy^2 - 1/2 sum_{y,z} w_y w_z d_yz^2``.
    """
    idx = np.asarray(idx)
    w = np.asarray(weights, float)
    return float(w @ d2[x, idx] - 0.5 * w @ d2[np.ix_(idx, idx)] @ w)


def normalized_volume(d2: np.ndarray, idx: tuple[int, ...] = (0, 1, 2, 3)) -> float:
    """Scale-free thickness of the tetrahedron ``idx``: its volume over that of a regular one.

    ``nu = 6 sqrt(2) |V| / l^3`` with ``l^2`` the mean of the six squared
    edges, so ``nu = 1`` for a regular tetrahedron (the largest volume for a
    given ``l``), ``0`` for a coplanar one.  Noisy distances can give a
    Cayley-Menger ``V^2 < 0`` (no tetrahedron has them); ``|V^2|`` is used, so
    the measure then reads the size of the inconsistency (about
    ``0.75 sqrt(sigma)`` for a flat set under relative distance noise
    ``sigma``) instead of claiming exact flatness.

    Examples
    --------
    >>> p = np.array([[0.0, 0, 0], [1, 0, 0], [0.5, 3 ** 0.5 / 2, 0], [0.5, 3 ** 0.5 / 6, (2 / 3) ** 0.5]])
    >>> round(normalized_volume(((p[:, None] - p[None]) ** 2).sum(-1)), 12)
    1.0
    """
    idx = list(idx)
    v2 = abs(cayley_menger_volume_sq(d2, *idx))
    sub = np.asarray(d2, float)[np.ix_(idx, idx)]
    l2 = sub[np.triu_indices(4, 1)].mean()
    return float(6.0 * np.sqrt(2.0) * np.sqrt(v2) / l2**1.5) if l2 > 0 else 0.0


def normalized_area(d2: np.ndarray, idx: tuple[int, ...] = (0, 1, 2)) -> float:
    """Scale-free thickness of the triangle ``idx``: its area over that of an equilateral one.

    ``4 |S| / (sqrt(3) l^2)`` with ``l^2`` the mean squared side (1 for an
    equilateral triangle, 0 for a colinear one; ``|S^2|`` as in
    :func:`normalized_volume`).

    Examples
    --------
    >>> p = np.array([[0.0, 0, 0], [2, 0, 0], [1, 3 ** 0.5, 0]])
    >>> round(normalized_area(((p[:, None] - p[None]) ** 2).sum(-1)), 12)
    1.0
    """
    idx = list(idx)
    s2 = abs(cayley_menger_area_sq(d2, *idx))
    sub = np.asarray(d2, float)[np.ix_(idx, idx)]
    l2 = sub[np.triu_indices(3, 1)].mean()
    return float(4.0 * np.sqrt(s2) / (np.sqrt(3.0) * l2)) if l2 > 0 else 0.0

"""Null space of a symmetric positive semidefinite sparse matrix, small or large."""

from __future__ import annotations

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .._utils.checks import matrix_norm1
from .tolerances import DENSE_LIMIT

__all__ = ["psd_nullspace", "gram_nullspace"]

#: Largest number of null vectors sought by the sparse path.
MAX_NULL_VECTORS = 256



def psd_nullspace(a: sp.spmatrix, rtol: float, *, max_k: int = MAX_NULL_VECTORS
                  ) -> tuple[np.ndarray, np.ndarray, bool]:
    """Eigenpairs of a PSD matrix with eigenvalue ``<= rtol * ||a||_1``.

    Returns ``(eigenvalues, vectors, complete)`` with orthonormal columns.
    Dense for order ``<= DENSE_LIMIT`` (the dense copy is then at most 72 MB);
    otherwise ``eigsh`` in shift-invert mode at a small negative shift, asking
    for more eigenpairs until one lies above the threshold or ``max_k`` are
    found (then ``complete`` is False: the null space may be larger).
    """
    n = a.shape[0]
    scale = matrix_norm1(a)
    thr = rtol * scale
    if n == 0:
        return np.zeros(0), np.zeros((0, 0)), True
    if n <= DENSE_LIMIT or scale == 0:
        w, v = la.eigh(a.toarray())  # small by the branch condition (or all zero)
        keep = w <= thr
        return w[keep], v[:, keep], True
    shift = -max(thr, 1e-12 * scale)
    op = spla.splu((a - shift * sp.identity(n)).tocsc(), permc_spec="MMD_AT_PLUS_A")
    inv = spla.LinearOperator((n, n), matvec=op.solve, dtype=float)
    k = 8
    limit = min(max_k, n - 2)
    while True:
        k = min(k, limit)
        mu, v = spla.eigsh(inv, k=k, which="LA")
        w = 1.0 / mu + shift
        keep = w <= thr
        if keep.sum() < k:
            return w[keep], v[:, keep], True
        if k >= limit:
            return w[keep], v[:, keep], False
        k *= 2


def gram_nullspace(r: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Eigenpairs of ``r^T r`` with eigenvalue ``<= threshold``, from the SVD of ``r``.

    Same answer as ``eigh(r^T r)`` in exact arithmetic, but the null vectors
    carry errors of about ``eps ||r|| / sigma_gap`` instead of ``eps ||r||^2 /
    lambda_gap``: with a soft mode at ``1e-11`` of the norm next to the null
    space, the eigenvectors of the Gram matrix mix with it at 1e-5, enough to
    move distant nodes past a 1e-6 node tolerance; the singular vectors do not.

    Examples
    --------
    >>> r = np.array([[1.0, -1.0, 0.0], [0.0, 1.0, -1.0]])
    >>> w, v = gram_nullspace(r, 1e-12)
    >>> w.shape, np.round(np.abs(v[:, 0]), 6).tolist()
    ((1,), [0.57735, 0.57735, 0.57735])
    """
    rows, n = r.shape
    _, sv, vt = la.svd(r, full_matrices=rows < n)
    lam = np.zeros(n)
    lam[: sv.size] = sv**2
    keep = lam <= threshold
    order = np.argsort(lam[keep])
    return lam[keep][order], vt.T[:, keep][:, order]

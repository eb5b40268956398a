"""Null space of a symmetric positive semidefinite sparse matrix, small or large."""

from __future__ import annotations

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = ["psd_nullspace", "DENSE_LIMIT"]

#: Up to this order the null space comes from a dense eigendecomposition
#: (exact and robust); above it from shift-invert Lanczos on the sparse matrix.
DENSE_LIMIT = 3000


def psd_nullspace(a: sp.spmatrix, rtol: float, *, max_k: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Eigenpairs of a PSD matrix with eigenvalue ``<= rtol * ||a||_1``.

    Returns ``(eigenvalues, vectors)`` with orthonormal columns.  Dense for
    order ``<= DENSE_LIMIT`` (the dense copy is then at most 72 MB); otherwise
    ``eigsh`` in shift-invert mode at a small negative shift, asking for more
    eigenpairs until one lies above the threshold.
    """
    n = a.shape[0]
    scale = float(abs(a).sum(axis=0).max()) if a.nnz else 0.0
    thr = rtol * scale
    if n == 0:
        return np.zeros(0), np.zeros((0, 0))
    if scale == 0:
        return np.zeros(n), np.eye(n)
    if n <= DENSE_LIMIT:
        w, v = la.eigh(a.toarray())  # small by the branch condition
        keep = w <= thr
        return w[keep], v[:, keep]
    shift = -max(thr, 1e-12 * scale)
    op = spla.splu((a - shift * sp.identity(n)).tocsc(), permc_spec="MMD_AT_PLUS_A")
    inv = spla.LinearOperator((n, n), matvec=op.solve, dtype=float)
    k = 8
    limit = max_k or n - 2
    while True:
        k = min(k, limit)
        mu, v = spla.eigsh(inv, k=k, which="LA")
        w = 1.0 / mu + shift
        keep = w <= thr
        if keep.sum() < k or k >= limit:
            return w[keep], v[:, keep]
        k *= 2

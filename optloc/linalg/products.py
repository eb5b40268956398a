"""Sparse products with narrow dense operands.

SciPy's CSR product with an ``(n, 3)`` array (``csr_matvecs``) is about 1.8x
slower than three single-vector products (``csr_matvec``) on localization
systems (K_ff of 3,000 free nodes: 0.43 ms against 0.24 ms), and it
accumulates each entry in the same order, so the results are bit-identical.
The iterative methods multiply ``(n_f, 3)`` estimates at every step.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = ["matmul_columns"]


def matmul_columns(a: sp.csr_matrix, x: np.ndarray) -> np.ndarray:
    """``a @ x`` for a sparse ``a`` and a dense ``x`` of one or a few columns, one column at a time.

    Examples
    --------
    >>> a = sp.csr_matrix(np.array([[2.0, -1.0], [-1.0, 2.0]]))
    >>> x = np.array([[1.0, 0.0, 2.0], [0.0, 1.0, 2.0]])
    >>> bool((matmul_columns(a, x) == a @ x).all())
    True
    """
    if x.ndim == 1 or x.shape[1] > 8:
        return a @ x
    out = np.empty((a.shape[0], x.shape[1]), dtype=np.result_type(a.dtype, x.dtype))
    for j in range(x.shape[1]):
        out[:, j] = a @ x[:, j]
    return out

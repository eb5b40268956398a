"""Singularity tests of ``M_ff`` / ``K_ff`` shared by the closed form and the localizability check.

Factored out of :mod:`optloc.solvers.closed_form` (same logic) so that the
closed form and :mod:`optloc.localizability` give the same verdict with the
same tolerances:

* :func:`unanchored` -- unknowns that no constraint touches or whose
  component of the matrix graph has no anchor coupling (exactly singular,
  found structurally);
* :func:`factor_spd` -- SuperLU in symmetric mode with the minimum-degree
  ordering on ``A^T + A``, plus the two cheap singularity indicators (the
  smallest pivot relative to its diagonal entry, and ``lambda_min`` by
  Lanczos on the inverse).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla

from .._utils.checks import matrix_norm1
from .tolerances import BACKWARD_TOL, ND_MIN

__all__ = ["unanchored", "factor_spd", "splu_spd", "Factorization", "lambda_min", "metis_nested_dissection"]

#: Ordering of the sparse factorization (see benchmarks/RESULTS.md): METIS
#: nested dissection above :data:`ND_MIN` unknowns, SuperLU's minimum degree
#: on ``A^T + A`` below it (and when pymetis is missing).
ORDERING = "METIS_ND"


class _Permuted:
    """A SuperLU factorization of ``A[p][:, p]`` that reads as one of ``A``.

    ``solve`` takes and returns vectors of ``A``; ``perm_r``/``perm_c`` are the
    composed permutations, so ``Pr A Pc = L U`` holds as for SuperLU itself.
    """

    def __init__(self, lu, perm: np.ndarray) -> None:
        self._lu, self._perm = lu, perm
        inv = np.argsort(perm)
        self.shape = lu.shape
        self.perm_c, self.perm_r = lu.perm_c[inv], lu.perm_r[inv]

    # SuperLU builds L and U as new sparse matrices on every access (1.8 s for a
    # 3e4-unknown factor): only the singularity tests read them, so not the solves.
    @property
    def L(self) -> sp.csc_matrix:  # noqa: N802 - SuperLU's name
        return self._lu.L

    @property
    def U(self) -> sp.csc_matrix:  # noqa: N802 - SuperLU's name
        return self._lu.U

    def solve(self, b: np.ndarray, trans: str = "N") -> np.ndarray:
        out = np.empty_like(np.asarray(b, float))
        out[self._perm] = self._lu.solve(np.asarray(b, float)[self._perm], trans)
        return out


def splu_spd(a: sp.spmatrix):
    """SuperLU of a symmetric PSD matrix: no pivoting, symmetric mode, fill-reducing order.

    Nested dissection (METIS through pymetis) cut the factorization of a
    10^5-node ``K_ff`` from 41 s to 13 s and its fill by 40 % (mean degree
    15; ``benchmarks/RESULTS.md``); minimum degree is kept for small matrices.

    Raises ``RuntimeError`` on an exactly zero pivot, as SuperLU does.

    Examples
    --------
    >>> lu = splu_spd(sp.csc_matrix(np.array([[2.0, -1], [-1, 2]])))
    >>> lu.solve(np.array([1.0, 1.0])).round(12).tolist()
    [1.0, 1.0]
    """
    a = a.tocsc()
    opts = {"SymmetricMode": True}
    if a.shape[0] >= ND_MIN:
        try:
            import pymetis
        except ImportError:  # pragma: no cover - pymetis is a dependency
            pymetis = None
        if pymetis is not None:
            g = a.tocsr().copy()
            g.setdiag(0)
            g.eliminate_zeros()
            g = (abs(g) + abs(g.T)).tocsr()
            perm = metis_nested_dissection(g)
            lu = spla.splu(a[perm][:, perm].tocsc(), permc_spec="NATURAL", diag_pivot_thresh=0.0, options=opts)
            return _Permuted(lu, perm)
    return spla.splu(a, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=opts)


def metis_nested_dissection(g: sp.csr_matrix, vweights: np.ndarray | None = None) -> np.ndarray:
    """METIS nested-dissection order of the graph ``g`` (symmetric pattern, no diagonal), through pymetis.

    Newer pymetis takes a ``CSRAdjacency`` (``xadj``/``adjncy`` are deprecated,
    to go in 2027); older ones only the two arrays.
    """
    import pymetis

    kw = {} if vweights is None else {"vweights": vweights}
    if hasattr(pymetis, "CSRAdjacency"):
        order = pymetis.nested_dissection(pymetis.CSRAdjacency(g.indptr, g.indices), **kw)[0]
    else:  # pragma: no cover - pymetis before 2025
        order = pymetis.nested_dissection(xadj=g.indptr, adjncy=g.indices, **kw)[0]
    return np.asarray(order, np.int64)


def unanchored(a: sp.spmatrix, fa: sp.spmatrix) -> np.ndarray:
    """Unknowns with no constraint, or in components of ``a`` with no anchor coupling.

    ``a`` is block diagonal over the components of its graph, so these can be
    set aside exactly and the rest treated alone.

    Parameters
    ----------
    a : sparse matrix
        ``K_ff`` or ``M_ff``.
    fa : sparse matrix
        ``K_fa`` or ``M_fa`` (same rows).

    Returns
    -------
    numpy.ndarray
        Boolean mask over the unknowns of ``a``.

    Examples
    --------
    >>> a = sp.csr_matrix(np.array([[1.0, 0, 0], [0, 1, -1], [0, -1, 1]]))
    >>> fa = sp.csr_matrix(np.array([[-1.0], [0], [0]]))
    >>> unanchored(a, fa).tolist()
    [False, True, True]
    """
    if a.shape[0] == 0:
        return np.zeros(0, bool)
    ncomp, comp = csgraph.connected_components(a != 0, directed=False)
    coupled = np.diff(fa.tocsr().indptr) > 0
    anchored = np.zeros(ncomp, bool)
    anchored[np.unique(comp[coupled])] = True
    return (a.diagonal() <= 0) | ~anchored[comp]




@dataclass
class Factorization:
    """A sparse SPD factorization with its singularity indicators.

    Attributes
    ----------
    lu : scipy.sparse.linalg.SuperLU or None
        None when SuperLU failed (an exactly singular pivot).
    min_pivot : float
        Smallest ``|U_kk| / A_kk`` (Schur-complement diagonal over the
        original diagonal); 0 when the factorization failed.
    lambda_min : float
        Smallest eigenvalue estimated by Lanczos on the inverse (0 on failure,
        or when one solve with the factors has a normwise backward error
        above :data:`BACKWARD_TOL`).
    norm1 : float
        ``||a||_1``, the scale the tolerances are relative to.
    pivots : numpy.ndarray or None
        ``|U_kk| / A_kk`` in elimination order (position ``k`` eliminates
        unknown ``argsort(lu.perm_c)[k]``).
    """

    lu: object
    min_pivot: float
    lambda_min: float
    norm1: float
    pivots: np.ndarray | None = None

    def suspect(self, rtol: float, scale: float | None = None) -> bool:
        """True when either indicator says ``a`` may be singular within ``rtol``.

        The eigenvalue test is relative to ``scale`` (default ``||a||_1``; a
        sub-matrix passes its parent's norm).
        """
        norm = self.norm1 if scale is None else scale
        return self.lu is None or self.min_pivot <= rtol or self.lambda_min <= rtol * norm


def factor_spd(a: sp.spmatrix) -> Factorization:
    """Factor a symmetric positive semidefinite matrix and test it for singularity.

    Pivots of an unpivoted LDL^T are Schur-complement diagonals: a tiny one
    relative to its diagonal entry flags a (near-)dependent unknown.  Lanczos
    on the inverse catches near-singularity the pivots can hide.

    Examples
    --------
    >>> f = factor_spd(sp.csc_matrix(np.array([[2.0, -1], [-1, 2]])))
    >>> round(f.lambda_min, 12), f.suspect(1e-10)
    (1.0, False)
    """
    a = a.tocsc()
    diag = a.diagonal()
    norm1 = matrix_norm1(a)
    try:
        lu = splu_spd(a)
    except RuntimeError:
        return Factorization(None, 0.0, 0.0, norm1)
    pivots = np.abs(lu.U.diagonal()) / np.abs(diag[np.argsort(lu.perm_c)])  # perm_c: original -> position
    return Factorization(lu, float(pivots.min()), lambda_min(a, lu, norm1), norm1, pivots)


def lambda_min(a: sp.csc_matrix, lu: spla.SuperLU, norm1: float | None = None) -> float:
    """Smallest eigenvalue of an SPD matrix from its factorization (Lanczos on the inverse).

    ``norm1`` is ``||a||_1`` when the caller has it.
    """
    n = a.shape[0]
    if n <= 2:
        return float(np.linalg.eigvalsh(a.toarray())[0])  # at most 2 x 2
    op = spla.LinearOperator((n, n), matvec=lu.solve, dtype=float)
    v0 = np.random.default_rng(0).standard_normal(n)  # fixed seed: reproducible verdicts
    # Lanczos trusts the factors; an unpivoted factorization of a matrix with a hidden
    # null direction can be far from it (growth), and Lanczos then reports a moderate
    # eigenvalue.  One solve checks the factors: x0 solves (A + E) x0 = v0 with
    # ||E|| = eta ||A|| (normwise backward error), so a large eta means "suspect", and
    # lambda_min(A) <= ||v0|| / ||x0|| + eta ||A|| bounds it from above.
    x0 = lu.solve(v0)
    if not np.isfinite(x0).all():
        return 0.0
    norm_a = matrix_norm1(a) if norm1 is None else norm1
    nx, nv = np.linalg.norm(x0), np.linalg.norm(v0)
    eta = np.linalg.norm(a @ x0 - v0) / (norm_a * nx + nv)
    if eta > BACKWARD_TOL:
        return 0.0
    bound = float(nv / max(nx, 1e-300) + eta * norm_a)
    try:
        mu = spla.eigsh(op, k=1, which="LA", tol=1e-4, return_eigenvectors=False,
                        v0=v0, maxiter=max(300, n))[0]
    except spla.ArpackNoConvergence as exc:
        mu = float(np.max(exc.eigenvalues)) if len(exc.eigenvalues) else np.inf
    return min(float(1.0 / mu), bound) if np.isfinite(mu) and mu > 0 else 0.0

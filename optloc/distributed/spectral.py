"""Spectral bounds of ``M_ff``: what the gradient laws need to choose and verify a step.

:func:`spectral_bounds` computes the extreme eigenvalues of a symmetric
positive definite matrix (every eigenvalue up to
:data:`~optloc.linalg.tolerances.DENSE_EIG_LIMIT`, Lanczos above);
:func:`checked_bounds` applies it to ``M_ff`` (``K_ff`` for scalar systems:
same spectrum, a third of the order) and refuses a numerically singular one.
These are centralized computations done before a law runs; the
neighbour-only estimate is :func:`optloc.distributed.accelerated.neighbour_spectral_bounds`.

Error bounds.  Every iterative method reports :func:`relative_error_bound`,
``||M_ff x + M_fa p_a|| / (lambda_lower * extent)``, an upper bound on
``||x - x*||_F / extent`` (``x*`` the exact minimizer, ``extent`` the anchors'
:func:`anchor_extent`): ``M_ff (x - x*) = M_ff x + M_fa p_a`` and
``||M_ff^{-1}||_2 = 1 / lambda_min <= 1 / lambda_lower``.  ``lambda_lower``
(:attr:`SpectralBounds.lam_lower`) is certified never to exceed
``lambda_min``: below :data:`~optloc.linalg.tolerances.DENSE_EIG_LIMIT`
unknowns the smallest computed eigenvalue minus its rounding error
``n eps ||A||_1`` (LAPACK's eigenvalues are exact for a matrix within
``O(n eps ||A||)``); above, a shifted factorization ``A - sigma I = L D L^T``
with every pivot positive proves ``lambda_min > sigma`` (Sylvester's law of
inertia), and ``sigma`` (a fraction of the Lanczos estimate, lowered until the
pivots are positive) minus the same rounding allowance is returned.  The
rounding of the residual itself (about ``eps ||M_ff|| ||x||``) is not added:
tolerances below ``eps cond(M_ff)`` are not attainable anyway.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .._utils.checks import matrix_norm1
from ..exceptions import NotLocalizableError
from ..linalg.factor import splu_spd
from ..linalg.tolerances import DENSE_EIG_LIMIT, RANK_RTOL
from ..solvers.closed_form import solve_closed_form
from ..system import AnchoredSystem

__all__ = ["SpectralBounds", "spectral_bounds", "checked_bounds", "certified_lower_bound", "anchor_extent",
           "relative_error_bound", "LANCZOS_MARGIN"]

#: Relative widening of Lanczos estimates so that the interval contains the spectrum.
LANCZOS_MARGIN = 1e-6


@dataclass(frozen=True)
class SpectralBounds:
    """Extreme eigenvalues of a symmetric positive definite matrix.

    Attributes
    ----------
    lam_min, lam_max : float
        Smallest and largest eigenvalue (widened by :data:`LANCZOS_MARGIN`
        when they come from Lanczos).
    norm_inf : float
        ``||A||_inf`` (largest absolute row sum).
    eigenvalues : numpy.ndarray or None
        All eigenvalues when the matrix is small enough to afford them.
    lam_lower : float or None
        A certified lower bound on the smallest eigenvalue (see the module
        docstring); None when the bounds were given by hand: ``lam_min`` is
        then taken at its word (:attr:`lower`).
    """

    lam_min: float
    lam_max: float
    norm_inf: float
    eigenvalues: np.ndarray | None = None
    lam_lower: float | None = None

    @property
    def lower(self) -> float:
        """The lower bound on ``lambda_min`` used by error bounds (``lam_lower``, else ``lam_min``)."""
        return self.lam_min if self.lam_lower is None else self.lam_lower

    @property
    def condition(self) -> float:
        """``lam_max / lam_min``."""
        return self.lam_max / self.lam_min if self.lam_min > 0 else np.inf

    def spectrum_points(self) -> np.ndarray:
        """The eigenvalues, or the interval end points when they are unknown."""
        if self.eigenvalues is not None:
            return self.eigenvalues
        return np.array([self.lam_min, self.lam_max])


def spectral_bounds(a: sp.spmatrix, *, dense_limit: int = DENSE_EIG_LIMIT) -> SpectralBounds:
    """Extreme eigenvalues of the SPD matrix ``a`` (all of them when small).

    Parameters
    ----------
    a : scipy.sparse matrix
        Symmetric positive definite.
    dense_limit : int
        Largest order decomposed densely; above it Lanczos on ``a`` and on
        ``a^{-1}`` (a sparse factorization, which fails on a singular ``a``).

    Returns
    -------
    SpectralBounds

    Raises
    ------
    RuntimeError
        The factorization of a singular ``a`` on the Lanczos path.

    Examples
    --------
    >>> b = spectral_bounds(sp.diags([1.0, 2.0, 4.0]))
    >>> float(b.lam_min), float(b.lam_max), b.condition, bool(b.lam_lower < 1.0)
    (1.0, 4.0, 4.0, True)
    """
    a = sp.csc_matrix(a)
    n = a.shape[0]
    norm_inf = float(abs(a).sum(axis=1).max()) if a.nnz else 0.0
    slack = n * np.finfo(float).eps * norm_inf  # ||A||_1 = ||A||_inf: symmetric
    if n <= dense_limit:
        w = la.eigvalsh(a.toarray())  # small by the branch condition
        return SpectralBounds(float(w[0]), float(w[-1]), norm_inf, w, max(float(w[0]) - slack, 0.0))
    v0 = np.random.default_rng(0).standard_normal(n)  # fixed: reproducible checks
    lam_max = float(spla.eigsh(a, k=1, which="LA", tol=1e-8, v0=v0, return_eigenvectors=False)[0])
    lu = spla.splu(a, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    inv = spla.LinearOperator((n, n), matvec=lu.solve, dtype=float)
    mu = float(spla.eigsh(inv, k=1, which="LA", tol=1e-8, v0=v0, return_eigenvectors=False)[0])
    lam_min = (1.0 - LANCZOS_MARGIN) / mu
    return SpectralBounds(lam_min, (1.0 + LANCZOS_MARGIN) * lam_max, norm_inf, None,
                          certified_lower_bound(a, lam_min))


def certified_lower_bound(a: sp.spmatrix, estimate: float) -> float:
    """A lower bound on ``lambda_min(a)`` proved by a shifted factorization; 0 if none is found.

    For ``sigma = f * estimate`` (``f`` = 0.99, 0.9, 0.5, 0.1, 0.01 in turn) the
    unpivoted ``L D L^T`` of ``a - sigma I`` is computed; when every pivot is
    positive and the row and column orders agree (a symmetric elimination),
    ``a - sigma I`` is positive definite up to the factorization's rounding,
    so ``lambda_min > sigma - n eps ||a||_1``.

    Examples
    --------
    >>> a = sp.diags([np.full(3, -1.0), np.full(4, 2.0), np.full(3, -1.0)], [-1, 0, 1])
    >>> lam = 2 - 2 * np.cos(np.pi / 5)              # exact smallest eigenvalue
    >>> bool(0.98 * lam < certified_lower_bound(a, lam) <= lam)
    True
    """
    a = sp.csc_matrix(a)
    n = a.shape[0]
    if n == 0 or not estimate > 0:
        return 0.0
    slack = n * np.finfo(float).eps * float(abs(a).sum(axis=0).max())
    eye = sp.identity(n, format="csc")
    for f in (0.99, 0.9, 0.5, 0.1, 0.01):
        sigma = f * float(estimate)
        try:
            lu = splu_spd((a - sigma * eye).tocsc())
        except RuntimeError:  # an exactly zero pivot
            continue
        if np.array_equal(lu.perm_r, lu.perm_c) and (lu.U.diagonal() > 0).all():
            return max(sigma - slack, 0.0)
    return 0.0


def anchor_extent(anchored: AnchoredSystem) -> float:
    """Diagonal of the anchors' bounding box: the length error bounds are relative to.

    1.0 when the anchors span no length (a single anchor): bounds are then
    absolute.

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> from optloc.system import ConstraintSystem
    >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    >>> anchor_extent(ConstraintSystem([b], 3).anchored([0, 2], [[0, 0, 0], [3, 4, 0]]))
    5.0
    """
    pa = anchored.require_positions("anchor_extent")
    ext = float(np.linalg.norm(np.ptp(pa, axis=0))) if len(pa) else 0.0
    return ext if ext > 0 else 1.0


def relative_error_bound(gradient_norm: float, lam_lower: float, extent: float) -> float:
    """``||M_ff x + M_fa p_a|| / (lambda_lower * extent)``: bounds ``||x - x*||_F / extent`` (module docstring).

    Examples
    --------
    >>> relative_error_bound(2.0, 0.5, 100.0)   # ||x - x*|| <= 4, 4 % of the extent
    0.04
    """
    if not lam_lower > 0:
        return float("inf")
    return float(gradient_norm) / (lam_lower * extent)


def checked_bounds(anchored: AnchoredSystem, *, bounds: SpectralBounds | None = None,
                   rank_tolerance: float = RANK_RTOL, check: bool = False) -> SpectralBounds:
    """Spectral bounds of ``M_ff``; a singular ``M_ff`` raises ``NotLocalizableError``.

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints, anchors and anchor positions (the positions are
        read only by ``check``).
    bounds : SpectralBounds, optional
        From an earlier call: returned as they are (nothing is computed).
    rank_tolerance : float
        ``M_ff`` is singular when ``lambda_min <= rank_tolerance * ||M_ff||_1``
        (:data:`~optloc.linalg.tolerances.RANK_RTOL`, as the closed form).
    check : bool
        When ``M_ff`` is singular, run the closed form's singularity test (a
        centralized factorization and null space) so that the error names
        the free nodes that cannot be located.  Without it the error says
        ``M_ff`` is singular and names only the free nodes in no constraint.

    Returns
    -------
    SpectralBounds

    Raises
    ------
    NotLocalizableError
        ``M_ff`` is numerically singular.

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> from optloc.exceptions import NotLocalizableError
    >>> from optloc.system import ConstraintSystem
    >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    >>> checked_bounds(ConstraintSystem([b], 3).anchored([0, 2])).lam_min
    4.0
    >>> try:                                            # node 3 is in no constraint
    ...     checked_bounds(ConstraintSystem([b], 4).anchored([0, 2]))
    ... except NotLocalizableError as exc:
    ...     for part in str(exc).split("; "):
    ...         print(part)
    M_ff is numerically singular (lambda_min 0 <= 1e-12 * ||M_ff||_1 = 4): some free nodes cannot be located
    free nodes 3 are in no constraint (check=True names every such node)
    """
    if bounds is not None:
        if not isinstance(bounds, SpectralBounds):
            raise TypeError(f"bounds: expected SpectralBounds, got {type(bounds).__name__}")
        return bounds
    part = anchored.partition
    a = part.K_ff if part.K_ff is not None else part.M_ff  # M_ff = K_ff (x) I_3: same spectrum, 1/3 the order
    scale = matrix_norm1(a)
    try:
        out = spectral_bounds(a)
    except RuntimeError:  # a singular factorization on the Lanczos path
        out = None
    if out is not None and out.lam_min > rank_tolerance * scale:
        return out
    if check:  # the reference singularity test: raises, naming the nodes
        solve_closed_form(anchored, rank_tolerance=rank_tolerance)
    why = ("its factorization for lambda_min failed" if out is None
           else f"lambda_min {out.lam_min:.3g} <= {rank_tolerance:g} * ||M_ff||_1 = {scale:.3g}")
    msg = f"M_ff is numerically singular ({why}): some free nodes cannot be located"
    if check:  # the closed form found M_ff regular: a borderline spectrum
        raise NotLocalizableError(msg + " (the closed form's test, on other estimates, finds it regular)")
    idle = _unconstrained(anchored, a)
    if idle:
        msg += f"; free nodes {', '.join(map(str, idle))} are in no constraint"
    raise NotLocalizableError(msg + " (check=True names every such node)")


def _unconstrained(anchored: AnchoredSystem, a: sp.spmatrix) -> list:
    """Labels of the free nodes with a coordinate no constraint touches (a zero diagonal entry)."""
    d = np.asarray(a.diagonal())
    zero = d == 0 if d.size == anchored.n_free else (d.reshape(-1, 3) == 0).any(axis=1)
    return [anchored.labels[i] for i in anchored.free[zero]]

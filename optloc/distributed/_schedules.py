"""The node-by-node gradient and convergence checks of sampling schedules.

The gradient laws of fang2020-mixed-measurements (46)-(49) and
chen2022-angle-tetrahedra (32)-(44) all move the free estimates along
``-(M_ff p_f + M_fa p_a)``.  Their error dynamics are products of factors
``I - k h_i M_ff`` (sampled and aperiodic laws) or of ``2 x 2`` block
companion matrices (partial communication), so convergence is decided by a
spectral radius over one period of the schedule.  This module computes those
radii exactly (from the :class:`~optloc.distributed.spectral.SpectralBounds`
of ``M_ff``), independently of the papers' sufficient conditions (Lemma 5,
Theorem 5, Theorem 6 of chen2022), which are checked separately and are not
sufficient (see ``tests/test_laws.py``).
"""

from __future__ import annotations

import warnings

import numpy as np
from numpy.typing import ArrayLike

from .._utils.checks import as_float_array, check_finite, positive
from ..exceptions import DivergenceWarning, IllConditionedWarning, InputError
from ..linalg.products import matmul_columns
from ..system import AnchoredSystem
from .spectral import SpectralBounds

__all__ = ["LocalGradient", "cycle_contraction", "pattern_from_instants", "lemma5_conditions", "check_step",
           "check_schedule", "refuse_divergent", "intervals_array", "initial_free", "STEP_WARN_FRACTION"]

#: A step ``h`` with ``h * lambda_max > 2 * STEP_WARN_FRACTION`` is legal but
#: converges slowly (the top mode contracts by less than 2 %): warn.
STEP_WARN_FRACTION = 0.99


class LocalGradient:
    """``M_ff p_f + M_fa p_a`` evaluated constraint by constraint.

    Each constraint ``c`` forms its residual ``r_c = sum_j W_cj p_j`` from the
    estimates of its members and each free member ``i`` adds ``W_ci^T r_c``
    (fang2020 (46)-(48), chen2022 (33)); stacked, that is
    ``R_f^T (R_f p_f + R_a p_a)``.  Scalar constraints use the ``m x n``
    weight matrix (three right-hand sides), block constraints the rows of
    ``G``.  Nothing ``n x n`` is formed.

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints, anchors and anchor positions.

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> from optloc.system import ConstraintSystem
    >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    >>> g = LocalGradient(ConstraintSystem([b], 3).anchored([0, 2], [[0, 0, 0], [2, 2, 2]]))
    >>> g(np.zeros((1, 3))).tolist()   # M_ff x + M_fa p_a = 4 x - 2 (p_0 + p_2)
    [[-4.0, -4.0, -4.0]]
    """

    def __init__(self, anchored: AnchoredSystem) -> None:
        system, free, anchors = anchored.system, anchored.free, anchored.anchors
        anchor_positions = anchored.require_positions("LocalGradient")
        c = system.C.tocsc()
        self.cf = c[:, free].tocsr()
        self.cf_t = self.cf.T.tocsr()
        self.c_anchor = c[:, anchors] @ anchor_positions  # constant part of the residuals
        g = system.G.tocsc()
        self.has_blocks = g.shape[0] > 0
        if self.has_blocks:
            fc = (3 * free[:, None] + np.arange(3)).ravel()
            ac = (3 * anchors[:, None] + np.arange(3)).ravel()
            self.gf = g[:, fc].tocsr()
            self.gf_t = self.gf.T.tocsr()
            self.g_anchor = g[:, ac] @ anchor_positions.reshape(-1)
        self.n_free = free.size

    def residuals(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residuals ``R p`` of the scalar ``(m_s, 3)`` and block ``(m_b,)`` rows at ``x``."""
        rs = matmul_columns(self.cf, x) + self.c_anchor
        rb = self.gf @ x.reshape(-1) + self.g_anchor if self.has_blocks else np.zeros(0)
        return rs, rb

    def adjoint(self, rs: np.ndarray, rb: np.ndarray) -> np.ndarray:
        """``R_f^T r``: each free node sums ``W_ci^T r_c`` over its constraints."""
        out = matmul_columns(self.cf_t, rs)
        if self.has_blocks:
            out = out + (self.gf_t @ rb).reshape(-1, 3)
        return out

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Gradient ``M_ff x + M_fa p_a`` at free estimates ``x`` of shape ``(n_f, 3)``."""
        return self.adjoint(*self.residuals(x))


def cycle_contraction(steps: np.ndarray, bounds: SpectralBounds) -> float:
    """Spectral radius of ``prod_i (I - steps[i] M)`` for the SPD ``M`` of ``bounds``.

    The factors share eigenvectors, so the radius is the largest
    ``g(lam) = prod_i |1 - steps[i] lam|`` over the spectrum.  When only the
    extreme eigenvalues are known the maximum is taken over the whole
    interval, which bounds the radius from above: ``log g`` is concave between
    consecutive roots ``1 / steps[i]`` (each term is), so its maximum on each
    root-free piece is at an end or at the single zero of its derivative,
    found by bisection.

    Examples
    --------
    >>> b = SpectralBounds(1.0, 4.0, 4.0)
    >>> round(cycle_contraction(np.array([0.4]), b), 6)   # max(|1-0.4|, |1-1.6|)
    0.6
    """
    steps = np.asarray(steps, float)
    if bounds.eigenvalues is not None:
        lam = bounds.eigenvalues
        return float(np.exp(np.max(np.sum(np.log(np.abs(1.0 - np.outer(lam, steps)) + 1e-300), axis=1))))
    lo, hi = bounds.lam_min, bounds.lam_max
    roots = np.sort(1.0 / steps[steps > 0])
    cuts = np.concatenate([[lo], roots[(roots > lo) & (roots < hi)], [hi]])
    cand = [lo, hi]

    def slope(x):
        return float(np.sum(-steps / (1.0 - steps * x)))

    for a, b in zip(cuts[:-1], cuts[1:]):
        eps = 1e-12 * max(b - a, 1e-300)
        x0, x1 = a + eps, b - eps
        if x1 <= x0 or slope(x0) <= 0 or slope(x1) >= 0:
            continue  # monotone piece: its maximum is at an end, already a candidate
        for _ in range(200):
            mid = 0.5 * (x0 + x1)
            if slope(mid) > 0:
                x0 = mid
            else:
                x1 = mid
        cand.append(0.5 * (x0 + x1))
    cand = np.array(cand)
    return float(np.max(np.prod(np.abs(1.0 - np.outer(cand, steps)), axis=1)))


def pattern_from_instants(offsets: ArrayLike, period: float) -> np.ndarray:
    """Intervals of the instants ``{i * period + o : o in offsets}``, one period long.

    chen2022 section VI samples at ``3 i T`` and ``(3 i + 2) T``: offsets
    ``(0, 2T)`` and period ``3T`` give the intervals ``(2T, T)``.

    Examples
    --------
    >>> pattern_from_instants([0.0, 0.2], 0.3).round(12).tolist()
    [0.2, 0.1]
    """
    off = np.sort(np.asarray(offsets, float))
    if off.size == 0 or period <= 0 or off[-1] - off[0] >= period:
        raise InputError(f"offsets must lie within one period of length {period}, got {off.tolist()}")
    return np.diff(np.concatenate([off, [off[0] + period]]))


def lemma5_conditions(bounds: SpectralBounds, intervals: np.ndarray, gain: float,
                      delta0: float | None) -> dict:
    """chen2022 Lemma 5 / Theorem 5: ``rho(I - k Delta_0 L) < 1`` and ``||k Delta~_k L||_inf <= 1``."""
    d0 = float(np.min(intervals)) if delta0 is None else positive(delta0, "delta0")
    rho0 = float(np.max(np.abs(1.0 - gain * d0 * bounds.spectrum_points())))
    ninf = float(gain * np.max(np.abs(intervals - d0)) * bounds.norm_inf)
    return {"delta0": d0, "rho_delta0": rho0, "norm_inf": ninf, "holds": bool(rho0 < 1 and ninf <= 1)}


def intervals_array(intervals: ArrayLike) -> np.ndarray:
    """Sampling intervals as a positive float vector."""
    d = as_float_array(intervals, "intervals").ravel()
    if d.size == 0 or not np.isfinite(d).all() or (d <= 0).any():
        raise InputError(f"intervals: expected positive sampling intervals, got {d.tolist()[:8]}")
    return d


def initial_free(initial: ArrayLike | None, n: int, free: np.ndarray) -> np.ndarray:
    """``(n_f, 3)`` initial free estimates from ``(n, 3)``, ``(n_f, 3)`` or None (zeros)."""
    nf = free.size
    x0 = np.zeros((nf, 3)) if initial is None else as_float_array(initial, "initial", (-1, 3))
    if x0.shape[0] == n and nf != n:
        x0 = x0[free]
    if x0.shape != (nf, 3):
        raise InputError(f"initial: expected shape ({n}, 3) or ({nf}, 3), got {x0.shape}")
    check_finite(x0, "initial")
    return np.array(x0, float)


def check_step(a: float, b: SpectralBounds, force: bool, what: str) -> None:
    """Refuse (or, forced, warn about) ``k h >= 2 / lambda_max``; warn just below it."""
    bound = 2.0 / b.lam_max
    if a >= bound:
        msg = (f"{what}: k h = {a:.6g} is at or above the stability bound 2 / lambda_max = {bound:.6g} "
               f"(lambda_max(M_ff) = {b.lam_max:.6g}); the iteration diverges")
        refuse_divergent(msg, force, stacklevel=3)
    elif a > STEP_WARN_FRACTION * bound and abs(1 - a * b.lam_max) > abs(1 - a * b.lam_min) * (1 + 1e-9):
        # past the optimal step the top mode sets the rate; near the bound it barely contracts
        warnings.warn(f"{what}: k h = {a:.6g} is within {100 * (1 - STEP_WARN_FRACTION):g} % of the bound "
                      f"2 / lambda_max = {bound:.6g}; the top mode barely contracts", IllConditionedWarning,
                      stacklevel=3)


def check_schedule(rho: float, paper_holds: bool, paper: str, force: bool) -> None:
    """Refuse (or, forced, warn about) a schedule whose period map has spectral radius ``>= 1``."""
    if rho < 1:
        return
    verdict = (f"although {paper}'s conditions hold (they are not sufficient)" if paper_holds
               else f"({paper}'s conditions do not hold either)")
    msg = (f"the sampling schedule diverges: the spectral radius of the error map over one period is "
           f"{rho:.6g} >= 1 {verdict}")
    refuse_divergent(msg, force, stacklevel=3)


def refuse_divergent(msg: str, force: bool, stacklevel: int) -> None:
    """Raise ``InputError`` for a divergent setting unless ``force``, else warn (``DivergenceWarning``).

    ``stacklevel`` is the caller's, as if it called ``warnings.warn`` itself.
    """
    if not force:
        raise InputError(msg + "; pass force=True to run it anyway")
    warnings.warn(msg, DivergenceWarning, stacklevel=stacklevel + 1)

"""The papers' perturbation bounds, evaluated as printed and as corrected.

fang2020-mixed-measurements, Section V (equations (51)-(59)), and
chen2022-angle-tetrahedra, Remark 3, bound how far the closed-form estimate
of noisy linear constraints moves from the truth.  Both write the noisy
information matrix as ``M_bar = M + Delta M`` (chen2022 calls it
``L_hat``) and the noisy estimate as ``p_hat_f* = -M_bar_ff^{-1} M_bar_fa p_a``
((52), (54); chen2022 (35)).  All norms are spectral (2-norms); ``M_ff`` is
symmetric positive definite.

What the papers print, and whether it holds (checked in
``tests/test_paper_bounds.py`` on seeded random perturbations):

* **fang2020 Lemma 3 / (53)** -- ``||Delta M_ff|| < lambda_min(M_ff)``
  implies ``M_bar_ff`` nonsingular.  *Holds* (Weyl:
  ``lambda_min(M_bar_ff) >= lambda_min(M_ff) - ||Delta M_ff||``), and
  ``M_bar_ff`` is then positive definite because it is ``R_bar^T R_bar``
  restricted to the free coordinates.  :func:`lemma3_condition`.
* **fang2020 (58)** -- *fails*.  The printed denominator
  ``||I + M_ff^{-1} Delta M_ff|| ||M_ff||`` replaces
  ``||(M_ff (I + M_ff^{-1} Delta M_ff))^{-1}||`` by
  ``1 / (||I + M_ff^{-1} Delta M_ff|| ||M_ff||)``, but
  ``||A^{-1}|| >= 1 / ||A||`` goes the other way; to first order in the
  noise the printed bound is ``kappa(M_ff) = lambda_max / lambda_min``
  times too small (``||M_ff|| = lambda_max`` appears where
  ``lambda_min`` belongs).  The error identity (57) and the triangle and
  stacking inequalities of (58) are right.
* **fang2020 (59)** -- its minimization over ``p_o`` is indeed a weighted
  Fermat-Weber problem (anchors weighted ``||Delta M_fa||``, free nodes
  ``||Delta M_ff||``), solved here by Weiszfeld's iteration
  (:func:`fermat_weber`, the Vardi-Zhang step at data points) and
  cross-checked against CVXPY (:func:`fermat_weber_cvxpy`); but as (58) is
  wrong, so is ``u``: it *fails* on the same perturbations.
* **Corrected (58')/(59')** -- from (55)-(56),
  ``M_bar_ff e = -(Delta M_fa q_a + Delta M_ff q_f)`` with
  ``e = p_hat_f* - p_f``, ``q = p - 1 (x) p_o``, so under (53)::

      ||e|| <= ||Delta M_fa q_a + Delta M_ff q_f|| / D                                   (C0)
            <= (||Delta M_fa|| ||q_a|| + ||Delta M_ff|| ||q_f||) / D                     (58', first line)
            <= (||Delta M_fa|| sum_a ||p_i - p_o|| + ||Delta M_ff|| sum_f ||p_i - p_o||) / D   (58', second line)

  with ``D = lambda_min(M_ff) - ||Delta M_ff||`` in place of the printed
  ``||I + M_ff^{-1} Delta M_ff|| ||M_ff||``, and (59') minimizes the last line over ``p_o`` (the same Fermat-Weber
  problem, the denominator does not depend on ``p_o``).  Replacing the
  denominator by ``lambda_min(M_bar_ff)`` gives the a-posteriori form,
  valid whenever ``M_bar_ff`` is nonsingular, with or without (53).
  (C0) does not depend on ``p_o`` (the noisy constraints are translation
  invariant too), so it is the tightest of the chain, and it is sharp: the
  perturbation of :func:`soft_mode_perturbation` attains it to first order
  (there the printed (59) is 3x and the printed (58) first line 10x below
  the error, on a distance network with ``kappa(M_ff) = 388``).  The
  corrected bounds add the round-off residual ``||M_ff p_f + M_fa p_a||``
  of the noise-free constraints to their numerators.
* **chen2022 Remark 3** -- "if ``||L_ff - L_hat_ff|| <= lambda_min(L_ff)``
  then ``L_hat_ff`` is nonsingular": *fails at equality*
  (``L_hat_ff = L_ff - lambda_min v v^T``, ``v`` the eigenvector of
  ``lambda_min``, is symmetric positive semidefinite, at distance exactly
  ``lambda_min`` and singular: :func:`remark3_boundary_counterexample`);
  the cited results need the strict inequality.  With it, the "bounded"
  distance is (C0) above.  The Remark's closing sentence, that a larger
  gain ``k_c`` in (34) may enlarge the error under noise, is wrong for the
  limit: ``-(k_c L_hat_ff)^{-1} k_c L_hat_fa p_a`` does not depend on
  ``k_c`` (:func:`exact_flow`); ``k_c`` only scales time.

Everything here is dense (eigenvalues and spectral norms of ``M_ff``): it
is meant for checking the papers on networks of up to a few hundred nodes.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from ..constraints.base import ConstraintBatch
from ..data_types import ArrayLike, Seed
from ..exceptions import InputError
from ..linalg.tolerances import DENSE_EIG_LIMIT
from ..measurements import Measurements, MeasurementTable, simulate
from ..network import Network
from ..system import AnchoredSystem, ConstraintSystem

__all__ = ["FermatWeberResult", "fermat_weber", "fermat_weber_cvxpy", "PerturbationTerms", "perturbation_terms",
           "lemma3_condition", "remark3_condition", "remark3_boundary_counterexample", "perturb_constraints",
           "exact_flow", "paper_measurements", "soft_mode_perturbation"]


# ---------------------------------------------------------------- Fermat-Weber
@dataclass(frozen=True)
class FermatWeberResult:
    """Minimizer of ``sum_i w_i ||p_i - x||``.

    Attributes
    ----------
    x : numpy.ndarray
        ``(..., d)`` minimizers.
    value : numpy.ndarray
        ``(...)`` optimal values.
    iterations : int
        Weiszfeld iterations run (0 for CVXPY).
    converged : bool
        Every problem of the batch met the tolerance.
    """

    x: np.ndarray
    value: np.ndarray
    iterations: int
    converged: bool


def _fw_value(points: np.ndarray, weights: np.ndarray, x: np.ndarray) -> np.ndarray:
    return (weights * np.linalg.norm(points - x[..., None, :], axis=-1)).sum(-1)


def fermat_weber(points: ArrayLike, weights: ArrayLike | None = None, *, tol: float = 1e-10,
                 max_iter: int = 10_000) -> FermatWeberResult:
    """Weighted Fermat-Weber point by Weiszfeld's iteration, vectorized over a batch.

    Minimizes ``f(x) = sum_i w_i ||p_i - x||`` (fang2020 (59)).  Starts at the
    weighted centroid; at a data point ``p_k`` the iteration takes the
    Vardi-Zhang step (it stops there when ``||sum_{i != k} w_i u_i|| <= w_k``,
    ``u_i`` the unit vectors to the other points, which is the optimality
    condition at ``p_k``), so it never divides by zero and converges for
    points not all on one line.

    Parameters
    ----------
    points : array_like, shape (..., m, d)
        Points; leading dimensions are independent problems.
    weights : array_like, shape (..., m), optional
        Nonnegative weights (default 1).
    tol : float
        Stop when every iterate moves less than ``tol`` times the spread
        of its points.
    max_iter : int
        Iteration cap.

    Returns
    -------
    FermatWeberResult

    Raises
    ------
    InputError
        Negative weights, a weight vector of the wrong shape, or no points.

    Examples
    --------
    >>> r = fermat_weber([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    >>> bool(abs(r.x[0] - r.x[1]) < 1e-8), round(float(r.value), 6)  # the Torricelli point
    (True, 1.931852)
    >>> fermat_weber([[0.0, 0], [1, 0], [0, 1]], [5, 1, 1]).x.round(12).tolist()  # dominant weight wins
    [0.0, 0.0]
    """
    p = np.asarray(points, dtype=float)
    if p.ndim < 2 or p.shape[-2] == 0:
        raise InputError(f"points: expected shape (..., m, d) with m >= 1, got {p.shape}")
    w = np.ones(p.shape[:-1]) if weights is None else np.broadcast_to(np.asarray(weights, float), p.shape[:-1])
    if w.shape != p.shape[:-1] or (w < 0).any():
        raise InputError(f"weights: expected nonnegative values of shape {p.shape[:-1]}")
    wsum = w.sum(-1)
    x = (w[..., None] * p).sum(-2) / np.where(wsum > 0, wsum, 1.0)[..., None]
    spread = np.linalg.norm(p - p.mean(-2, keepdims=True), axis=-1).max(-1)
    scale = np.where(spread > 0, spread, 1.0)
    coincide = 1e-12 * scale
    it, done = 0, np.zeros(x.shape[:-1], bool)
    while it < max_iter:
        it += 1
        diff = p - x[..., None, :]
        dist = np.linalg.norm(diff, axis=-1)
        at = dist <= coincide[..., None]
        inv = np.where(at, 0.0, w / np.where(at, 1.0, dist))
        eta = np.where(at, w, 0.0).sum(-1)                      # weight sitting on x
        denom = inv.sum(-1)
        tx = (inv[..., None] * p).sum(-2) / np.where(denom > 0, denom, 1.0)[..., None]
        r = np.linalg.norm((inv[..., None] * diff).sum(-2), axis=-1)  # ||sum_{i: p_i != x} w_i u_i||
        step = np.where(r > 0, np.minimum(1.0, eta / np.where(r > 0, r, 1.0)), 1.0)
        new = (1.0 - step)[..., None] * tx + step[..., None] * x
        new = np.where((denom > 0)[..., None], new, x)
        move = np.linalg.norm(new - x, axis=-1)
        x = np.where(done[..., None], x, new)
        done |= move <= tol * scale
        if done.all():
            break
    # Weiszfeld creeps towards an optimal data point only linearly: snap to the nearest point if it is optimal
    k = np.linalg.norm(p - x[..., None, :], axis=-1).argmin(-1)
    pk = np.take_along_axis(p, k[..., None, None], axis=-2)             # (..., 1, d)
    diff = p - pk
    dist = np.linalg.norm(diff, axis=-1)
    at = dist <= coincide[..., None]
    unit = np.where(at[..., None], 0.0, diff / np.where(at, 1.0, dist)[..., None])
    pull = np.linalg.norm((w[..., None] * unit).sum(-2), axis=-1)
    snap = pull <= np.where(at, w, 0.0).sum(-1)  # the optimality condition at p_k
    x = np.where(snap[..., None], pk[..., 0, :], x)
    done |= snap
    return FermatWeberResult(x, _fw_value(p, w, x), it, bool(done.all()))


def fermat_weber_cvxpy(points: ArrayLike, weights: ArrayLike | None = None) -> FermatWeberResult:
    """The same Fermat-Weber problem as a second-order cone program in CVXPY.

    For cross-checking :func:`fermat_weber`; imports ``cvxpy`` when called
    (``import optloc`` does not).

    Parameters
    ----------
    points : array_like, shape (m, d)
    weights : array_like, shape (m,), optional

    Returns
    -------
    FermatWeberResult
        ``iterations`` is 0; ``converged`` is whether the solver reports
        optimal.  Clarabel runs with gap and feasibility tolerances
        ``1e-10`` (its defaults leave ``x`` about ``1e-5`` of the spread off).

    Examples
    --------
    >>> r = fermat_weber_cvxpy([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    >>> round(float(r.value), 5)
    1.93185
    """
    import cvxpy as cp

    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[0] == 0:
        raise InputError(f"points: expected shape (m, d), got {p.shape}")
    w = np.ones(p.shape[0]) if weights is None else np.asarray(weights, dtype=float)
    x = cp.Variable(p.shape[1])
    t = cp.Variable(p.shape[0])
    cons = [cp.SOC(t[i], p[i] - x) for i in range(p.shape[0])]
    prob = cp.Problem(cp.Minimize(w @ t), cons)
    if "CLARABEL" in cp.installed_solvers():
        prob.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    else:  # pragma: no cover - CVXPY ships Clarabel
        prob.solve()
    xv = np.asarray(x.value, dtype=float)
    return FermatWeberResult(xv, _fw_value(p, w, xv), 0, prob.status == cp.OPTIMAL)


# ---------------------------------------------------------------- perturbation terms
@dataclass(frozen=True)
class PerturbationTerms:
    """The quantities of fang2020 (51)-(59) and chen2022 Remark 3 for one perturbation.

    Build with :func:`perturbation_terms`.  Positions are ``(count, 3)``
    arrays; matrices are dense.

    Attributes
    ----------
    p_f, p_a : numpy.ndarray
        True free and anchor positions.
    estimate_f : numpy.ndarray
        ``p_hat_f* = -M_bar_ff^{-1} M_bar_fa p_a`` (fang2020 (54)), by
        :func:`~optloc.solvers.solve_closed_form` on the noisy system.
    dM_ff, dM_fa : numpy.ndarray
        ``Delta M_ff``, ``Delta M_fa`` (51).
    lam_min, lam_max : float
        Extreme eigenvalues of ``M_ff`` (``lam_max = ||M_ff||``).
    lam_min_noisy : float
        Smallest eigenvalue of ``M_bar_ff``.
    norm_dM_ff, norm_dM_fa : float
        Spectral norms of ``Delta M_ff`` and ``Delta M_fa``.
    norm_I_plus : float
        ``||I + M_ff^{-1} Delta M_ff||``.
    residual : numpy.ndarray
        ``M_ff p_f + M_fa p_a`` (stacked): zero in exact arithmetic (55),
        round-off in practice.  The corrected bounds include it
        (``e = -M_bar_ff^{-1} (Delta M_fa p_a + Delta M_ff p_f + residual)``),
        so they hold to the last digit even when the noise is as small as
        the round-off of the noise-free constraints.
    """

    p_f: np.ndarray
    p_a: np.ndarray
    estimate_f: np.ndarray
    dM_ff: np.ndarray
    dM_fa: np.ndarray
    lam_min: float
    lam_max: float
    lam_min_noisy: float
    norm_dM_ff: float
    norm_dM_fa: float
    norm_I_plus: float
    residual: np.ndarray

    # ---- the facts
    @property
    def error(self) -> float:
        """``||p_hat_f* - p_f||`` (stacked 2-norm), the left side of (57)-(58)."""
        return float(np.linalg.norm(self.estimate_f - self.p_f))

    @property
    def lemma3_condition(self) -> bool:
        """fang2020 (53): ``||Delta M_ff|| < lambda_min(M_ff)``."""
        return self.norm_dM_ff < self.lam_min

    def _numerators(self, p_o: ArrayLike) -> tuple[float, float]:
        o = np.asarray(p_o, dtype=float).reshape(3)
        qa, qf = self.p_a - o, self.p_f - o
        line1 = self.norm_dM_fa * np.linalg.norm(qa) + self.norm_dM_ff * np.linalg.norm(qf)
        line2 = (self.norm_dM_fa * np.linalg.norm(qa, axis=1).sum()
                 + self.norm_dM_ff * np.linalg.norm(qf, axis=1).sum())
        return float(line1), float(line2)

    def _line(self, p_o: ArrayLike, line: int) -> float:
        if line not in (1, 2):
            raise InputError(f"line: expected 1 or 2 (the two inequalities of (58)), got {line!r}")
        return self._numerators(p_o)[line - 1]

    def _fermat_weber(self) -> FermatWeberResult:
        pts = np.concatenate([self.p_a, self.p_f])
        w = np.concatenate([np.full(len(self.p_a), self.norm_dM_fa), np.full(len(self.p_f), self.norm_dM_ff)])
        return fermat_weber(pts, w)

    @property
    def _residual_norm(self) -> float:
        return float(np.linalg.norm(self.residual))

    # ---- as printed
    @property
    def printed_denominator(self) -> float:
        """``||I + M_ff^{-1} Delta M_ff|| ||M_ff||``, the denominator of (58)-(59) as printed."""
        return self.norm_I_plus * self.lam_max

    def printed_58(self, p_o: ArrayLike, line: int = 2) -> float:
        """fang2020 (58) as printed, first (``line=1``) or second (``line=2``) inequality.

        Parameters
        ----------
        p_o : array_like, shape (3,)
            The free origin of (55)-(58).
        line : {1, 2}
            ``1``: ``||Delta M_fa|| ||p_a - 1 (x) p_o|| + ...``; ``2``: the
            sums of per-node distances.

        Returns
        -------
        float

        Examples
        --------
        >>> t = _demo_terms()
        >>> t.printed_58(t.p_f.mean(0)) >= t.printed_58(t.p_f.mean(0), line=1)
        True
        """
        return self._line(p_o, line) / self.printed_denominator

    def printed_59(self) -> tuple[float, np.ndarray]:
        """fang2020 (59) as printed: ``u`` and its minimizing ``p_o`` (Weiszfeld).

        Returns
        -------
        u : float
        p_o : numpy.ndarray, shape (3,)

        Examples
        --------
        >>> t = _demo_terms()
        >>> u, p_o = t.printed_59()
        >>> bool(u <= t.printed_58(t.p_a[0]))
        True
        """
        r = self._fermat_weber()
        return float(r.value) / self.printed_denominator, r.x

    # ---- corrected
    @property
    def corrected_denominator(self) -> float:
        """``lambda_min(M_ff) - ||Delta M_ff||`` (positive under (53))."""
        return self.lam_min - self.norm_dM_ff

    def _check(self) -> None:
        if not self.lemma3_condition:
            raise InputError(f"the corrected a-priori bounds need (53): ||Delta M_ff|| = {self.norm_dM_ff:.3g} "
                             f">= lambda_min(M_ff) = {self.lam_min:.3g}; use a_posteriori_58")

    def corrected_c0(self) -> float:
        """(C0): ``||Delta M_fa p_a + Delta M_ff p_f|| / (lambda_min(M_ff) - ||Delta M_ff||)``.

        The tightest corrected a-priori bound; it does not depend on ``p_o``
        (the chen2022 Remark 3 "bounded distance" made explicit).

        Returns
        -------
        float

        Raises
        ------
        InputError
            (53) does not hold.

        Examples
        --------
        >>> t = _demo_terms()
        >>> t.error <= t.corrected_c0() <= t.corrected_59()[0]
        True
        """
        self._check()
        v = self.dM_fa @ self.p_a.reshape(-1) + self.dM_ff @ self.p_f.reshape(-1) + self.residual
        return float(np.linalg.norm(v)) / self.corrected_denominator

    def corrected_58(self, p_o: ArrayLike, line: int = 2) -> float:
        """Corrected (58'): the printed numerators over ``lambda_min(M_ff) - ||Delta M_ff||``.

        Parameters
        ----------
        p_o : array_like, shape (3,)
        line : {1, 2}

        Returns
        -------
        float

        Raises
        ------
        InputError
            (53) does not hold.

        Examples
        --------
        >>> t = _demo_terms()
        >>> t.error <= t.corrected_58(t.p_f.mean(0), line=1) <= t.corrected_58(t.p_f.mean(0))
        True
        """
        self._check()
        return (self._line(p_o, line) + self._residual_norm) / self.corrected_denominator

    def corrected_59(self) -> tuple[float, np.ndarray]:
        """Corrected (59'): the minimum over ``p_o`` of (58') second line, and the minimizer.

        Returns
        -------
        u : float
        p_o : numpy.ndarray, shape (3,)

        Raises
        ------
        InputError
            (53) does not hold.

        Examples
        --------
        >>> t = _demo_terms()
        >>> u, _ = t.corrected_59()
        >>> t.error <= u
        True
        """
        self._check()
        r = self._fermat_weber()
        return (float(r.value) + self._residual_norm) / self.corrected_denominator, r.x

    def a_posteriori_58(self, p_o: ArrayLike, line: int = 2) -> float:
        """(58) with the denominator ``lambda_min(M_bar_ff)``: valid whenever ``M_bar_ff`` is nonsingular.

        Parameters
        ----------
        p_o : array_like, shape (3,)
        line : {1, 2}

        Returns
        -------
        float
            ``inf`` when ``M_bar_ff`` is singular.

        Examples
        --------
        >>> t = _demo_terms()
        >>> t.error <= t.a_posteriori_58(t.p_a[0]) <= t.corrected_58(t.p_a[0])
        True
        """
        num = self._line(p_o, line) + self._residual_norm
        return num / self.lam_min_noisy if self.lam_min_noisy > 0 else float("inf")


def _dense_partition(anchored: AnchoredSystem) -> tuple[np.ndarray, np.ndarray]:
    """``M_ff``, ``M_fa`` dense: the printed bounds need exact spectral norms (paper-sized systems only)."""
    part = anchored.partition
    _small(part.M_ff.shape[0], "perturbation_terms")
    return part.M_ff.toarray(), part.M_fa.toarray()


def _small(unknowns: int, where: str) -> None:
    """Refuse an n-sized dense eigenproblem above :data:`~optloc.linalg.tolerances.DENSE_EIG_LIMIT` unknowns."""
    if unknowns > DENSE_EIG_LIMIT:
        raise InputError(f"{where}: the papers' bounds are evaluated densely (exact spectral norms); "
                         f"{unknowns} free unknowns exceed the limit {DENSE_EIG_LIMIT}")


def perturbation_terms(exact: AnchoredSystem, noisy: AnchoredSystem, positions: ArrayLike) -> PerturbationTerms:
    """Evaluate the quantities of fang2020 (51)-(59) for a noise-free and a noisy system.

    Parameters
    ----------
    exact : AnchoredSystem
        Constraints of the noise-free measurements
        (``system.anchored(anchors)``): ``M``.
    noisy : AnchoredSystem
        Constraints of the noisy measurements (the same nodes, the same
        anchors): ``M_bar``.  Its free positions are estimated by
        :func:`~optloc.solvers.solve_closed_form` from the anchor rows of
        ``positions``.
    positions : array_like, shape (n, 3)
        True positions of every node (``M p = 0``).

    Returns
    -------
    PerturbationTerms

    Raises
    ------
    InputError
        Different node counts or anchors, positions of the wrong shape, or a
        singular ``M_ff``.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> from optloc.io import Problem
    >>> from optloc.pipeline import build_system
    >>> net = random_network(10, degree=8, sensors="relative_position", seed=1)
    >>> exact, noisy = paper_measurements(net, {"relative_position": 0.01}, seed=2)
    >>> ex = build_system(Problem(net, measurements=exact)).anchored
    >>> no = build_system(Problem(net, measurements=noisy)).anchored
    >>> t = perturbation_terms(ex, no, net.positions)
    >>> t.lemma3_condition, t.error <= t.corrected_59()[0]
    (True, True)
    """
    from ..solvers.closed_form import solve_closed_form

    if exact.n != noisy.n or not np.array_equal(exact.mask, noisy.mask):
        raise InputError("exact and noisy: expected the same nodes and anchors")
    pos = np.asarray(positions, dtype=float)
    if pos.shape != (exact.n, 3):
        raise InputError(f"positions: expected shape ({exact.n}, 3), got {pos.shape}")
    M_ff, M_fa = _dense_partition(exact)
    N_ff, N_fa = _dense_partition(noisy)
    ev = np.linalg.eigvalsh(M_ff)
    if ev[0] <= 1e-12 * max(ev[-1], 1e-300):
        raise InputError(f"exact: M_ff is singular (lambda_min = {ev[0]:.3g}); the papers assume (G, p) rigid")
    dff, dfa = N_ff - M_ff, N_fa - M_fa
    est = solve_closed_form(noisy.with_positions(pos)).positions[exact.free]  # reads the anchor rows
    ev_n = np.linalg.eigvalsh(N_ff)
    i_plus = np.eye(len(M_ff)) + sla.solve(M_ff, dff, assume_a="pos")
    return PerturbationTerms(
        p_f=pos[exact.free].copy(), p_a=pos[exact.mask].copy(), estimate_f=est, dM_ff=dff, dM_fa=dfa,
        lam_min=float(ev[0]), lam_max=float(ev[-1]), lam_min_noisy=float(ev_n[0]),
        norm_dM_ff=float(np.linalg.norm(dff, 2)), norm_dM_fa=float(np.linalg.norm(dfa, 2)) if dfa.size else 0.0,
        norm_I_plus=float(np.linalg.norm(i_plus, 2)),
        residual=M_ff @ pos[exact.free].reshape(-1) + M_fa @ pos[exact.mask].reshape(-1))


# ---------------------------------------------------------------- conditions
def lemma3_condition(M_ff: ArrayLike, M_bar_ff: ArrayLike) -> bool:
    """fang2020 Lemma 3, condition (53): ``||M_bar_ff - M_ff|| < lambda_min(M_ff)``.

    When it holds, ``M_bar_ff`` is nonsingular (the Lemma's claim, true).

    Parameters
    ----------
    M_ff, M_bar_ff : array_like, shape (k, k)
        Symmetric; ``M_ff`` positive definite.

    Returns
    -------
    bool

    Examples
    --------
    >>> lemma3_condition(np.eye(2), np.diag([1.0, 0.5])), lemma3_condition(np.eye(2), np.diag([1.0, 0.0]))
    (True, False)
    """
    a, b = np.asarray(M_ff, float), np.asarray(M_bar_ff, float)
    return bool(np.linalg.norm(b - a, 2) < np.linalg.eigvalsh(a)[0])


def remark3_condition(L_ff: ArrayLike, L_hat_ff: ArrayLike) -> bool:
    """chen2022 Remark 3 as printed: ``||L_ff - L_hat_ff|| <= lambda_min(L_ff)`` (non-strict).

    The Remark claims this makes ``L_hat_ff`` nonsingular; at equality it
    does not (:func:`remark3_boundary_counterexample`).  Floating-point
    equality is judged with a relative slack of ``1e-12``.

    Parameters
    ----------
    L_ff, L_hat_ff : array_like, shape (k, k)

    Returns
    -------
    bool

    Examples
    --------
    >>> remark3_condition(np.eye(2), np.diag([1.0, 0.0]))  # equality: the printed condition holds
    True
    """
    a, b = np.asarray(L_ff, float), np.asarray(L_hat_ff, float)
    lam = np.linalg.eigvalsh(a)[0]
    return bool(np.linalg.norm(a - b, 2) <= lam * (1 + 1e-12))


def remark3_boundary_counterexample(L_ff: ArrayLike) -> np.ndarray:
    """A perturbed ``L_hat_ff`` meeting chen2022 Remark 3's condition with equality, and singular.

    ``L_hat_ff = L_ff - lambda_min v v^T`` (``v`` the unit eigenvector of
    ``lambda_min(L_ff)``): symmetric positive semidefinite like every
    ``R_hat^T R_hat``, ``||L_ff - L_hat_ff|| = lambda_min(L_ff)`` exactly, and
    ``L_hat_ff v = 0``.

    Parameters
    ----------
    L_ff : array_like, shape (k, k)
        Symmetric positive definite.

    Returns
    -------
    numpy.ndarray, shape (k, k)

    Examples
    --------
    >>> L = np.array([[2.0, 1.0], [1.0, 2.0]])
    >>> Lh = remark3_boundary_counterexample(L)
    >>> remark3_condition(L, Lh), round(float(np.linalg.eigvalsh(Lh)[0]), 12)
    (True, 0.0)
    """
    a = np.asarray(L_ff, float)
    lam, vec = np.linalg.eigh(a)
    v = vec[:, 0]
    out = a - lam[0] * np.outer(v, v)
    return (out + out.T) / 2


# ---------------------------------------------------------------- perturbations and the flow
def perturb_constraints(system: ConstraintSystem, scale: float, seed: Seed = None) -> ConstraintSystem:
    """A copy of ``system`` whose constraint coefficients carry relative Gaussian noise.

    Each constraint's coefficients (scalar weights or blocks) get
    ``N(0, (scale * rms)^2)`` noise, ``rms`` the constraint's own RMS
    coefficient, minus its mean over the constraint's nodes, so the noisy
    constraints still annihilate translations (as constraints built from
    noisy measurements do: (55)-(56) need it).

    Parameters
    ----------
    system : ConstraintSystem
    scale : float
        Relative noise level.
    seed : None, int or numpy.random.Generator

    Returns
    -------
    ConstraintSystem

    Examples
    --------
    >>> s = ConstraintSystem([ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])], 3)
    >>> w = perturb_constraints(s, 0.1, seed=0).batches[0].weights
    >>> bool(abs(w.sum()) < 1e-12), bool(np.abs(w - [1, -2, 1]).max() > 0)
    (True, True)
    """
    rng = np.random.default_rng(seed)
    out = []
    for b in system.batches:
        coef = b.weights if b.is_scalar else b.blocks
        axes = tuple(range(1, coef.ndim))
        rms = np.sqrt((coef**2).mean(axis=axes, keepdims=True))
        noise = rng.standard_normal(coef.shape) * scale * rms
        noise -= noise.mean(axis=1, keepdims=True)
        new = coef + noise
        out.append(ConstraintBatch(b.nodes, weights=new, source=b.source, check=False) if b.is_scalar
                   else ConstraintBatch(b.nodes, blocks=new, source=b.source, check=False))
    return ConstraintSystem(out, system.n, labels=system.labels, dedupe=False)


def soft_mode_perturbation(exact: AnchoredSystem, positions: ArrayLike, size: float) -> ConstraintSystem:
    """Coefficient perturbation whose first-order error lies along the softest mode of ``M_ff``.

    With ``R_bar = R + size E`` and ``R p = 0``, to first order
    ``Delta M p = R^T E p``, so ``e ~ -size M_ff^{-1} R_f^T (E p)``.  Each
    constraint's coefficient change ``delta_c`` is the least-norm (for
    fewer than 4 nodes, least-squares) solution of
    ``sum_j delta_cj p_j = (R_f v)_c`` and ``sum_j delta_cj = 0`` (translation
    invariance kept), ``v`` the unit eigenvector of ``lambda_min(M_ff)``;
    then ``[Delta M p]_f ~ size lambda_min v`` and ``e ~ -size v``: the
    corrected (C0) is attained to first order (it is sharp), while the
    printed (58)-(59) are exceeded by large factors.

    Parameters
    ----------
    exact : AnchoredSystem
        A scalar system (every constraint ``w_j I_3``) of at least 4 nodes per
        constraint in general position.
    positions : array_like, shape (n, 3)
        True positions.
    size : float
        Scale of the perturbation.

    Returns
    -------
    ConstraintSystem

    Raises
    ------
    InputError
        A block (non-scalar) system.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> from optloc.constraints.displacement import displacement_constraints
    >>> net = random_network(10, degree=8, sensors="distance", seed=3)
    >>> ex = ConstraintSystem(displacement_constraints(paper_measurements(net, {})[0]).batches, net.n)
    >>> ex = ex.anchored(net.anchors)
    >>> t = perturbation_terms(ex, soft_mode_perturbation(ex, net.positions, 1e-6).anchored(net.anchors),
    ...                        net.positions)
    >>> bool(abs(t.error / t.corrected_c0() - 1) < 1e-3)  # (C0) is attained to first order
    True
    """
    if not exact.system.is_scalar:
        raise InputError("soft_mode_perturbation: expected a scalar system (constraints w_j I_3)")
    pos = np.asarray(positions, dtype=float)
    _small(exact.partition.M_ff.shape[0], "soft_mode_perturbation")
    _, vec = np.linalg.eigh(exact.partition.M_ff.toarray())  # at most DENSE_EIG_LIMIT square
    v = np.zeros((exact.n, 3))
    v[exact.free] = vec[:, 0].reshape(-1, 3)
    out = []
    for b in exact.system.batches:
        y = np.einsum("ck,ckd->cd", b.weights, v[b.nodes])                           # (R_f v)_c
        A = np.concatenate([pos[b.nodes].transpose(0, 2, 1), np.ones((b.m, 1, b.k))], axis=1)  # (m, 4, k)
        rhs = np.concatenate([y, np.zeros((b.m, 1))], axis=1)[..., None]               # (m, 4, 1)
        delta = (np.linalg.pinv(A) @ rhs)[..., 0]
        out.append(ConstraintBatch(b.nodes, weights=b.weights + size * delta, source=b.source, check=False))
    return ConstraintSystem(out, exact.n, labels=exact.labels, dedupe=False)


def exact_flow(L_ff: ArrayLike, L_fa: ArrayLike, p_a: ArrayLike, start: ArrayLike, times: ArrayLike,
                  k_c: float = 1.0) -> np.ndarray:
    """Exact solution of chen2022 (34)/(35): ``d p_f/dt = -k_c (L_ff p_f + L_fa p_a)``.

    ``p_f(t) = p* + expm(-k_c L_ff t) (p_f(0) - p*)`` with
    ``p* = -L_ff^{-1} L_fa p_a``, the limit, which ``k_c`` does not change.

    Parameters
    ----------
    L_ff : array_like, shape (k, k)
    L_fa : array_like, shape (k, j)
    p_a : array_like, shape (j,)
        Stacked anchor coordinates.
    start : array_like, shape (k,)
    times : array_like, shape (T,)
    k_c : float
        Gain of (34).

    Returns
    -------
    numpy.ndarray, shape (T, k)

    Examples
    --------
    >>> L, La = np.array([[2.0]]), np.array([[-2.0]])
    >>> exact_flow(L, La, [1.0], [0.0], [0.0, 50.0], k_c=3.0).round(9).tolist()
    [[0.0], [1.0]]
    """
    a = np.asarray(L_ff, float)
    star = -np.linalg.solve(a, np.asarray(L_fa, float) @ np.asarray(p_a, float))
    d0 = np.asarray(start, float) - star
    return np.stack([star + sla.expm(-k_c * a * float(t)) @ d0 for t in np.asarray(times, float)])


def paper_measurements(network: Network, noise: Mapping[str, float], seed: Seed = None
                       ) -> tuple[Measurements, Measurements]:
    """Noise-free and noisy measurements of a network, with the same records and the same sigmas.

    The papers build ``M_bar`` exactly as ``M``, from noisy values.  The
    package's builders weight each constraint by its records' sigmas, so
    :func:`~optloc.measurements.simulate` with noise alone would also
    reweight; here the noisy copy keeps the noise-free sigmas (zero), and
    ``Delta M`` is the effect of the noise only.

    Parameters
    ----------
    network : Network
    noise : mapping
        Sigma per kind, as :func:`~optloc.measurements.simulate` takes it.
    seed : None, int or numpy.random.Generator

    Returns
    -------
    exact, noisy : Measurements

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> ex, no = paper_measurements(random_network(5, sensors="distance", seed=0), {"distance": 0.1}, seed=0)
    >>> t0, t1 = ex.tables["distance"], no.tables["distance"]
    >>> bool((t0.sigma == t1.sigma).all()), bool((t0.value != t1.value).any())
    (True, True)
    """
    exact = simulate(network)
    noisy = simulate(network, noise, seed=seed)
    tables = {k: MeasurementTable(k, t.at, t.to, noisy.tables[k].value, t.sigma, t.source_index)
              for k, t in exact.tables.items()}
    return exact, Measurements(network, tables)


def _demo_terms() -> PerturbationTerms:
    """A small relative-position network with noise 0.01 (for the docstring examples)."""
    from ..constraints.displacement import displacement_constraints
    from ..generators import random_network

    net = random_network(10, degree=8, sensors="relative_position", seed=1)
    ex, no = paper_measurements(net, {"relative_position": 0.01}, seed=2)
    systems = [ConstraintSystem(displacement_constraints(m).batches, net.n).anchored(net.anchors) for m in (ex, no)]
    return perturbation_terms(*systems, net.positions)

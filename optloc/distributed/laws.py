"""Gradient localization laws: continuous, sampled, aperiodic, partial communication.

Every law moves the free estimates along ``-k (M_ff p_f + M_fa p_a)``
(fang2020-mixed-measurements (46)-(49), chen2022-angle-tetrahedra (32)-(34)),
the right-hand side evaluated constraint by constraint
(:class:`~optloc.distributed.LocalGradient`): each constraint's
residual is formed from its members' estimates and each free member adds
``W_ci^T r_c``, so a node uses only its constraints and its neighbours'
values.  Messages and rounds are counted by
:class:`~optloc.distributed.base.NeighbourStructure` (relays through
constraint owners included).

Before a sampled law runs, the actual error dynamics are checked: the
spectral radius of the product of ``I - k h_i M_ff`` over one period of the
schedule (aperiodic laws), or of the block companion matrices of (45)
(partial communication).  A schedule that diverges is refused
(``InputError``) unless ``force=True``, whatever chen2022's Lemma 5, Theorem 5
or Theorem 6 say; their conditions are reported in ``Solution.info`` and are
not sufficient (``tests/test_laws.py`` has the counterexamples).

The spectral bounds of ``M_ff`` are computed centrally before a law runs
(:func:`~optloc.distributed.spectral.checked_bounds`); a singular ``M_ff``
raises ``NotLocalizableError``.  Naming every free node that cannot be
located needs the closed form's factorization: ``check=True``.

Scale.  ``M_ff`` depends on how each constraint is normalized (tetrahedral
blocks: the rows of ``[B C D]`` are an orthonormal basis of ``Null(S)``;
displacement constraints: unit-norm weight vectors), so gains and step
sizes are not comparable with the papers' figures in seconds; compare step
counts and rates ``lambda_min / lambda_max``.

Preconditioning.  ``gradient_descent(preconditioner="block_jacobi")`` moves
along ``-D^{-1} (M_ff p_f + M_fa p_a)``, ``D`` each node's own 3 x 3 block of
``M_ff``: node-local, the same messages, and a rate set by
``kappa(D^{-1/2} M_ff D^{-1/2})`` instead of ``kappa(M_ff)``
(benchmarks/PRECONDITIONING.md).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.integrate import solve_ivp

from .._utils.checks import as_float_array, choice, positive
from ..exceptions import InputError, SolverError
from ..solvers.result import MAX_ITERATIONS, OPTIMAL, Solution
from ..system import AnchoredSystem
from ._schedules import (
    LocalGradient,
    check_schedule,
    check_step,
    cycle_contraction,
    initial_free,
    intervals_array,
    lemma5_conditions,
)
from .accelerated import PRECONDITIONERS, jacobi_scaling
from .base import DEFAULT_TOLERANCE, IterativeMethod, NeighbourStructure, rate_budget
from .partial import partial_communication
from .spectral import SpectralBounds, anchor_extent, checked_bounds, relative_error_bound, spectral_bounds

__all__ = ["gradient_flow", "gradient_descent", "aperiodic_sampling", "partial_communication", "SampledLaw"]

IVP_METHODS = ("auto", "RK45", "RK23", "DOP853", "BDF", "Radau")
#: ``integrator="auto"`` takes RK45 up to this condition number of ``M_ff`` and BDF above: an
#: explicit step is bounded by stability (about ``3 / (k lambda_max)``), so RK45 needs about
#: ``kappa ln(1 / tolerance)`` steps (48 s on fang2020 Fig. 5, kappa 1.2e4; BDF 1.6 s).
STIFF_CONDITION = 1e3


class SampledLaw(IterativeMethod):
    """``x <- x - h_t P (M_ff x + M_fa p_a)`` with the steps ``h_t`` repeated cyclically.

    ``method`` is ``"gradient"``, or ``"aperiodic"`` for :func:`aperiodic_sampling`.
    ``precondition`` is the node-local ``P`` (e.g. ``D^{-1}`` of block
    Jacobi, :class:`~optloc.distributed.accelerated.JacobiScaling`), None
    for the papers' law ``P = I``.
    The default budget is :func:`~optloc.distributed.base.rate_budget` of
    ``info["rate"]`` (the contraction per step the spectral check found).
    """

    method = "gradient"
    exact_measure = True  # step() evaluates the gradient at the new estimate

    def __init__(self, anchored: AnchoredSystem, *, steps: ArrayLike, method: str = "gradient",
                 precondition: Callable[[np.ndarray], np.ndarray] | None = None, **options: Any) -> None:
        self.method = method
        super().__init__(anchored, **options)
        self.steps = np.asarray(steps, float).ravel()
        self.grad = LocalGradient(anchored)
        self.precondition = precondition

    def start(self, x0: np.ndarray) -> None:
        self.x, self.t = x0, 0
        self.g = self.grad(x0)

    def step(self) -> float:
        g = self.g if self.precondition is None else self.precondition(self.g)
        self.x = self.x - self.steps[self.t % self.steps.size] * g
        self.t += 1
        self.g = self.grad(self.x)
        return self.relative_bound(float(np.linalg.norm(self.g)))

    def default_budget(self, bound0: float) -> int:
        return rate_budget(self.info.get("rate", 1.0), bound0, self.tolerance)

    def estimate(self) -> np.ndarray:
        return self.x


def gradient_descent(anchored: AnchoredSystem, *, step: float | str = "optimal", gain: float = 1.0,
                     force: bool = False, bounds: SpectralBounds | None = None, check: bool = False,
                     initial: ArrayLike | None = None, preconditioner: str = "none", **options: Any) -> Solution:
    """Sampled gradient law ``p_f <- p_f - k h (M_ff p_f + M_fa p_a)``, optionally block-Jacobi preconditioned.

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints, anchors and anchor positions.
    step : float or "optimal"
        Sampling period ``h``.  ``"optimal"`` takes ``2 / (k (lambda_min +
        lambda_max))``, the constant step with the best rate
        ``(kappa - 1) / (kappa + 1)``.  Convergence needs
        ``k h < 2 / lambda_max``.
    gain : float
        ``k``.
    force : bool
        Run a step above the bound anyway (with a warning); the base loop
        then stops with ``ConvergenceError`` (or status ``"diverged"``).
    bounds : SpectralBounds, optional
        Spectral bounds of ``M_ff`` from an earlier call (skips their computation).
    check : bool
        When ``M_ff`` is singular, name the free nodes that cannot be located
        by the closed form's test (a centralized factorization, off by
        default).  Without it the ``NotLocalizableError`` says ``M_ff`` is
        singular and names only the free nodes in no constraint.
    initial : array_like, optional
        ``(n, 3)`` or ``(n_f, 3)`` initial estimates (default zeros).
    preconditioner : {"none", "block_jacobi"}
        ``"none"`` (default): the papers' law.  ``"block_jacobi"``:
        ``p_f <- p_f - k h D^{-1} (M_ff p_f + M_fa p_a)``, ``D`` each node's
        own 3 x 3 block of ``M_ff`` (``K_ff[i, i]`` scalar; node-local, so a
        step costs the same messages).  The step bound, ``"optimal"`` and the
        rate then use the spectrum of ``S = D^{-1/2} M_ff D^{-1/2}``
        (:func:`~optloc.distributed.accelerated.jacobi_scaling`; computed
        centrally, like ``bounds``); the stopping bound is unchanged.
    **options
        Passed to :class:`~optloc.distributed.base.IterativeMethod`:
        ``max_iterations`` (default: :func:`~optloc.distributed.base.rate_budget`,
        twice the steps the rate needs to bring the initial error bound to
        ``tolerance``, plus 100), ``tolerance`` (on the relative error bound,
        default :data:`~optloc.distributed.base.DEFAULT_TOLERANCE`), ``truth``,
        ``history_every``, ``edges``, ``on_divergence``, ``callback``.

    Returns
    -------
    Solution
        ``error_bound`` bounds ``||p_f - p_f*||_F`` relative to the anchors'
        extent; status ``"optimal"`` when it is at most ``tolerance``.
        ``info`` adds ``step``, ``lambda_min``, ``lambda_max`` (of ``M_ff``),
        ``rate`` (contraction per step), ``preconditioner`` and, block
        Jacobi, ``scaled_lambda_min`` / ``scaled_lambda_max`` (of ``S``)
        besides the base's counts and errors.

    Raises
    ------
    InputError
        Step at or above ``2 / (k lambda_max)`` (of ``S`` when
        preconditioned) without ``force`` (the command line has no such
        override: choose a smaller ``--gain``); an unknown ``preconditioner``.
    NotLocalizableError
        ``M_ff`` singular (see ``check``).

    References
    ----------
    fang2020-mixed-measurements (49); chen2022-angle-tetrahedra (38)-(39)
    (periodic case: ``Delta_0 < 2 / lambda_max``).

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> from optloc.system import ConstraintSystem
    >>> b = ConstraintBatch([[0, 1, 2], [1, 2, 3]], weights=[[1.0, -2.0, 1.0], [1.0, -2.0, 1.0]])
    >>> s = ConstraintSystem([b], 4)
    >>> sol = gradient_descent(s.anchored([0, 3], [[0, 0, 0], [3, 3, 3]]), tolerance=1e-12)
    >>> sol.positions[1].round(8).tolist(), sol.status
    ([1.0, 1.0, 1.0], 'optimal')
    >>> sol = gradient_descent(s.anchored([0, 3], [[0, 0, 0], [3, 3, 3]]), tolerance=1e-12,
    ...                        preconditioner="block_jacobi")    # S = [[1, -0.8], [-0.8, 1]]
    >>> sol.positions[1].round(8).tolist(), round(sol.info["step"], 12)
    ([1.0, 1.0, 1.0], 1.0)
    """
    pre = choice(preconditioner, "preconditioner", PRECONDITIONERS)
    anchored.require_positions("gradient_descent")
    gain = positive(gain, "gain")
    b = checked_bounds(anchored, bounds=bounds, check=check)  # M_ff's: the stopping bound, singularity
    law, apply = b, None
    if pre == "block_jacobi":
        js = jacobi_scaling(anchored)
        # D^{-1} M_ff is similar to S: the error map I - k h D^{-1} M_ff has the spectrum of I - k h S
        law, apply = spectral_bounds(js.scaled), js.apply
    h = 2.0 / (gain * (law.lam_min + law.lam_max)) if isinstance(step, str) and choice(step, "step", ("optimal",)) \
        else positive(step, "step")
    what = f"step {h:.6g} (gain {gain:g})" + ("" if apply is None else ", preconditioned: lambda_max of S")
    check_step(gain * h, law, force, what=what)
    method = SampledLaw(anchored, steps=[gain * h], spectral=b, precondition=apply, **options)
    method.info.update(step=h, gain=gain, lambda_min=b.lam_min, lambda_max=b.lam_max,
                       rate=cycle_contraction(np.array([gain * h]), law), preconditioner=pre)
    if apply is not None:
        method.info.update(scaled_lambda_min=law.lam_min, scaled_lambda_max=law.lam_max)
    return method.solve(initial)


def aperiodic_sampling(anchored: AnchoredSystem, *, intervals: ArrayLike, gain: float = 1.0,
                       delta0: float | None = None, force: bool = False, bounds: SpectralBounds | None = None,
                       check: bool = False, initial: ArrayLike | None = None, **options: Any) -> Solution:
    """Aperiodically sampled law (37) / (43): ``x <- x - k Delta_k (M_ff x + M_fa p_a)``.

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints, anchors and anchor positions.
    intervals : array_like
        Sampling intervals ``Delta_k = t_{k+1} - t_k`` of one period of the
        schedule, repeated cyclically (chen2022 Fig. 2: instants ``3iT`` and
        ``(3i+2)T`` give ``(2T, T)``; see
        :func:`~optloc.distributed.pattern_from_instants`).
    gain : float
        ``k_c`` of (43) (1 gives (37)).
    delta0 : float, optional
        ``Delta_0`` of Assumption 1 / (40) for the Lemma 5 check (default
        ``min Delta_k``, so that ``Delta~_k = Delta_k - Delta_0 >= 0``).
    force : bool
        Run a schedule that the spectral check finds divergent (with a warning).
    bounds, check, initial, **options
        As in :func:`gradient_descent`.

    Returns
    -------
    Solution
        ``info["lemma5"]`` holds ``rho_delta0`` (``rho(I - k Delta_0 M_ff)``),
        ``norm_inf`` (``max_k ||k Delta~_k M_ff||_inf``) and ``holds``;
        ``info["rho_cycle"]`` the spectral radius of the error map over one
        period and ``info["rate"]`` its per-step root.

    Raises
    ------
    InputError
        The schedule diverges (``rho_cycle >= 1``) and ``force`` is False;
        non-positive intervals.
    NotLocalizableError
        ``M_ff`` singular (see ``check``).

    References
    ----------
    chen2022-angle-tetrahedra (36)-(43), Lemma 5, Theorem 5.

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> from optloc.system import ConstraintSystem
    >>> b = ConstraintBatch([[0, 1, 2], [1, 2, 3]], weights=[[1.0, -2.0, 1.0], [1.0, -2.0, 1.0]])
    >>> s = ConstraintSystem([b], 4)
    >>> sol = aperiodic_sampling(s.anchored([0, 3], [[0, 0, 0], [3, 3, 3]]), intervals=[0.2, 0.1], tolerance=1e-12)
    >>> sol.positions[2].round(8).tolist(), sol.info["lemma5"]["holds"]
    ([2.0, 2.0, 2.0], True)
    """
    anchored.require_positions("aperiodic_sampling")
    gain = positive(gain, "gain")
    d = intervals_array(intervals)
    b = checked_bounds(anchored, bounds=bounds, check=check)
    lemma = lemma5_conditions(b, d, gain, delta0)
    rho = cycle_contraction(gain * d, b)
    check_schedule(rho, lemma["holds"], "Lemma 5", force)
    method = SampledLaw(anchored, steps=gain * d, method="aperiodic", spectral=b, **options)
    method.info.update(intervals=d.tolist(), gain=gain, lemma5=lemma, rho_cycle=rho,
                       rate=rho ** (1.0 / d.size), lambda_min=b.lam_min, lambda_max=b.lam_max)
    return method.solve(initial)


def gradient_flow(anchored: AnchoredSystem, *, gain: float | None = None, tau: float | None = None,
                  t_final: float | None = None, n_samples: int = 200, tolerance: float = DEFAULT_TOLERANCE,
                  integrator: str = "auto", rtol: float = 1e-10, atol: float = 1e-12,
                  truth: ArrayLike | None = None, edges: ArrayLike | None = None,
                  bounds: SpectralBounds | None = None, check: bool = False,
                  initial: ArrayLike | None = None) -> Solution:
    """Continuous law ``dp_f/dt = -k (M_ff p_f + M_fa p_a)`` integrated by ``solve_ivp``.

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints, anchors and anchor positions.
    gain : float, optional
        ``k`` (default 1, or the ``k_c`` that ``tau`` sets).
    tau : float, optional
        Seconds after which the error bound is 10 % of the initial error:
        ``k_c = ln 10 / (tau lambda_min)`` (chen2022 (34)).  Exclusive with ``gain``.
    t_final : float, optional
        End time (default ``1.5 ln(bound_0 / tolerance) / (k lambda_lower)``:
        the gradient decays at least as ``exp(-k lambda_min t)``, so this is
        enough for the error bound to fall below ``tolerance``, with a margin
        for the integrator's error).
    n_samples : int
        Samples of the trajectory, evenly spaced on ``[0, t_final]``.
    tolerance : float
        On the relative error bound ``||M_ff p_f + M_fa p_a|| / (lambda_lower
        extent)`` (:mod:`optloc.distributed.spectral`): a terminal event stops
        the integration when it falls below ``tolerance``.
    integrator : {"auto", "RK45", "RK23", "DOP853", "BDF", "Radau"}
        ``solve_ivp`` method; the implicit ones get the sparse Jacobian
        ``-k M_ff``.  ``"auto"``: RK45 when ``cond(M_ff) <= STIFF_CONDITION``
        (1e3), else BDF (the law is stiff).
    rtol, atol : float
        Integrator tolerances.
    truth : array_like, optional
        ``(n, 3)`` true positions: ``info["errors"]`` (RMS over free nodes) per sample.
    edges : array_like, optional
        Extra neighbour pairs for the message counts.
    bounds, check, initial
        As in :func:`gradient_descent`.

    Returns
    -------
    Solution
        Status ``"optimal"`` when the error bound at the returned estimate
        (``Solution.error_bound``) is at most ``tolerance``, else
        ``"max_iterations"`` (``t_final`` reached).
        ``history`` holds the ``(n, 3)`` estimates at ``info["times"]``.
        Continuous communication sends infinitely many messages:
        ``info["messages"]`` and ``info["rounds"]`` are ``inf``;
        ``info["nfev"]`` right-hand-side evaluations of
        ``info["messages_per_evaluation"]`` messages each were simulated.

    References
    ----------
    fang2020-mixed-measurements (46)-(50); chen2022-angle-tetrahedra (32)-(34), Theorem 4.

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> from optloc.system import ConstraintSystem
    >>> b = ConstraintBatch([[0, 1, 2], [1, 2, 3]], weights=[[1.0, -2.0, 1.0], [1.0, -2.0, 1.0]])
    >>> sol = gradient_flow(ConstraintSystem([b], 4).anchored([0, 3], [[0, 0, 0], [3, 3, 3]]), tau=1.0)
    >>> sol.positions[1].round(6).tolist(), sol.status
    ([1.0, 1.0, 1.0], 'optimal')
    """
    t0 = time.perf_counter()
    system, part = anchored.system, anchored.partition
    anchored.require_positions("gradient_flow")
    choice(integrator, "integrator", IVP_METHODS)
    b = checked_bounds(anchored, bounds=bounds, check=check)
    if integrator == "auto":
        integrator = "RK45" if b.condition <= STIFF_CONDITION else "BDF"
    if gain is not None and tau is not None:
        raise InputError("gain and tau: give at most one (tau sets k_c = ln 10 / (tau lambda_min))")
    k = np.log(10.0) / (positive(tau, "tau") * b.lam_min) if tau is not None else \
        positive(1.0 if gain is None else gain, "gain")
    tol = positive(tolerance, "tolerance")
    nf = part.free.size
    x0 = initial_free(initial, system.n, part.free)
    grad = LocalGradient(anchored)
    extent = anchor_extent(anchored)

    def bound(y):
        return relative_error_bound(float(np.linalg.norm(grad(y.reshape(nf, 3)))), b.lower, extent)

    b0 = max(bound(x0), tol * np.e)
    tf = 1.5 * np.log(b0 / tol) / (k * b.lower) if t_final is None else positive(t_final, "t_final")

    def rhs(_t, y):
        return -k * grad(y.reshape(nf, 3)).ravel()

    def small(_t, y):
        return bound(y) - 0.5 * tol  # aim below: the located root is only as exact as the integrator

    small.terminal, small.direction = True, -1
    extra = {"jac": -k * part.M_ff} if integrator in ("BDF", "Radau") else {}
    t_eval = np.linspace(0.0, tf, max(int(n_samples), 2))
    try:
        out = solve_ivp(rhs, (0.0, tf), x0.ravel(), method=integrator, t_eval=t_eval, events=small,
                        rtol=rtol, atol=atol, **extra)
    except ValueError as exc:  # the event's root bracket fails when the dense output disagrees with the steps
        if "different signs" not in str(exc):
            raise
        out = solve_ivp(rhs, (0.0, tf), x0.ravel(), method=integrator, t_eval=t_eval, rtol=rtol, atol=atol, **extra)
    times, ys = list(out.t), [y for y in out.y.T]
    hit = out.t_events is not None and out.t_events[0].size > 0
    if hit:
        times.append(float(out.t_events[0][0]))
        ys.append(out.y_events[0][0])
    if not out.success and not hit:
        raise SolverError(f"gradient_flow: solve_ivp failed: {out.message}")
    hist = [anchored.full_positions(y) for y in ys]
    structure = NeighbourStructure(anchored, edges=edges)
    info = {"gain": k, "tau": tau, "t_final": tf, "times": times, "nfev": int(out.nfev),
            "messages": float("inf"), "rounds": float("inf"),
            "messages_per_evaluation": structure.product_cost().messages,
            "lambda_min": b.lam_min, "lambda_max": b.lam_max, "integrator": integrator,
            "lambda_lower": b.lower, "extent": extent}
    if truth is not None:
        tr = as_float_array(truth, "truth", (system.n, 3))[part.free]
        info["errors"] = [float(np.sqrt(np.mean(np.sum((y.reshape(nf, 3) - tr) ** 2, axis=1)))) for y in ys]
    pos = hist[-1]
    final = bound(ys[-1])  # the status follows the exact bound at the estimate returned
    hit = final <= tol
    return Solution(positions=pos, free=part.free, labels=system.labels, method="flow",
                    status=OPTIMAL if hit else MAX_ITERATIONS,
                    residual_norm=float(np.linalg.norm(system.residuals(pos))),
                    solve_time=time.perf_counter() - t0, iterations=len(times) - 1,
                    stop_reason=(f"error bound {final:.3g} <= tolerance {tol:g} at t = {times[-1]:.6g}"
                                 if hit else f"reached t_final = {tf:.6g} with error bound {final:.3g} > {tol:g}"),
                    info=info, history=hist, error_bound=final)

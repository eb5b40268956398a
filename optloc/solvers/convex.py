"""Localization as a CVXPY problem users can extend (fang2020-mixed-measurements (35)).

:func:`formulate` turns a :class:`~optloc.system.ConstraintSystem` into

    minimize    loss(W^(1/2) R vec(P)) + sum_s ||P_s - a_s||^2 / sigma_s^2 + user penalties
    subject to  P_a = a (hard anchors), bounds, known coordinates, planes,
                range limits (second-order cones), user constraints

The hard-anchor equalities of (35) are substituted, not posed: the cvxpy
``Variable`` :attr:`Formulation.variable` holds the free nodes and soft
anchors only, and :attr:`Formulation.positions` is the affine ``(n, 3)``
expression of every node (anchor rows constant), on which user constraints
read like the mathematics (``f.positions[4, 2] <= 10``).  Posing the
equalities instead, at 10^3 free nodes: SCS had not finished after 25 min on
the residual form (6.6 s substituted) and needed 75 000 iterations on the
quad form; OSQP hit its iteration limit on the quad form.

Two equivalent objectives are built from the sparse ``R`` with one sparse
matrix-vector product each, never a loop over constraints:

* ``"quad"``: ``y^T M_w y + 2 q^T y + c`` with ``M_w`` the movable block of
  ``R^T W R`` (assembled once by SciPy).  Small (``3 n_f`` unknowns), the
  fastest by far for Clarabel (0.5 s against 13-19 s for the residual form at
  10^4 free nodes, see ``benchmarks/RESULTS.md``).
* ``"residual"``: ``sum_squares(W^(1/2) R vec(P))`` (cvxpy introduces the
  residual vector).  Conditioned like ``R`` rather than ``R^T R``, which the
  first-order solvers OSQP and SCS need to reach 1e-6 agreement (OSQP on the
  quad form stopped at 1e-4 at 10^4); the Huber and L1 losses exist only in
  this form.

:meth:`Formulation.solve` picks the form that suits the solver (see
:data:`SOLVER_FORMS`); :attr:`Formulation.problem` is the one for Clarabel.
Both have the same objective value, ``||W^(1/2) R p||^2`` plus penalties.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
import scipy.sparse as sp

from .._utils.checks import choice
from ..exceptions import InputError, NotLocalizableError
from ..system import AnchoredSystem
from . import _convex_options as opt
from ._convex_solve import DEFAULT_SOLVER_OPTIONS, SOLVERS
from ._cvxpy import cp
from .closed_form import solve_closed_form
from .formulation import SOLVER_FORMS, Formulation
from .result import Solution

__all__ = ["formulate", "solve_cvxpy", "Formulation", "SOLVERS", "LOSSES", "SOLVER_FORMS",
           "DEFAULT_SOLVER_OPTIONS", "HUBER_EFFICIENCY", "EXACT_RTOL"]

LOSSES = ("squares", "huber", "l1")
#: ``huber_threshold="auto"`` is this many robust standard deviations (Huber's 95 % efficiency).
HUBER_EFFICIENCY = 1.345
#: Residuals below this times the size of their cancelling terms count as exact (no noise scale).
EXACT_RTOL = 1e-8


def formulate(
    anchored: AnchoredSystem,
    *,
    weights: np.ndarray | None = None,
    loss: str = "squares",
    huber_threshold: float | str = "auto",
    soft_anchors: float | np.ndarray | dict | None = None,
    bounds: tuple | None = None,
    known: np.ndarray | dict | None = None,
    planes: Iterable | None = None,
    range_limits: np.ndarray | None = None,
    constraints: Iterable | Callable | None = None,
    check_localizable: bool = True,
) -> Formulation:
    """Build the localization problem (35) as cvxpy objects.

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints, anchors and anchor positions.
    weights : array_like, optional
        ``(n_constraints,)`` positive weights, constraints counted over
        ``system.batches`` in order.  Constraint ``c``'s rows are multiplied by
        ``sqrt(weights[c])`` before the loss, so the squares loss is
        ``sum_c w_c ||r_c||^2``; ``w_c = 1 / sigma_c^2`` gives the weighted
        least squares of wu-gravity-relative-position section 3.4
        (``Phi = H^T Sigma^-1 H``) and residuals in units of ``sigma``.
    loss : {"squares", "huber", "l1"}
        Loss on each whitened residual row: ``r^2``, ``huber(r, M)`` (``r^2``
        inside ``|r| <= M``, ``2 M |r| - M^2`` outside) or ``|r|``.
    huber_threshold : float or "auto"
        ``M``.  "auto": ``1.345 * 1.4826 * median |r|`` of the least-squares
        residuals (a robust standard deviation; 1.0 when they vanish to
        rounding, :data:`EXACT_RTOL`).  The least-squares fit spreads gross
        errors over many residuals, so under heavy contamination this
        overestimates the noise scale: give the threshold from the noise
        level when it is known (``tests/test_convex.py`` and
        ``benchmarks/RESULTS.md`` compare both).
    soft_anchors : float, array_like or dict, optional
        Standard deviation per anchor (scalar, ``(n_a,)`` or ``{anchor: sigma}``);
        ``sigma > 0`` replaces the equality by the penalty
        ``||X_a - a||^2 / sigma^2``, ``0`` keeps the anchor hard.
    bounds : (lower, upper), optional
        Each a scalar, ``(3,)`` or ``(n, 3)``; ``+-inf`` means unbounded.
    known : array_like or dict, optional
        ``(n, 3)`` with NaN for unknown entries, or ``{node: (x, y, z)}`` with
        None/NaN for unknown (e.g. ``{5: (None, None, 12.0)}``: known altitude).
    planes : sequence of (nodes, normal, offset), optional
        ``normal . p_i == offset`` for every listed node.
    range_limits : array_like, optional
        Rows ``(i, j, r)``: ``||p_i - p_j|| <= r`` (second-order cones).
    constraints : iterable or callable, optional
        Extra cvxpy constraints, or a function of the position variable returning them.
    check_localizable : bool
        Run the closed form's singularity test first (see Notes).

    Returns
    -------
    Formulation

    Raises
    ------
    NotLocalizableError
        When the least-squares part does not determine every free node.
    InputError
        Bad option values (the message names the option and node).

    Notes
    -----
    Bounds, known coordinates and planes apply to free nodes and soft anchors
    (hard anchors are fixed).  The localizability test concerns the
    least-squares part only (``M_ff`` with hard and soft anchors as anchors:
    the objective is strictly convex exactly when it is nonsingular): user
    constraints that would pin the remaining freedom, e.g. all three known
    coordinates of an otherwise unconstrained node, are not credited; pass
    ``check_localizable=False`` to solve such a problem anyway, and then
    uniqueness is yours to ensure.  Huber and L1 minimizers can be non-unique
    even when the test passes (flat pieces of the loss).

    Examples
    --------
    >>> from optloc import ConstraintBatch, ConstraintSystem
    >>> s = ConstraintSystem([ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])], 3)
    >>> f = formulate(s.anchored([0, 2], [[0, 0, 0], [2, 4, 6]]))
    >>> f.positions.shape, f.problem.is_dcp()
    ((3, 3), True)
    >>> f.solve("clarabel").positions[1].round(8).tolist()
    [1.0, 2.0, 3.0]

    References
    ----------
    fang2020-mixed-measurements eq. (35), (41)-(42); wu-gravity-relative-position section 3.4.
    """
    t0 = time.perf_counter()
    if not isinstance(anchored, AnchoredSystem):
        raise TypeError(f"anchored: expected an AnchoredSystem (ConstraintSystem.anchored(...)), "
                        f"got {type(anchored).__name__}")
    choice(loss, "loss", LOSSES)
    system, n = anchored.system, anchored.n
    anc, free = anchored.anchors, anchored.free
    anchored.require_positions("formulate")
    pa = anchored.full_positions()
    sigma = opt.check_soft_anchors(soft_anchors, anc, system.labels)
    w = opt.check_weights(weights, system)
    if loss == "huber" and huber_threshold != "auto":
        if not isinstance(huber_threshold, (int, float)) or not np.isfinite(huber_threshold) or huber_threshold <= 0:
            raise InputError(f"huber_threshold: expected a finite number > 0 or 'auto', got {huber_threshold!r}")
    reference = None
    if check_localizable or (loss == "huber" and huber_threshold == "auto"):
        reference = _reference(anchored, strict=check_localizable)
    rw = system.R if w is None else sp.diags(np.sqrt(w[opt.row_constraint_index(system)])) @ system.R
    perm = (3 * np.arange(n)[None, :] + np.arange(3)[:, None]).ravel()  # coordinate-major -> node-major
    f = Formulation(system, rw.tocsc()[:, perm], loss, free, anc[sigma == 0], anc[sigma > 0], pa)
    f.reference = reference
    if loss == "huber":
        f.huber_threshold = float(huber_threshold) if huber_threshold != "auto" else _auto_threshold(rw, reference)
    if f.soft_anchors.size:
        f.penalties.append(_soft_penalty(f, sigma[sigma > 0]))
    movable = np.zeros(n, bool)
    movable[f.movable] = True
    f.constraints += (opt.bounds_constraints(bounds, f.lin, movable) + opt.known_constraints(known, f.lin, movable)
                      + opt.plane_constraints(planes, f.lin, movable)
                      + opt.range_constraints(range_limits, f.positions))
    if constraints is not None:
        f.add_constraints(*(constraints(f.positions) if callable(constraints) else constraints))
    f.formulation_time = time.perf_counter() - t0
    return f


def solve_cvxpy(anchored: AnchoredSystem, *, solver: str = "clarabel", warm_start: bool = False,
                accept_inaccurate: bool = False, verbose: bool = False, solver_options: dict | None = None,
                **options: Any) -> Solution:
    """:func:`formulate` then :meth:`Formulation.solve` in one call.

    Like :func:`~optloc.solvers.solve_closed_form`, it does not run the
    placement verdict that noisy data need (:func:`~optloc.pipeline.placement_check`).

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints, anchors and anchor positions.
    solver : {"clarabel", "osqp", "scs"}
        CVXPY back end.
    warm_start, accept_inaccurate, verbose
        As in :meth:`Formulation.solve`.
    solver_options : dict, optional
        Options of the back end (checked against its known options).
    **options
        Options of :func:`formulate` (``loss``, ``weights``, ``bounds``...).

    Returns
    -------
    Solution
        ``method="cvxpy:<solver>"``.

    Examples
    --------
    >>> from optloc import ConstraintBatch, ConstraintSystem
    >>> s = ConstraintSystem([ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])], 3)
    >>> sol = solve_cvxpy(s.anchored([0, 2], [[0, 0, 0], [2, 4, 6]]), solver="osqp")
    >>> sol.method, sol.positions[1].round(6).tolist()
    ('cvxpy:osqp', [1.0, 2.0, 3.0])

    References
    ----------
    fang2020-mixed-measurements eq. (35).
    """
    choice(solver, "solver", SOLVERS)
    f = formulate(anchored, **options)
    return f.solve(solver, warm_start=warm_start, accept_inaccurate=accept_inaccurate, verbose=verbose,
                   **(solver_options or {}))


# ---------------------------------------------------------------- helpers
def _reference(anchored: AnchoredSystem, strict: bool) -> Solution | None:
    """Closed-form least squares: the localizability test (and the Huber scale)."""
    try:
        return solve_closed_form(anchored)
    except NotLocalizableError:
        if strict:
            raise
        raise InputError("huber_threshold: 'auto' needs the least-squares solution, which this system does "
                         "not determine; give a number") from None


def _auto_threshold(rw: sp.spmatrix, reference: Solution) -> float:
    p = reference.positions.reshape(-1)
    r = np.abs(rw @ p)
    if not r.size:
        return 1.0
    mad = 1.4826 * float(np.median(r))
    # exact data leaves rounding only: compare with the size of the terms that cancel
    terms = float(np.median(abs(rw) @ np.abs(p)))
    return HUBER_EFFICIENCY * mad if mad > EXACT_RTOL * terms else 1.0


def _soft_penalty(f: Formulation, sigma: np.ndarray) -> cp.Expression:
    """``sum_s ||P_s - a_s||^2 / sigma_s^2`` over the soft anchors, one sparse product."""
    n = f.system.n
    nodes = f.soft_anchors
    cols = (np.arange(3)[:, None] * n + nodes[None, :]).ravel()  # coordinate-major order
    s = np.tile(1.0 / sigma, 3)
    sel = sp.csr_matrix((s, (np.arange(cols.size), cols)), shape=(cols.size, 3 * n))
    return cp.sum_squares(f.lin(sel) - s * f.anchor_positions[nodes].T.ravel())

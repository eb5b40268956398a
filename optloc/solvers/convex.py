"""Localization as a CVXPY problem users can extend (fang2020-mixed-measurements (35)).

:func:`formulate` turns a :class:`~optloc.system.ConstraintSystem` into

    minimize    loss(W^(1/2) R vec(X)) + sum_s ||X_s - a_s||^2 / sigma_s^2 + user penalties
    subject to  X_a = a (hard anchors), bounds, known coordinates, planes,
                range limits (second-order cones), user constraints

over one cvxpy ``Variable`` ``X`` of shape ``(n, 3)`` holding every node
(anchors too, fixed by equalities as in (35)), so a user constraint on
``formulation.positions`` reads like the mathematics.

Two equivalent objectives are built from the sparse ``R`` with one sparse
matrix-vector product each, never a loop over constraints:

* ``"quad"``: ``vec(X)^T M_w vec(X)`` with ``M_w = R^T W R`` (assembled once by
  SciPy).  Small (``3 n`` unknowns), the fastest by far for Clarabel
  (0.05 s against 0.4 s at 10^3 free nodes, see ``benchmarks/RESULTS.md``).
* ``"residual"``: ``sum_squares(W^(1/2) R vec(X))`` (cvxpy introduces the
  residual vector).  Conditioned like ``R`` rather than ``R^T R``, which the
  first-order solvers OSQP and SCS need to reach 1e-6 agreement; the Huber
  and L1 losses exist only in this form.

:meth:`Formulation.solve` picks the form that suits the solver (see
:data:`SOLVER_FORMS`); :attr:`Formulation.problem` is the one for Clarabel.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from .._utils.checks import as_float_array, check_finite, choice
from ..exceptions import InputError, NotLocalizableError
from ..system import ConstraintSystem
from . import _convex_options as opt
from ._convex_solve import DEFAULT_SOLVER_OPTIONS, SOLVERS, run_solver
from .closed_form import solve_closed_form
from .result import Solution

__all__ = ["formulate", "solve_cvxpy", "Formulation", "SOLVERS", "LOSSES", "SOLVER_FORMS",
           "DEFAULT_SOLVER_OPTIONS", "HUBER_EFFICIENCY"]

LOSSES = ("squares", "huber", "l1")
#: Objective form each solver gets for the squares loss (robust losses: always "residual").
SOLVER_FORMS = {"clarabel": "quad", "osqp": "residual", "scs": "residual"}
#: ``huber_threshold="auto"`` is this many robust standard deviations (Huber's 95 % efficiency).
HUBER_EFFICIENCY = 1.345


class Formulation:
    """A localization problem as cvxpy objects; built by :func:`formulate`.

    Attributes
    ----------
    positions : cvxpy.Variable
        ``(n, 3)`` positions of every node (row ``i`` is node ``i``).
    anchor_constraints : list of cvxpy.Constraint
        ``X_a == a`` for the hard anchors (their duals are the anchor forces).
    constraints : list of cvxpy.Constraint
        Every constraint of the problem (anchors, options, user additions).
    penalties : list of cvxpy.Expression
        Terms added to the loss (soft anchors, user additions).
    loss, huber_threshold : str, float or None
        The loss on the whitened constraint residuals.
    free, hard_anchors, soft_anchors : numpy.ndarray
        Node indices.
    reference : Solution or None
        The closed-form least-squares solution computed by the localizability check.
    formulation_time : float
        Seconds spent in :func:`formulate`.
    """

    def __init__(self, system, x, rw_cm, loss, huber_threshold, free, hard, soft, anchor_positions):
        self.system = system
        self.positions = x
        self.loss = loss
        self.huber_threshold = huber_threshold
        self.free, self.hard_anchors, self.soft_anchors = free, hard, soft
        self.anchor_positions = anchor_positions  # (n, 3), NaN off the anchors
        self.anchor_constraints: list = []
        self.constraints: list = []
        self.penalties: list = []
        self.reference: Solution | None = None
        self.formulation_time = 0.0
        self._rw_cm = rw_cm  # whitened R, coordinate-major columns
        self._mw_cm = None
        self._problems: dict = {}

    def __repr__(self) -> str:
        return (f"Formulation(n={self.system.n}, free={self.free.size}, loss={self.loss!r}, "
                f"constraints={len(self.constraints)}, penalties={len(self.penalties)})")

    # ------------------------------------------------------------ building
    def add_constraints(self, *constraints) -> Formulation:
        """Add cvxpy constraints (on :attr:`positions` or anything else); returns ``self``.

        Examples
        --------
        >>> from optloc import ConstraintBatch, ConstraintSystem
        >>> s = ConstraintSystem([ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])], 3)
        >>> f = formulate(s, [0, 2], [[0, 0, 0], [2, 4, 6]], check_localizable=False)
        >>> f.add_constraints(f.positions[1, 2] <= 2.5).solve().positions[1].round(6).tolist()
        [1.0, 2.0, 2.5]
        """
        for c in constraints:
            if not isinstance(c, cp.constraints.constraint.Constraint):
                raise TypeError(f"constraints: expected cvxpy constraints, got {type(c).__name__}")
        self.constraints.extend(constraints)
        self._problems.clear()
        return self

    def add_penalty(self, expression: cp.Expression) -> Formulation:
        """Add a convex scalar term to the objective; returns ``self``."""
        expr = cp.Expression.cast_to_const(expression) if not isinstance(expression, cp.Expression) else expression
        if expr.size != 1 or not expr.is_convex():
            raise InputError("penalty: expected a convex scalar cvxpy expression")
        self.penalties.append(expr)
        self._problems.clear()
        return self

    def fit(self, form: str = "residual") -> cp.Expression:
        """The loss on the constraint residuals in ``form`` ("quad" or "residual")."""
        choice(form, "form", ("quad", "residual"))
        v = opt.vec(self.positions)
        if form == "quad":
            if self.loss != "squares":
                raise InputError(f"form: 'quad' exists for the squares loss only, got loss {self.loss!r}")
            if self._mw_cm is None:
                self._mw_cm = (self._rw_cm.T @ self._rw_cm).tocsc()
            return cp.quad_form(v, cp.psd_wrap(self._mw_cm))
        r = self._rw_cm @ v
        if self.loss == "squares":
            return cp.sum_squares(r)
        if self.loss == "huber":
            return cp.sum(cp.huber(r, self.huber_threshold))
        return cp.norm1(r)

    def problem_for(self, solver: str = "clarabel") -> cp.Problem:
        """The cvxpy problem in the objective form :data:`SOLVER_FORMS` gives ``solver``."""
        choice(solver, "solver", SOLVERS)
        form = SOLVER_FORMS[solver] if self.loss == "squares" else "residual"
        if form not in self._problems:
            objective = cp.Minimize(cp.sum([self.fit(form), *self.penalties]) if self.penalties else self.fit(form))
            self._problems[form] = cp.Problem(objective, list(self.constraints))
        return self._problems[form]

    @property
    def problem(self) -> cp.Problem:
        """The cvxpy problem (Clarabel's form; see :meth:`problem_for`)."""
        return self.problem_for("clarabel")

    # ------------------------------------------------------------ solving
    def solve(self, solver: str = "clarabel", *, warm_start: bool = False, accept_inaccurate: bool = False,
              verbose: bool = False, **solver_options) -> Solution:
        """Solve with ``solver`` and return a :class:`Solution`.

        Parameters
        ----------
        solver : {"clarabel", "osqp", "scs"}
            Back-end; OSQP takes only QP-representable problems (no range limits).
        warm_start : bool
            Reuse the previous solve of this formulation by the same solver
            (OSQP and SCS start from its iterates, Clarabel reuses its workspace).
        accept_inaccurate : bool
            Return an "optimal_inaccurate" answer with status ``"inaccurate"``
            instead of raising.
        verbose : bool
            Solver output.
        **solver_options
            Passed to the solver, over :data:`DEFAULT_SOLVER_OPTIONS`.

        Returns
        -------
        Solution
            ``method="cvxpy:<solver>"``; ``info`` holds the formulation,
            compile and solver times, the objective, the form and options.

        Raises
        ------
        SolverError
            Infeasible, unbounded or inaccurate status, or a solver failure;
            ``ConvergenceError`` when an iteration limit is reached.
        InputError
            Unknown solver, non-finite option, or OSQP given a cone.
        """
        choice(solver, "solver", SOLVERS)
        prob = self.problem_for(solver)
        t0 = time.perf_counter()
        status, stats = run_solver(prob, solver, warm_start=warm_start, accept_inaccurate=accept_inaccurate,
                                   verbose=verbose, options=solver_options)
        elapsed = time.perf_counter() - t0
        p = np.asarray(self.positions.value, float).copy()
        p[self.hard_anchors] = self.anchor_positions[self.hard_anchors]  # met to solver tolerance; exact here
        res = float(np.linalg.norm(self.system.residuals(p))) if self.system.n_rows else 0.0
        info = dict(stats, formulation_time=self.formulation_time, loss=self.loss,
                    huber_threshold=self.huber_threshold,
                    form=SOLVER_FORMS[solver] if self.loss == "squares" else "residual")
        return Solution(positions=p, free=self.free, labels=self.system.labels, method=f"cvxpy:{solver}",
                        status=status, residual_norm=res, solve_time=elapsed,
                        iterations=int(stats.get("iterations") or 0), stop_reason=stats["cvxpy_status"], info=info)


def formulate(
    system: ConstraintSystem,
    anchors,
    anchor_positions,
    *,
    weights=None,
    loss: str = "squares",
    huber_threshold: float | str = "auto",
    soft_anchors=None,
    bounds=None,
    known=None,
    planes=None,
    range_limits=None,
    constraints: Iterable | Callable | None = None,
    check_localizable: bool = True,
) -> Formulation:
    """Build the localization problem (35) as cvxpy objects.

    Parameters
    ----------
    system : ConstraintSystem
        Constraints of the network.
    anchors : array_like
        Boolean mask of length ``n`` or anchor indices.
    anchor_positions : array_like
        ``(n_a, 3)`` in increasing anchor order, or ``(n, 3)`` (anchor rows read).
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
        residuals (a robust standard deviation; 1.0 when they all vanish).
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
    >>> f = formulate(s, [0, 2], [[0, 0, 0], [2, 4, 6]])
    >>> f.positions.shape, f.problem.is_dcp()
    ((3, 3), True)
    >>> f.solve("clarabel").positions[1].round(8).tolist()
    [1.0, 2.0, 3.0]

    References
    ----------
    fang2020-mixed-measurements eq. (35), (41)-(42); wu-gravity-relative-position section 3.4.
    """
    t0 = time.perf_counter()
    if not isinstance(system, ConstraintSystem):
        raise TypeError(f"system: expected a ConstraintSystem, got {type(system).__name__}")
    choice(loss, "loss", LOSSES)
    n = system.n
    part = system.partition(anchors)
    anc, free = part.anchors, part.free
    pa = _anchor_rows(anchor_positions, system, anc)
    sigma = opt.check_soft_anchors(soft_anchors, anc, system.labels)
    w = opt.check_weights(weights, system)
    if loss == "huber" and huber_threshold != "auto":
        if not isinstance(huber_threshold, (int, float)) or not np.isfinite(huber_threshold) or huber_threshold <= 0:
            raise InputError(f"huber_threshold: expected a finite number > 0 or 'auto', got {huber_threshold!r}")
    reference = None
    if check_localizable or (loss == "huber" and huber_threshold == "auto"):
        reference = _reference(system, anc, pa, strict=check_localizable)
    x = cp.Variable((n, 3), name="positions")
    rw = system.R if w is None else sp.diags(np.sqrt(w[opt.row_constraint_index(system)])) @ system.R
    perm = (3 * np.arange(n)[None, :] + np.arange(3)[:, None]).ravel()  # coordinate-major -> node-major
    f = Formulation(system, x, rw.tocsc()[:, perm], loss, None, free, anc[sigma == 0], anc[sigma > 0], pa)
    f.reference = reference
    if loss == "huber":
        f.huber_threshold = float(huber_threshold) if huber_threshold != "auto" else _auto_threshold(rw, reference)
    _add_anchor_terms(f, sigma, anc)
    movable = np.ones(n, bool)
    movable[f.hard_anchors] = False
    f.constraints += (opt.bounds_constraints(bounds, x, movable) + opt.known_constraints(known, x, movable)
                      + opt.plane_constraints(planes, x) + opt.range_constraints(range_limits, x))
    if constraints is not None:
        f.add_constraints(*(constraints(x) if callable(constraints) else constraints))
    f.formulation_time = time.perf_counter() - t0
    return f


def solve_cvxpy(system: ConstraintSystem, anchors, anchor_positions, *, solver: str = "clarabel",
                warm_start: bool = False, accept_inaccurate: bool = False, verbose: bool = False,
                solver_options: dict | None = None, **options) -> Solution:
    """:func:`formulate` then :meth:`Formulation.solve` in one call.

    ``options`` go to :func:`formulate` (``loss``, ``weights``, ``bounds``...),
    ``solver_options`` to the solver.

    Examples
    --------
    >>> from optloc import ConstraintBatch, ConstraintSystem
    >>> s = ConstraintSystem([ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])], 3)
    >>> sol = solve_cvxpy(s, [0, 2], [[0, 0, 0], [2, 4, 6]], solver="osqp")
    >>> sol.method, sol.positions[1].round(6).tolist()
    ('cvxpy:osqp', [1.0, 2.0, 3.0])

    References
    ----------
    fang2020-mixed-measurements eq. (35).
    """
    choice(solver, "solver", SOLVERS)
    f = formulate(system, anchors, anchor_positions, **options)
    return f.solve(solver, warm_start=warm_start, accept_inaccurate=accept_inaccurate, verbose=verbose,
                   **(solver_options or {}))


# ---------------------------------------------------------------- helpers
def _anchor_rows(anchor_positions, system: ConstraintSystem, anc: np.ndarray) -> np.ndarray:
    """``(n, 3)`` array with the anchor rows filled (NaN elsewhere)."""
    pa = as_float_array(anchor_positions, "anchor_positions", (-1, 3))
    if pa.shape[0] == system.n and anc.size != system.n:
        pa = pa[anc]
    if pa.shape[0] != anc.size:
        raise InputError(f"anchor_positions: expected {anc.size} rows (one per anchor), got {pa.shape[0]}")
    check_finite(pa, "anchor_positions", [system.labels[a] for a in anc])
    out = np.full((system.n, 3), np.nan)
    out[anc] = pa
    return out


def _reference(system, anc, pa, strict: bool) -> Solution | None:
    """Closed-form least squares: the localizability test (and the Huber scale)."""
    try:
        return solve_closed_form(system, anc, pa[anc])
    except NotLocalizableError:
        if strict:
            raise
        raise InputError("huber_threshold: 'auto' needs the least-squares solution, which this system does "
                         "not determine; give a number") from None


def _auto_threshold(rw: sp.spmatrix, reference: Solution) -> float:
    r = np.abs(rw @ reference.positions.reshape(-1))
    mad = 1.4826 * float(np.median(r)) if r.size else 0.0
    return HUBER_EFFICIENCY * mad if mad > 0 else 1.0


def _add_anchor_terms(f: Formulation, sigma: np.ndarray, anc: np.ndarray) -> None:
    n = f.system.n
    v = opt.vec(f.positions)
    for nodes, scale, hard in ((anc[sigma == 0], None, True), (anc[sigma > 0], 1.0 / sigma[sigma > 0], False)):
        if not nodes.size:
            continue
        cols = (np.arange(3)[:, None] * n + nodes[None, :]).ravel()  # coordinate-major order
        target = f.anchor_positions[nodes].T.ravel()
        sel = sp.csr_matrix((np.ones(cols.size), (np.arange(cols.size), cols)), shape=(cols.size, 3 * n))
        if hard:
            f.anchor_constraints = [sel @ v == target]
            f.constraints += f.anchor_constraints
        else:
            s = np.tile(scale, 3)
            f.penalties.append(cp.sum_squares(sp.diags(s) @ sel @ v - s * target))

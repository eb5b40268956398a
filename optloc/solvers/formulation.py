"""The :class:`Formulation` object of the CVXPY layer (see :mod:`optloc.solvers.convex`)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.sparse as sp

from .._utils.checks import choice
from ..exceptions import InputError
from ..system import ConstraintSystem
from . import _convex_options as opt
from ._convex_solve import SOLVERS, run_solver
from ._cvxpy import cp
from .result import Solution

__all__ = ["Formulation", "SOLVER_FORMS"]

#: Objective form each solver gets for the squares loss (robust losses: always "residual").
SOLVER_FORMS = {"clarabel": "quad", "osqp": "residual", "scs": "residual"}


class Formulation:
    """A localization problem as cvxpy objects; built by :func:`~optloc.solvers.convex.formulate`.

    Attributes
    ----------
    positions : cvxpy.Expression
        ``(n, 3)`` positions of every node (row ``i`` is node ``i``; hard
        anchor rows are constants).
    variable : cvxpy.Variable
        ``(n_m, 3)`` positions of the movable nodes :attr:`movable` (free
        nodes and soft anchors, increasing).
    constraints : list of cvxpy.Constraint
        Every constraint of the problem (options, user additions).
    penalties : list of cvxpy.Expression
        Terms added to the loss (soft anchors, user additions).
    loss, huber_threshold : str, float or None
        The loss on the whitened constraint residuals.
    free, hard_anchors, soft_anchors, movable : numpy.ndarray
        Node indices.
    reference : Solution or None
        The closed-form least-squares solution computed by the localizability check.
    formulation_time : float
        Seconds spent in :func:`formulate`.
    """

    def __init__(self, system: ConstraintSystem, rw_cm: sp.csc_matrix, loss: str, free: np.ndarray,
                 hard: np.ndarray, soft: np.ndarray, anchor_positions: np.ndarray) -> None:
        n = system.n
        self.system = system
        self.loss = loss
        self.huber_threshold: float | None = None
        self.free, self.hard_anchors, self.soft_anchors = free, hard, soft
        self.anchor_positions = anchor_positions  # (n, 3), NaN off the anchors
        movable = np.ones(n, bool)
        movable[hard] = False
        self.movable = np.flatnonzero(movable)
        if not self.movable.size:
            raise InputError("anchors: every node is a hard anchor; there is nothing to locate")
        self.variable = cp.Variable((self.movable.size, 3), name="positions")
        fixed = np.zeros((n, 3))
        fixed[hard] = anchor_positions[hard]
        embed = sp.csr_matrix((np.ones(self.movable.size), (self.movable, np.arange(self.movable.size))),
                              shape=(n, self.movable.size))
        self.positions = embed @ self.variable + fixed
        self._mov_cols = (np.arange(3)[:, None] * n + self.movable[None, :]).ravel()
        self._fix_cols = (np.arange(3)[:, None] * n + hard[None, :]).ravel()
        self._fix_vals = fixed[hard].T.ravel()
        self.constraints: list = []
        self.penalties: list = []
        self.reference: Solution | None = None
        self.formulation_time = 0.0
        self._rw_cm = rw_cm.tocsc()  # whitened R, coordinate-major columns
        self._quad = None
        self._problems: dict = {}

    def lin(self, a: sp.spmatrix) -> cp.Expression:
        """``a @ vec(P)`` (``vec`` column-major, ``3 n`` columns) as an affine expression of the variable."""
        a = sp.csc_matrix(a)
        out = a[:, self._mov_cols] @ opt.vec(self.variable)
        return out + a[:, self._fix_cols] @ self._fix_vals if self._fix_cols.size else out

    def __repr__(self) -> str:
        return (f"Formulation(n={self.system.n}, free={self.free.size}, loss={self.loss!r}, "
                f"constraints={len(self.constraints)}, penalties={len(self.penalties)})")

    # ------------------------------------------------------------ building
    def add_constraints(self, *constraints: cp.Constraint) -> Formulation:
        """Add cvxpy constraints (on :attr:`positions` or anything else); returns ``self``.

        Examples
        --------
        >>> from optloc import ConstraintBatch, ConstraintSystem
        >>> from optloc.solvers.convex import formulate
        >>> s = ConstraintSystem([ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])], 3)
        >>> f = formulate(s.anchored([0, 2], [[0, 0, 0], [2, 4, 6]]), check_localizable=False)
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
        if form == "quad":
            if self.loss != "squares":
                raise InputError(f"form: 'quad' exists for the squares loss only, got loss {self.loss!r}")
            if self._quad is None:
                rm = self._rw_cm[:, self._mov_cols]
                b = self._rw_cm[:, self._fix_cols] @ self._fix_vals if self._fix_cols.size else np.zeros(rm.shape[0])
                self._quad = ((rm.T @ rm).tocsc(), rm.T @ b, float(b @ b))
            m, q, c = self._quad
            v = opt.vec(self.variable)
            return cp.quad_form(v, cp.psd_wrap(m)) + 2.0 * (q @ v) + c
        r = self.lin(self._rw_cm)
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
              verbose: bool = False, **solver_options: Any) -> Solution:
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
            Passed to the solver, over :data:`DEFAULT_SOLVER_OPTIONS` (and, for
            the quad form, ``QUAD_FORM_OPTIONS`` of ``_convex_solve``).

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
        form = SOLVER_FORMS[solver] if self.loss == "squares" else "residual"
        t0 = time.perf_counter()
        status, stats = run_solver(prob, solver, form=form, warm_start=warm_start,
                                   accept_inaccurate=accept_inaccurate, verbose=verbose, options=solver_options)
        elapsed = time.perf_counter() - t0
        p = np.asarray(self.positions.value, float)
        res = float(np.linalg.norm(self.system.residuals(p))) if self.system.n_rows else 0.0
        info = dict(stats, formulation_time=self.formulation_time, loss=self.loss,
                    huber_threshold=self.huber_threshold, form=form)
        return Solution(positions=p, free=self.free, labels=self.system.labels, method=f"cvxpy:{solver}",
                        status=status, residual_norm=res, solve_time=elapsed,
                        iterations=int(stats.get("iterations") or 0), stop_reason=stats["cvxpy_status"], info=info)

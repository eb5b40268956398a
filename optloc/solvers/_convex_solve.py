"""Solver dispatch for the CVXPY formulation: options, capability check, status mapping."""

from __future__ import annotations

import numbers
import warnings

import numpy as np

from ..exceptions import ConvergenceError, InputError, SolverError
from ._cvxpy import cp
from .result import INACCURATE, OPTIMAL

__all__ = ["SOLVERS", "DEFAULT_SOLVER_OPTIONS", "QUAD_FORM_OPTIONS", "CONE_SOLVERS", "run_solver"]

#: Back-ends in order of preference (the first is the default).
SOLVERS = ("clarabel", "osqp", "scs")
#: Those that accept second-order cones (range limits, user cones).
CONE_SOLVERS = ("clarabel", "scs")
_CVXPY_NAME = {"clarabel": cp.CLARABEL, "osqp": cp.OSQP, "scs": cp.SCS}

#: Defaults under the user's options.  Position error is about the condition
#: number of the problem times the solver tolerance, so the first-order
#: solvers get tolerances far below their own defaults (1e-3 .. 1e-5) and
#: OSQP polishes (an exact solve on the active set).  With them every bundled
#: problem and the random networks of ``tests/test_convex.py`` agree with the
#: closed form to 1e-6 relative (see ``benchmarks/RESULTS.md`` for the cost).
DEFAULT_SOLVER_OPTIONS: dict[str, dict] = {
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "max_iter": 200},
    "osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 100_000, "polishing": True,
             "polish_refine_iter": 10},
    "scs": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 100_000},
}

#: Extra defaults for the "quad" objective form.  Clarabel adds
#: ``static_regularization_constant`` to the diagonal of its KKT matrix, i.e.
#: to ``M_ff``; at its default 1e-8 the 10^4-node benchmark (cond(M_ff) 2e7)
#: was off by 3.7e-6 relative, at 1e-12 by 4.6e-10 (and 2x faster).  The
#: residual form keeps the default: there 1e-12 broke the Huber/L1 solves.
QUAD_FORM_OPTIONS: dict[str, dict] = {"clarabel": {"static_regularization_constant": 1e-12}}

_FAILED = {
    cp.INFEASIBLE: "infeasible: the constraints (anchors, bounds, known coordinates, planes, range limits, "
                   "user constraints) cannot all hold",
    cp.INFEASIBLE_INACCURATE: "probably infeasible (inaccurate certificate): the constraints cannot all hold",
    cp.UNBOUNDED: "unbounded: the objective decreases without limit (a user penalty that is not bounded below?)",
    cp.UNBOUNDED_INACCURATE: "probably unbounded (inaccurate certificate)",
    cp.OPTIMAL_INACCURATE: "optimal_inaccurate: the solver stopped before reaching its tolerances "
                           "(pass accept_inaccurate=True to take the answer, or loosen the tolerances)",
}


def check_options(solver: str, options: dict, form: str = "residual") -> dict:
    """Defaults (for ``form``) overlaid by ``options``; numeric values must be finite."""
    for key, value in options.items():
        if isinstance(value, numbers.Number) and not isinstance(value, bool) and not np.isfinite(value):
            raise InputError(f"solver option {key!r}: expected a finite number, got {value!r}")
    extra = QUAD_FORM_OPTIONS.get(solver, {}) if form == "quad" else {}
    opts = {**DEFAULT_SOLVER_OPTIONS[solver], **extra, **options}
    if solver == "osqp" and _osqp_major() < 1:  # OSQP 0.6 spells the polishing options differently
        opts = {_OSQP_06_NAMES.get(k, k): v for k, v in opts.items()}
    return opts


_OSQP_06_NAMES = {"polishing": "polish", "polish_refine_iter": "polish_refine_iter"}


def _osqp_major() -> int:
    import osqp

    return int(osqp.__version__.split(".")[0])


def run_solver(prob: cp.Problem, solver: str, *, form: str, warm_start: bool, accept_inaccurate: bool,
               verbose: bool, options: dict) -> tuple[str, dict]:
    """Solve ``prob`` (objective in ``form``); returns the optloc status and solver statistics."""
    opts = check_options(solver, options, form)
    if solver not in CONE_SOLVERS and not prob.is_qp():
        raise InputError(f"solver {solver!r} accepts only quadratic programs; this problem has cones "
                         f"(range limits or user constraints): use one of {list(CONE_SOLVERS)}")
    try:
        with warnings.catch_warnings():  # an inaccurate status becomes our own error or status below
            warnings.filterwarnings("ignore", message="Solution may be inaccurate", category=UserWarning)
            prob.solve(solver=_CVXPY_NAME[solver], warm_start=warm_start, verbose=verbose, **opts)
    except cp.error.SolverError as exc:
        raise SolverError(f"{solver} failed: {exc}") from exc
    except (TypeError, AttributeError) as exc:  # unknown option names end here
        raise InputError(f"solver options for {solver!r}: {exc}") from exc
    status = prob.status
    stats = prob.solver_stats
    out = {
        "cvxpy_status": status,
        "objective": prob.value,
        "compile_time": prob.compilation_time,
        "solver_time": stats.solve_time,
        "setup_time": stats.setup_time,
        "iterations": stats.num_iters,
        "solver_options": opts,
    }
    if status == cp.OPTIMAL:
        return OPTIMAL, out
    if status == cp.OPTIMAL_INACCURATE and accept_inaccurate:
        return INACCURATE, out
    if status == cp.USER_LIMIT:
        raise ConvergenceError(f"{solver}: iteration or time limit reached before the tolerances "
                               f"(options {opts}); pass solver_options= with a higher limit or looser tolerances")
    raise SolverError(f"{solver}: {_FAILED.get(status, status)}")

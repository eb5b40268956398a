"""Solvers; every one returns :class:`Solution`."""

from .closed_form import solve_closed_form
from .convex import Formulation, formulate, solve_cvxpy
from .result import STATUSES, Solution

__all__ = ["Solution", "STATUSES", "solve_closed_form", "formulate", "solve_cvxpy", "Formulation"]

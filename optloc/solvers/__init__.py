"""Solvers; every one returns :class:`Solution`."""

from .closed_form import solve_closed_form
from .result import STATUSES, Solution

__all__ = ["Solution", "STATUSES", "solve_closed_form"]

"""Solvers; every one takes an :class:`~optloc.system.AnchoredSystem` first and returns :class:`Solution`.

Names are imported on first use: the CVXPY layer (:func:`formulate`,
:func:`solve_cvxpy`, :class:`Formulation`) only when it is used, so ``import
optloc`` and the closed form do not pay for importing cvxpy.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .._utils.lazy import attach

__all__ = ["Solution", "STATUSES", "NOT_CONVERGED", "solve_closed_form", "localize_partial", "solve_masked",
           "solve_weighted", "formulate", "solve_cvxpy", "Formulation"]

__getattr__, __dir__ = attach(__name__, {
    "Solution": "optloc.solvers.result",
    "STATUSES": "optloc.solvers.result",
    "NOT_CONVERGED": "optloc.solvers.result",
    "solve_closed_form": "optloc.solvers.closed_form",
    "localize_partial": "optloc.solvers.partial",
    "solve_masked": "optloc.solvers.partial",
    "solve_weighted": "optloc.solvers.weighted",
    "formulate": "optloc.solvers.convex",
    "solve_cvxpy": "optloc.solvers.convex",
    "Formulation": "optloc.solvers.formulation",
})

if TYPE_CHECKING:
    from .closed_form import solve_closed_form
    from .convex import formulate, solve_cvxpy
    from .formulation import Formulation
    from .partial import localize_partial, solve_masked
    from .result import NOT_CONVERGED, STATUSES, Solution
    from .weighted import solve_weighted

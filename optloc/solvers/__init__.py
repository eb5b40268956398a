"""Solvers; every one returns :class:`Solution` and takes an :class:`~optloc.system.AnchoredSystem` first.

The CVXPY layer (:func:`formulate`, :func:`solve_cvxpy`, :class:`Formulation`)
is imported on first use, so ``import optloc`` and the closed form do not pay
for importing cvxpy.
"""

from __future__ import annotations

from importlib import import_module

from .closed_form import solve_closed_form
from .partial import localize_partial
from .result import NOT_CONVERGED, STATUSES, Solution

__all__ = ["Solution", "STATUSES", "NOT_CONVERGED", "solve_closed_form", "localize_partial", "formulate",
           "solve_cvxpy", "Formulation"]

#: Names served lazily: name -> module that defines it.
_LAZY = {"formulate": ".convex", "solve_cvxpy": ".convex", "Formulation": ".formulation"}


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))

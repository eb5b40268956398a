"""The one place the CVXPY layer imports cvxpy (imported only when that layer is first used)."""

from __future__ import annotations

try:
    import cvxpy as cp
except ImportError as exc:  # cvxpy is a dependency, but an environment may lack it
    raise ImportError("the CVXPY layer of optloc (formulate, solve_cvxpy) needs cvxpy with Clarabel, OSQP "
                      "and SCS: pip install cvxpy clarabel osqp scs") from exc

__all__ = ["cp"]

"""The result shared by every solver and distributed law."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Solution", "STATUSES", "NOT_CONVERGED", "OPTIMAL", "PARTIAL", "MAX_ITERATIONS", "DIVERGED",
           "INACCURATE"]

#: Every free node located (to the method's tolerance).
OPTIMAL = "optimal"
#: Some free nodes cannot be located; they are NaN and listed in ``Solution.unlocalizable``.
PARTIAL = "partial"
#: An iterative method ran out of iterations before its stopping test held.
MAX_ITERATIONS = "max_iterations"
#: An iterative method diverged (returned only with ``on_divergence="return"``).
DIVERGED = "diverged"
#: A numerical solver reported an inaccurate answer (CVXPY ``optimal_inaccurate``).
INACCURATE = "inaccurate"
STATUSES = (OPTIMAL, PARTIAL, MAX_ITERATIONS, DIVERGED, INACCURATE)
#: Statuses that mean "stopped without a converged answer": no estimate is shown as one.
NOT_CONVERGED = (MAX_ITERATIONS, DIVERGED, INACCURATE)


@dataclass
class Solution:
    """Estimates and diagnostics of one solve.

    Attributes
    ----------
    positions : numpy.ndarray
        ``(n, 3)`` estimates; anchors hold their given positions, nodes that
        could not be located hold NaN.
    free : numpy.ndarray
        Indices of the free nodes.
    labels : list
        Node labels.
    method : str
        Which solver produced it.
    status : str
        One of :data:`STATUSES`.
    residual_norm : float
        ``||R p||`` at the estimate.
    solve_time : float
        Wall-clock seconds.
    iterations : int
        Iterations (0 for direct methods).
    stop_reason : str
        Why the method stopped.
    unlocalizable : list
        Labels of free nodes left unlocated (partial solves).
    info : dict
        Method-specific figures (ordering, fill, condition estimates...).
    history : list or None
        Per-iteration estimates for iterative methods.
    """

    positions: np.ndarray
    free: np.ndarray
    labels: list
    method: str
    status: str = OPTIMAL
    residual_norm: float = float("nan")
    solve_time: float = 0.0
    iterations: int = 0
    stop_reason: str = ""
    unlocalizable: list = field(default_factory=list)
    info: dict = field(default_factory=dict)
    history: list | None = None

    def estimates(self) -> dict:
        """Free-node estimates as ``{label: (3,) array}`` (located nodes only)."""
        out = {}
        for i in self.free.tolist():
            if np.isfinite(self.positions[i]).all():
                out[self.labels[i]] = self.positions[i]
        return out

    def errors(self, truth: np.ndarray) -> np.ndarray:
        """Euclidean error per free node against ``truth`` (NaN where unknown)."""
        d = self.positions[self.free] - np.asarray(truth, float)[self.free]
        return np.linalg.norm(d, axis=1)

    def rmse(self, truth: np.ndarray) -> float | None:
        """Root mean squared Euclidean error over located free nodes with known truth."""
        err = self.errors(truth)
        err = err[np.isfinite(err)]
        return float(np.sqrt(np.mean(err**2))) if err.size else None

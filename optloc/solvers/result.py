"""The result shared by every solver and distributed law."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Solution", "STATUSES", "NOT_CONVERGED", "OPTIMAL", "PARTIAL", "MAX_ITERATIONS", "DIVERGED",
           "INACCURATE"]

#: Every free node located: direct methods exactly (to rounding); iterative methods when
#: :attr:`Solution.error_bound` is at most their ``tolerance``.
OPTIMAL = "optimal"
#: Some free nodes cannot be located; they are NaN and listed in ``Solution.unlocalizable``.
PARTIAL = "partial"
#: An iterative method ran out of iterations (or time) before its error bound fell below ``tolerance``.
MAX_ITERATIONS = "max_iterations"
#: An iterative method diverged (returned only with ``on_divergence="return"``).
DIVERGED = "diverged"
#: A numerical solver reported an inaccurate answer (CVXPY ``optimal_inaccurate``), or an
#: iterative method's own stopping test held while its error bound was still above ``tolerance``.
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
    error_bound : float
        Iterative methods: a conservative estimate of the distance to the
        exact minimizer ``x*`` of the method's problem, relative to the
        anchors' extent (the diagonal of their bounding box):
        ``||M_ff x + M_fa p_a||_F / (lambda_lower extent) >= ||x - x*||_F / extent``
        with ``lambda_lower`` a certified lower bound on ``lambda_min(M_ff)``
        (:mod:`optloc.distributed.spectral`).  It bounds every node's error
        and the RMSE against ``x*`` (not against the truth: under noise ``x*``
        is the least-squares estimate).  ``tolerance`` is on this measure and
        status ``"optimal"`` means ``error_bound <= tolerance``.  NaN for the
        direct methods (closed form, CVXPY, sequential).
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
    error_bound: float = float("nan")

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

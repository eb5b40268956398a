"""Neighbour-only consensus ADMM on the constraints ``sum_j W_j p_j = 0``.

The cost ``J(p) = sum_c ||sum_j W_cj p_j||^2`` splits over constraints.  The
owner of constraint ``c`` keeps a local copy ``z_cj`` of every free position
the constraint touches (anchors are fixed data ``b_c = sum_{j anchor} W_cj p_j``)
and a scaled dual ``u_cj``; node ``j`` keeps its estimate ``x_j``
(Boyd et al. 2011, section 7.1, global consensus with local variables):

* owner:  ``z_c = argmin ||A_c z + b_c||^2 + rho/2 ||z - (x_c - u_c)||^2``,
  a small dense solve factored once per constraint by the Woodbury identity,
  ``z = (q - A^T S^{-1} A q) / rho`` with ``q = rho (x_c - u_c) - 2 A^T b_c``
  and the ``r x r`` matrix ``S = rho/2 I + A A^T`` (for scalar weights ``S``
  is ``(rho/2 + |w|^2) I``); vectorized over all constraints of equal
  ``(k, r)`` (:class:`~optloc.distributed.blocks.ConstraintBlock`);
* node:   ``x_j = mean over its constraints of (z_cj + u_cj)`` (what owners send);
* owner:  ``u_c += z_c - x_c``.

Stops, as every iterative method (:mod:`optloc.distributed.base`), when the
error bound ``||M_ff x + M_fa p_a|| / (lambda_lower extent)`` at the node
estimates ``x`` is at most ``tolerance``: Boyd's primal and dual residual
test (section 3.3) says when the iteration has settled, not how far ``x`` is
from the minimizer (at a loose tolerance it stopped 10 % of the extent away on
fang2020 Fig. 5).  The primal residual ``||z - x||`` and dual residual
``rho ||x^{k+1} - x^k||`` (weighted by copies) still drive residual
balancing and are reported (``info["primal"]``, ``info["dual"]``).  The
fixed point is the minimizer of ``J``, the closed form.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike

from ..exceptions import InputError
from ..solvers.closed_form import solve_closed_form
from ..solvers.result import Solution
from ..system import AnchoredSystem
from .base import DEFAULT_TOLERANCE, Cost, IterativeMethod
from .blocks import ConstraintBlock

__all__ = ["ADMM", "solve_admm", "default_rho", "RHO_SCALE"]

#: Default penalty: ``rho = RHO_SCALE * median_c ||A_c||_F^2 / k_c``, the mean
#: squared block norm of a constraint, which makes ADMM invariant to scaling
#: the weights; the factor 0.3 was best or near best on the bundled problems
#: (iterations to tolerance 1e-9 at 0.1, 0.3, 1, 3, 10 times the scale).
RHO_SCALE = 0.3


class ADMM(IterativeMethod):
    """Consensus ADMM (see module docstring); use :func:`solve_admm`.

    Extra parameters: ``rho`` (None: the default above), ``adaptive``
    (residual balancing, Boyd (3.13): multiply ``rho`` by ``tau`` when the
    primal residual exceeds ``mu`` times the dual one, divide in the opposite
    case, during the first ``adapt_iterations`` iterations); the
    rest are :class:`~optloc.distributed.base.IterativeMethod`'s.
    """

    method = "admm"
    exact_measure = True  # step() evaluates the gradient at the new node estimates

    def __init__(self, anchored: AnchoredSystem, *, rho: float | None = None, adaptive: bool = False,
                 mu: float = 10.0, tau: float = 2.0, adapt_iterations: int = 1000, **options: Any) -> None:
        super().__init__(anchored, **options)
        system = anchored.system
        if rho is not None and not rho > 0:
            raise InputError(f"rho: expected a positive penalty, got {rho}")
        if not (mu > 1 and tau > 1):
            raise InputError(f"mu, tau: expected numbers above 1, got mu={mu}, tau={tau}")
        self.adaptive, self.mu, self.tau, self.adapt_iterations = bool(adaptive), mu, tau, int(adapt_iterations)
        fidx = np.full(system.n, -1)
        fidx[self.part.free] = np.arange(self.part.free.size)
        pa_full = np.zeros((system.n, 3))
        pa_full[self.part.anchors] = self.pa
        self.blocks = [ConstraintBlock(b, fidx, pa_full) for b in system.batches]
        # one flat array of (constraint, member) slots; anchor slots point at a zero row
        nf = self.part.free.size
        fi = np.concatenate([bt.fi.ravel() for bt in self.blocks]) if self.blocks else np.zeros(0, int)
        self.slot_free = fi >= 0
        self.slots = np.where(self.slot_free, fi, nf)
        self.bounds = np.cumsum([0] + [bt.fi.size for bt in self.blocks])
        cols = np.flatnonzero(self.slot_free)
        self.gather = sp.csr_matrix((np.ones(cols.size), (fi[cols], cols)), shape=(nf, fi.size))
        self.copies = np.asarray(self.gather.sum(axis=1)).ravel()
        self.rho = default_rho(self.blocks) if rho is None else float(rho)

    def step_cost(self) -> Cost:
        return self.structure.owner_exchange_cost()

    def start(self, x0: np.ndarray) -> None:
        self.x = x0
        for bt in self.blocks:
            bt.factor(self.rho)
        self.u = np.zeros((self.slots.size, 3))
        self.z = np.zeros_like(self.u)
        self.info.update(rho_initial=self.rho, rho_changes=0)

    def _at_slots(self, x: np.ndarray) -> np.ndarray:
        return np.concatenate([x, np.zeros((1, 3))])[self.slots]

    def step(self) -> float:
        v = self._at_slots(self.x) - self.u
        for bt, lo, hi in zip(self.blocks, self.bounds[:-1], self.bounds[1:]):
            self.z[lo:hi] = bt.prox(v[lo:hi].reshape(bt.fi.shape + (3,)), self.rho).reshape(-1, 3)
        z = self.z
        x_new = (self.gather @ (z + self.u)) / self.copies[:, None]
        xs_new = self._at_slots(x_new)  # anchor slots stay 0 in z, u and xs
        self.u += z - xs_new
        primal = _norm(z - xs_new)
        dual = self.rho * np.sqrt(np.einsum("i,ij,ij->", self.copies, x_new - self.x, x_new - self.x))
        self.x = x_new
        self._balance(primal, dual)
        self.info.update(primal=primal, dual=dual)
        return self.error_bound(x_new)

    def _balance(self, primal: float, dual: float) -> None:
        if not self.adaptive or self.info["rho_changes"] >= self.adapt_iterations:
            return
        if primal > self.mu * dual:
            factor = self.tau
        elif dual > self.mu * primal:
            factor = 1.0 / self.tau
        else:
            return
        self.rho *= factor
        self.u /= factor  # scaled dual u = y / rho
        for bt in self.blocks:
            bt.factor(self.rho)
        self.info["rho_changes"] += 1

    def default_budget(self, bound0: float) -> int:
        return 100_000

    def estimate(self) -> np.ndarray:
        return self.x


def default_rho(blocks: Sequence[ConstraintBlock]) -> float:
    """``RHO_SCALE`` times the median over constraints of the mean squared free block norm."""
    scales = np.concatenate([bt.scale() for bt in blocks]) if blocks else np.ones(1)
    return RHO_SCALE * float(np.median(scales))


def _norm(a: np.ndarray) -> float:
    return float(np.sqrt(np.einsum("ij,ij->", a, a)))


def solve_admm(anchored: AnchoredSystem, *, rho: float | None = None, adaptive: bool = False,
               tolerance: float = DEFAULT_TOLERANCE, max_iterations: int = 100_000, check: bool = False,
               initial: ArrayLike | None = None, **options: Any) -> Solution:
    """Locate the free nodes by neighbour-only consensus ADMM.

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints, anchors and anchor positions (any constraints:
        scalar or block, mixed).
    rho : float, optional
        Penalty; default ``RHO_SCALE`` times the median mean squared block
        norm of the constraints.
    adaptive : bool
        Residual balancing (Boyd et al. 2011, (3.13)), ``mu=10, tau=2``.
    tolerance : float
        On the relative error bound ``||M_ff x + M_fa p_a|| / (lambda_lower
        extent)`` (:mod:`optloc.distributed.base`).
    max_iterations : int
    check : bool
        Refuse a non-localizable system first by the closed form's verdict
        (a centralized factorization, so off by default: the method itself
        is neighbour-only).  Without it a singular ``M_ff`` is still refused
        (``NotLocalizableError``) by the spectral computation behind the
        error bound, which names only the free nodes in no constraint.
    initial : array_like, optional
        ``(n, 3)`` or ``(n_f, 3)`` start (default zeros).
    **options
        ``mu, tau, adapt_iterations`` and the
        :class:`~optloc.distributed.base.IterativeMethod` options
        (``truth, history_every, edges, on_divergence, callback``...).

    Returns
    -------
    Solution
        ``error_bound`` (status ``"optimal"`` when at most ``tolerance``);
        ``info`` holds messages, rounds (two per iteration), errors, ``rho``,
        the last ``primal`` and ``dual`` residuals.

    Raises
    ------
    NotLocalizableError
        When ``M_ff`` is singular (nodes named only with ``check``).

    References
    ----------
    Boyd, Parikh, Chu, Peleato, Eckstein (2011), Distributed optimization and
    statistical learning via ADMM, (3.12)-(3.13), (7.6).  The cost is
    fang2020-mixed-measurements (39).

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> from optloc.system import ConstraintSystem
    >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    >>> sol = solve_admm(ConstraintSystem([b], 3).anchored([0, 2], [[0, 0, 0], [2, 4, 6]]))
    >>> sol.status, np.round(sol.positions[1], 6).tolist(), sol.info["rounds_per_step"]
    ('optimal', [1.0, 2.0, 3.0], 2)
    """
    if check:
        solve_closed_form(anchored)  # raises NotLocalizableError, naming the nodes
    method = ADMM(anchored, rho=rho, adaptive=adaptive, tolerance=tolerance, max_iterations=max_iterations,
                  check=check, **options)
    sol = method.solve(initial)
    sol.info["rho"] = method.rho
    return sol

"""Primal-dual iteration of wu-gravity-relative-position, with its step from max-consensus.

With ``H^ = Sigma^{-1/2} H`` (the constraint rows of the free nodes, already
scaled by ``1 / sqrt(sigma_i)`` by the gravity builder) and the auxiliary
``zeta`` (one value per constraint row, held by the constraint's owner):

    zeta(t+1) = H^ p(t) + B^ p_a
    p(t+1)    = p(t) - eps H^* zeta(t)

where ``H^*`` is the **conjugate** transpose.  The complex weight
``w = a + b i`` of an x-y constraint acts on ``x + i y`` as the real block
``[[a, -b], [b, a]]``, whose real transpose is the block of ``conj(w)``, so
the real embedding used here is automatically the conjugate transpose.  The
printed ``H^T`` (sections 3.4, 4.4 and, without any transpose, 4.3) is a
slip: for complex weights ``H^T H`` is not Hermitian, and the iteration can
diverge inside the printed step bound (``tests/test_laws.py``).  Other slips:
``H^ = Sigma^{1/2} B`` should read ``Sigma^{-1/2} H``; the node-level update
``zeta_i = sum_j w_ij p_j / sqrt(sigma_i)`` drops node ``i``'s own term
(``sum_j w_ij (p_j - p_i)``); and ``1 / sqrt(sigma_i)`` in the position update
belongs to the sending row ``k``; the characteristic equation of Appendix 1
is ``lambda^2 - lambda + eps gamma = 0`` (printed ``+ lambda``; the roots
given are those of the right one).

The eigenvalue analysis of Appendix 1 holds for this delayed form: the
error map has eigenvalues ``(1 +- sqrt(1 - 4 eps gamma)) / 2`` for the
eigenvalues ``gamma`` of ``Phi = H^* H``, so it converges iff
``0 < eps < 1 / lambda_max(Phi)`` -- half the plain gradient bound, the price
of updating ``p`` and ``zeta`` in the same round.  ``lambda_max(Phi) <=
||H^||_1 ||H^||_inf``; each node knows its row sums (owners) or column sums
(after one message from each owner) and a max-consensus spreads the maxima.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike

from .._utils.checks import positive
from ..exceptions import InputError
from ..solvers.result import Solution
from ..system import AnchoredSystem, ConstraintSystem
from ._schedules import LocalGradient, refuse_divergent
from .base import Cost, IterativeMethod, NeighbourStructure, rate_budget
from .spectral import SpectralBounds, checked_bounds

__all__ = ["primal_dual", "max_consensus", "step_bound_by_consensus", "PrimalDual"]


class PrimalDual(IterativeMethod):
    """The delayed primal-dual iteration; ``eps`` per free node (constant on components).

    ``step`` returns the bound at the previous estimate (the gradient it has
    is one step old); the base verifies it at the current one.  Default
    budget: :func:`~optloc.distributed.base.rate_budget` of ``info["rate"]``.
    """

    method = "primal_dual"

    def __init__(self, anchored: AnchoredSystem, *, eps: np.ndarray, **options: Any) -> None:
        super().__init__(anchored, **options)
        self.eps = np.asarray(eps, float).reshape(-1, 1)
        self.op = LocalGradient(anchored)

    def start(self, x0: np.ndarray) -> None:
        self.x = x0
        self.g = self.op.adjoint(*self.op.residuals(x0))  # H^* zeta(0) with zeta(0) = H^ p(0) + B^ p_a

    def step(self) -> float:
        zeta = self.op.residuals(self.x)      # zeta(t+1) from p(t)
        self.x = self.x - self.eps * self.g   # p(t+1) from zeta(t)
        self.g = self.op.adjoint(*zeta)
        return self.relative_bound(float(np.linalg.norm(self.g)))

    def default_budget(self, bound0: float) -> int:
        return rate_budget(self.info.get("rate", 1.0), bound0, self.tolerance)

    def step_cost(self) -> Cost:
        # p(t+1) and zeta(t+1) depend only on time-t values: both go out in one round
        return Cost(self.structure.owner_exchange_cost().messages, 1)

    def estimate(self) -> np.ndarray:
        return self.x


def max_consensus(adjacency: sp.spmatrix, values: ArrayLike) -> tuple[np.ndarray, int]:
    """Synchronous max-consensus: every node takes the max over itself and its neighbours.

    Returns the final values (the maximum of each connected component) and
    the rounds until no value changes (a node that knows a bound on the
    diameter stops after that many rounds).

    Examples
    --------
    >>> path = sp.diags([np.ones(3), np.ones(3)], [-1, 1], shape=(4, 4))
    >>> vals, rounds = max_consensus(path, np.array([5.0, 1.0, 2.0, 3.0]))
    >>> vals.tolist(), rounds
    ([5.0, 5.0, 5.0, 5.0], 3)
    """
    a = sp.csr_matrix(adjacency)
    x = np.array(values, float)
    rounds = 0
    has = np.diff(a.indptr) > 0
    starts = a.indptr[:-1][has]
    while True:
        nb = np.full_like(x, -np.inf)
        if a.nnz:
            nb[has] = np.maximum.reduceat(x[a.indices], starts)
        new = np.maximum(x, nb)
        if np.array_equal(new, x):
            return x, rounds
        x, rounds = new, rounds + 1


def step_bound_by_consensus(anchored: AnchoredSystem, *, structure: NeighbourStructure | None = None
                            ) -> tuple[np.ndarray, Cost, dict]:
    """``1 / (||H^||_1 ||H^||_inf)`` per free node, by max-consensus, and its cost.

    Row sums of ``|H^|`` are known to the constraints' owners, column sums to
    the free nodes after one message from each owner of a constraint they
    are in; both maxima then spread in the same messages.  Components of the
    neighbour graph get their own bound (their blocks of ``H^`` are decoupled).

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints and anchors (positions are not read).
    structure : NeighbourStructure, optional
        Of ``anchored`` (default: built here, without extra edges).

    Returns
    -------
    tuple
        ``(bound per free node, Cost, figures)``.
    """
    system, part = anchored.system, anchored.partition
    s = structure if structure is not None else NeighbourStructure(anchored)
    fc = (3 * part.free[:, None] + np.arange(3)).ravel()
    h = abs(system.R.tocsc()[:, fc]).tocsr()
    row_owner = _row_owner(system, s)
    row_sum = np.asarray(h.sum(axis=1)).ravel()
    col_sum = np.asarray(h.sum(axis=0)).ravel()
    rows_at = np.zeros(system.n)
    np.maximum.at(rows_at, row_owner, row_sum)
    cols_at = np.zeros(system.n)
    np.maximum.at(cols_at, np.repeat(part.free, 3), col_sum)
    r, rounds_r = max_consensus(s.adjacency, rows_at)
    c, rounds_c = max_consensus(s.adjacency, cols_at)
    rounds = max(rounds_r, rounds_c)
    # one round: owners send |entries| of a column to its free node (owner != node)
    inc = s.incidence @ sp.diags((~s.anchor_mask).astype(float))
    own = sp.csr_matrix((np.ones(s.n_constraints), (np.arange(s.n_constraints), s.owner)),
                        shape=(s.n_constraints, s.n))
    pairs = (own.T @ inc).tocsr()
    pairs.setdiag(0)
    pairs.eliminate_zeros()
    cost = Cost(int(pairs.nnz) + rounds * int(s.adjacency.nnz), 1 + rounds)
    with np.errstate(divide="ignore"):
        bound = 1.0 / (r * c)
    figures = {"norm_1": float(c.max(initial=0.0)), "norm_inf": float(r.max(initial=0.0)),
               "consensus_rounds": rounds, "consensus_messages": cost.messages}
    return bound[part.free], cost, figures


def primal_dual(anchored: AnchoredSystem, *, epsilon: float | None = None, fraction: float = 0.99,
                force: bool = False, bounds: SpectralBounds | None = None, check: bool = False,
                initial: ArrayLike | None = None, **options: Any) -> Solution:
    """wu's primal-dual localization with the step found by max-consensus.

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints, anchors and anchor positions.  Any constraints
        (gravity x-y / z, displacement, tetrahedral); rows are used as given
        (the gravity builder has scaled them by ``1 / sqrt(sigma_i)``).
    epsilon : float, optional
        Step; default ``fraction / (||H^||_1 ||H^||_inf)`` per connected
        component, found by simulated max-consensus (its messages and rounds
        are counted).  A given step must satisfy ``epsilon < 1 / lambda_max(Phi)``.
    fraction : float
        Fraction of the consensus bound used by default (the bound is strict).
    force : bool
        Run a given ``epsilon`` at or above ``1 / lambda_max(Phi)`` anyway (with a warning).
    bounds, check, initial, **options
        As in :func:`~optloc.distributed.laws.gradient_descent` (``check``:
        name the unlocalizable free nodes by the closed form's test when
        ``Phi = M_ff`` is singular; off by default).

    Returns
    -------
    Solution
        ``error_bound`` and status as for every iterative method
        (:mod:`optloc.distributed.base`); the default budget is
        :func:`~optloc.distributed.base.rate_budget` of ``rate``.
        ``info`` adds ``epsilon`` (the smallest per-node step), ``norm_1``,
        ``norm_inf``, ``consensus_rounds``, ``consensus_messages``,
        ``lambda_max`` and ``rate`` (the spectral radius of the error map).

    Raises
    ------
    InputError
        ``epsilon >= 1 / lambda_max(Phi)`` without ``force`` (library only: the
        command line does not set ``epsilon``); ``fraction`` outside ``(0, 1]``.
    NotLocalizableError
        ``Phi = M_ff`` singular.

    References
    ----------
    wu-gravity-relative-position sections 3.4, 4.3, 4.4 and Appendix 1.

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> from optloc.system import ConstraintSystem
    >>> w = np.array([[[1.0, -2.0, 0], [2.0, 1.0, 0]], [[-1.0, 2.0, 0], [-2.0, -1.0, 0]]])  # w = 1 + 2i
    >>> z = np.array([[[0, 0, 1.0]], [[0, 0, -1.0]]])
    >>> xy = ConstraintBatch([[1, 0]], blocks=[w], source="gravity_xy", owner=[1])
    >>> zz = ConstraintBatch([[1, 0]], blocks=[z], source="gravity_z", owner=[1])
    >>> sol = primal_dual(ConstraintSystem([xy, zz], 2).anchored([0], [[1.0, 2.0, 3.0]]), tolerance=1e-12)
    >>> sol.positions[1].round(8).tolist(), sol.info["consensus_rounds"]
    ([1.0, 2.0, 3.0], 1)
    """
    anchored.require_positions("primal_dual")
    part = anchored.partition
    if not (0 < fraction <= 1):
        raise InputError(f"fraction: expected a value in (0, 1], got {fraction!r}")
    b = checked_bounds(anchored, bounds=bounds, check=check)
    structure = NeighbourStructure(anchored, edges=options.get("edges"))
    bound, cost, figures = step_bound_by_consensus(anchored, structure=structure)
    if epsilon is None:
        eps = fraction * bound
    else:
        e = positive(epsilon, "epsilon")
        if e * b.lam_max >= 1:
            msg = (f"epsilon = {e:.6g} is at or above 1 / lambda_max(Phi) = {1 / b.lam_max:.6g}; "
                   f"the primal-dual iteration diverges (wu Appendix 1)")
            refuse_divergent(msg, force, stacklevel=2)
        eps = np.full(part.free.size, e)
        cost = Cost(0, 0)
    method = PrimalDual(anchored, eps=eps, spectral=b, **options)
    gamma = b.spectrum_points()
    e0 = float(np.min(eps)) if eps.size else 0.0
    method.info.update(figures, epsilon=e0, lambda_max=b.lam_max, rate=_rate(e0, gamma))
    sol = method.solve(initial)
    # the consensus runs before the iteration: add its cost to the totals
    sol.info["messages"] += cost.messages
    sol.info["rounds"] += cost.rounds
    sol.info["cum_messages"] = [m + cost.messages for m in sol.info["cum_messages"]]
    sol.info["cum_rounds"] = [r + cost.rounds for r in sol.info["cum_rounds"]]
    return sol


def _rate(eps: float, gamma: np.ndarray) -> float:
    """Spectral radius of the error map: largest root modulus of ``l^2 - l + eps gamma``."""
    disc = 1.0 - 4.0 * eps * gamma
    mod = np.where(disc >= 0, (1.0 + np.sqrt(np.abs(disc))) / 2.0, np.sqrt(np.abs(eps * gamma)))
    return float(mod.max())


def _row_owner(system: ConstraintSystem, s: NeighbourStructure) -> np.ndarray:
    """Owner of each row of ``system.R`` (scalar constraints first, three rows each, then blocks)."""
    scal, blk = [], []
    for bt, off in zip(system.batches, s.offset):
        own = s.owner[off:off + bt.m]
        (scal if bt.is_scalar else blk).append(np.repeat(own, 3 if bt.is_scalar else bt.r))
    parts = scal + blk
    return np.concatenate(parts) if parts else np.zeros(0, np.int64)


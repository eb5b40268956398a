"""Neighbour-only conjugate gradients on ``M_ff x = -M_fa p_a``, block-Jacobi preconditioned.

Each step is one neighbour-only product ``M_ff d`` (the exchange of a
gradient step, :meth:`~optloc.distributed.base.NeighbourStructure.product_cost`)
and two global sums (``d^T M_ff d`` for the step length, ``r^T z`` for the
next direction), each a reduction over a spanning tree of the neighbour
graph (:meth:`~optloc.distributed.base.NeighbourStructure.reduction_cost`):
about two diameters of rounds per reduction, counted in ``rounds`` and
reported apart as ``info["reductions"]``.  So CG trades Chebyshev's spectral
estimate (no reductions per step) for needing no spectral bounds at all; its
rounds per step grow with the diameter while Chebyshev's do not.

The preconditioner is known locally: node ``i`` inverts its own 3 x 3
diagonal block of ``M_ff`` (``K_ff[i, i]`` for scalar systems), the block
Jacobi preconditioner.  It makes the method invariant to a rescaling of each
node's unknowns and removes the spread of the diagonal (nodes with many
constraints against few); the condition number that matters is that of
``D^{-1/2} M_ff D^{-1/2}`` (``info["kappa_jacobi"]`` when computed).

References: Hestenes & Stiefel (1952); Saad (2003), Algorithm 9.1 (PCG).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._utils.checks import choice
from ..exceptions import InputError
from ..linalg.products import matmul_columns
from ..solvers.closed_form import solve_closed_form
from ..solvers.result import Solution
from ..system import AnchoredSystem
from .base import DEFAULT_TOLERANCE, IterativeMethod

__all__ = ["ConjugateGradient", "solve_cg", "PRECONDITIONERS", "block_jacobi"]

#: Preconditioners of :func:`solve_cg`.
PRECONDITIONERS = ("block_jacobi", "none")


def block_jacobi(anchored: AnchoredSystem) -> np.ndarray:
    """Per free node, the inverse of its diagonal block of ``M_ff``: ``(n_f, 3, 3)`` (or ``(n_f,)`` scalar).

    Node ``i``'s block is the sum over its constraints of ``W_ci^T W_ci``:
    it knows it without any exchange.

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> from optloc.system import ConstraintSystem
    >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1., -2, 1]])
    >>> block_jacobi(ConstraintSystem([b], 3).anchored([0, 2])).tolist()
    [0.25]
    """
    part = anchored.partition
    if anchored.system.is_scalar:
        d = part.K_ff.diagonal()
        if np.any(d <= 0):
            raise InputError("block_jacobi: a free node with no constraint (zero diagonal)")
        return 1.0 / d
    m = part.M_ff.tocsr()
    n = m.shape[0] // 3
    coo = m.tocoo()
    same = coo.row // 3 == coo.col // 3
    blocks = np.zeros((n, 3, 3))
    np.add.at(blocks, (coo.row[same] // 3, coo.row[same] % 3, coo.col[same] % 3), coo.data[same])
    try:
        return np.linalg.inv(blocks)  # a batch of 3 x 3 blocks, one per free node
    except np.linalg.LinAlgError:
        raise InputError("block_jacobi: a free node's diagonal block of M_ff is singular") from None


class ConjugateGradient(IterativeMethod):
    """Preconditioned conjugate gradients; use :func:`solve_cg`.

    ``step`` returns the error bound of the recursively updated residual;
    when it passes, the base class checks the true residual, and a failed
    check restarts CG from it (one more product).
    """

    method = "cg"

    def __init__(self, anchored: AnchoredSystem, *, preconditioner: str = "block_jacobi", **options: Any) -> None:
        super().__init__(anchored, **options)
        self.preconditioner = choice(preconditioner, "preconditioner", PRECONDITIONERS)
        part = self.part
        if anchored.system.is_scalar:
            k = part.K_ff.tocsr()
            self.op = lambda x: matmul_columns(k, x)
            self.c = -(part.K_fa @ self.pa)
        else:
            m = part.M_ff.tocsr()
            self.op = lambda x: (m @ x.reshape(-1)).reshape(-1, 3)
            self.c = -(part.M_fa @ self.pa.reshape(-1)).reshape(-1, 3)
        if self.preconditioner == "none":
            self.apply = lambda r: r
        else:
            inv = block_jacobi(anchored)
            self.apply = (lambda r: inv[:, None] * r) if inv.ndim == 1 else (lambda r: np.einsum("nij,nj->ni", inv, r))
        self.reduction = self.structure.reduction_cost()

    def start(self, x0: np.ndarray) -> None:
        self.x = x0
        self.info.update(reductions=0, restarts=0, preconditioner=self.preconditioner)
        self._restart()

    def _restart(self) -> None:
        self.r = self.c - self.op(self.x)
        self.z = self.apply(self.r)
        self.d = self.z.copy()
        self.rz = self._dot(self.r, self.z)

    def _dot(self, a: np.ndarray, b: np.ndarray) -> float:
        """A global sum: each node its share, then one reduction (counted)."""
        self.count(self.reduction)
        self.info["reductions"] += 1
        return float(np.vdot(a, b))

    def step(self) -> float:
        q = self.op(self.d)
        dq = self._dot(self.d, q)
        if not dq > 0:  # exactly converged (d = 0) or a matrix that is not positive definite
            return self.relative_bound(float(np.linalg.norm(self.r))) if not np.any(self.d) else float("nan")
        alpha = self.rz / dq
        self.x = self.x + alpha * self.d
        self.r = self.r - alpha * q
        self.z = self.apply(self.r)
        rz = self._dot(self.r, self.z)
        self.d = self.z + (rz / self.rz) * self.d if self.rz > 0 else self.z
        self.rz = rz
        return self.relative_bound(float(np.linalg.norm(self.r)))

    def verification_failed(self) -> None:
        # the recursive residual drifted from the true one: restart from the true residual
        self.count(self.structure.product_cost())
        self.info["restarts"] += 1
        self._restart()

    def default_budget(self, bound0: float) -> int:
        return 1_000_000

    def estimate(self) -> np.ndarray:
        return self.x


def solve_cg(anchored: AnchoredSystem, *, preconditioner: str = "block_jacobi", tolerance: float = DEFAULT_TOLERANCE,
             max_iterations: int = 1_000_000, check: bool = False, initial: ArrayLike | None = None,
             **options: Any) -> Solution:
    """Locate the free nodes by neighbour-only preconditioned conjugate gradients.

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints, anchors and anchor positions.
    preconditioner : {"block_jacobi", "none"}
        Each node's own 3 x 3 block of ``M_ff`` inverted (known locally), or none.
    tolerance : float
        On the relative error bound (:mod:`optloc.distributed.base`),
        verified with the true residual before stopping.
    max_iterations : int
    check : bool
        Refuse a non-localizable system first by the closed form's verdict
        (centralized, so off by default).
    initial : array_like, optional
        ``(n, 3)`` or ``(n_f, 3)`` start (default zeros).
    **options
        :class:`~optloc.distributed.base.IterativeMethod` options.

    Returns
    -------
    Solution
        ``info``: ``messages``, ``rounds`` (reductions included),
        ``reductions`` (global sums: two per step), ``restarts``.

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> from optloc.system import ConstraintSystem
    >>> b = ConstraintBatch([[0, 1, 2], [1, 2, 3]], weights=[[1., -2, 1], [1, -2, 1]])
    >>> sol = solve_cg(ConstraintSystem([b], 4).anchored([0, 3], [[0, 0, 0], [3, 6, 9]]))
    >>> sol.status, sol.iterations, np.round(sol.positions[1:3], 6).tolist()
    ('optimal', 2, [[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]])
    """
    if check:
        solve_closed_form(anchored)  # raises NotLocalizableError, naming the nodes
    method = ConjugateGradient(anchored, preconditioner=preconditioner, tolerance=tolerance,
                               max_iterations=max_iterations, check=check, **options)
    return method.solve(initial)


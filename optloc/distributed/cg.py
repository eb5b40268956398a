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
from .base import DEFAULT_TOLERANCE, Cost, IterativeMethod
from .coarse import DEFAULT_PART_SIZE, DEFAULT_THRESHOLD, CoarseSpace, coarse_space

__all__ = ["ConjugateGradient", "TwoLevelCG", "solve_cg", "PRECONDITIONERS", "block_jacobi"]

#: Preconditioners of :func:`solve_cg`.
PRECONDITIONERS = ("block_jacobi", "none", "two_level")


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


class TwoLevelCG(IterativeMethod):
    """CG with the two-level A-DEF2 preconditioner, one product and one reduction a step; use :func:`solve_cg`.

    Preconditioner (Tang et al. 2009): ``B r = y + Z E^{-1} Z^T (r - M y)``,
    ``y = D^{-1} r`` (block Jacobi), ``Z`` the coarse space
    (:mod:`optloc.distributed.coarse`), ``E = Z^T M Z``; started at
    ``x0 + Z E^{-1} Z^T r0`` as A-DEF2 requires.  The CG recurrences are
    Chronopoulos & Gear's (1989): with ``u = B r`` and ``w = M u``, a step
    needs ``(r, u)`` and ``(w, u)`` only.  Since ``M Z`` is known locally
    (setup), ``w = M y + (M Z) c``, and ``(r, u)``, ``(w, u)`` follow from
    ``Z^T r``, ``Z^T M y``, ``r^T y`` and ``y^T M y``: every global quantity
    of a step is in **one** reduction, after the one product ``M y``.  The
    root of the reduction tree solves with ``E`` (factored at setup) and
    broadcasts ``c`` down the tree, so the coarse solve costs no extra rounds.

    Setup, counted once: the part leaders gather their parts' internal
    constraints and the root gathers ``E`` (two reductions) and each node
    learns its neighbours' rows of ``Z`` for ``M Z`` (one product).
    """

    method = "cg"

    def __init__(self, anchored: AnchoredSystem, *, coarse: CoarseSpace | None = None,
                 part_size: int = DEFAULT_PART_SIZE, threshold: float = DEFAULT_THRESHOLD, **options: Any) -> None:
        super().__init__(anchored, **options)
        part = self.part
        self.scalar = anchored.system.is_scalar
        self.a = (part.K_ff if self.scalar else part.M_ff).tocsr()
        rhs = -(part.K_fa @ self.pa) if self.scalar else -(part.M_fa @ self.pa.reshape(-1))
        self.rhs = self._form(rhs)
        self.cs = coarse if coarse is not None else coarse_space(anchored, part_size=part_size, threshold=threshold)
        inv = block_jacobi(anchored)
        self.smooth = (lambda r: inv[:, None] * r) if inv.ndim == 1 else \
            (lambda r: np.einsum("nij,nj->ni", inv, r.reshape(-1, 3)).reshape(-1, 1))
        self.reduction = self.structure.reduction_cost()

    def _form(self, x: np.ndarray) -> np.ndarray:
        """``(n_f, 3)`` estimate -> ``(unknowns, columns)`` of ``K_ff`` (3 columns) or ``M_ff`` (1)."""
        return np.asarray(x, float).reshape(-1, 3) if self.scalar else np.asarray(x, float).reshape(-1, 1)

    def _reduce(self) -> None:
        self.count(self.reduction)
        self.info["reductions"] += 1

    def start(self, x0: np.ndarray) -> None:
        cs = self.cs
        self.info.update(reductions=0, restarts=0, preconditioner="two_level", coarse_dim=cs.dim,
                         parts=cs.n_parts)
        self.count(self.structure.product_cost())  # each node learns its neighbours' rows of Z
        for _ in range(2):  # part leaders gather their constraints; the root gathers E
            self._reduce()
        self.x = self._form(x0)
        self._restart()

    def _restart(self) -> None:
        self.count(self.structure.product_cost())
        r = self.rhs - matmul_columns(self.a, self.x)
        self._reduce()
        c = self.cs.solve(self.cs.basis.T @ r)
        self.x = self.x + self.cs.basis @ c
        self.r = r - self.cs.product @ c
        self.first = True
        self._precondition()

    def _precondition(self) -> None:
        """``u = B r``, ``w = M u`` and the two CG inner products: one product and one reduction (counted)."""
        cs, r = self.cs, self.r
        y = self.smooth(r)
        my = matmul_columns(self.a, y)
        self.count(self.structure.product_cost())
        self._reduce()  # Z^T r, Z^T M y, r^T y, y^T M y summed together
        ztr, ztmy = cs.basis.T @ r, cs.basis.T @ my
        g = ztr - ztmy
        c = cs.solve(g)
        self.u = y + cs.basis @ c
        self.w = my + cs.product @ c
        self.gamma = float(np.vdot(r, y) + np.vdot(ztr, c))
        self.delta = float(np.vdot(my, y) + 2.0 * np.vdot(c, ztmy) + np.vdot(c, g))

    def step_cost(self) -> Cost:
        return Cost(0, 0)  # the product and the reduction are counted inside the step

    def step(self) -> float:
        if self.first:
            if not self.delta > 0:
                return self.relative_bound(float(np.linalg.norm(self.r))) if not np.any(self.u) else float("nan")
            self.p, self.s, self.alpha = self.u, self.w, self.gamma / self.delta
            self.first = False
        else:
            beta = self.gamma / self.gamma_old
            denom = self.delta - beta * self.gamma / self.alpha
            if not denom > 0:  # exactly converged or not positive definite
                return self.relative_bound(float(np.linalg.norm(self.r))) if not np.any(self.u) else float("nan")
            self.p = self.u + beta * self.p
            self.s = self.w + beta * self.s
            self.alpha = self.gamma / denom
        self.x = self.x + self.alpha * self.p
        self.r = self.r - self.alpha * self.s
        self.gamma_old = self.gamma
        self._precondition()
        return self.relative_bound(float(np.linalg.norm(self.r)))

    def verification_failed(self) -> None:
        self.info["restarts"] += 1
        self._restart()

    def default_budget(self, bound0: float) -> int:
        return 100_000

    def estimate(self) -> np.ndarray:
        return self.x.reshape(-1, 3)


def solve_cg(anchored: AnchoredSystem, *, preconditioner: str = "block_jacobi", tolerance: float = DEFAULT_TOLERANCE,
             max_iterations: int = 1_000_000, check: bool = False, initial: ArrayLike | None = None,
             **options: Any) -> Solution:
    """Locate the free nodes by neighbour-only preconditioned conjugate gradients.

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints, anchors and anchor positions.
    preconditioner : {"block_jacobi", "none", "two_level"}
        Each node's own 3 x 3 block of ``M_ff`` inverted (known locally), none,
        or block Jacobi plus a spectral coarse space per METIS part
        (:class:`TwoLevelCG`: one product and one reduction a step).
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
        :class:`~optloc.distributed.base.IterativeMethod` options; with ``two_level``
        also ``part_size``, ``threshold`` or a prebuilt ``coarse``
        (:func:`~optloc.distributed.coarse.coarse_space`).

    Returns
    -------
    Solution
        ``info``: ``messages``, ``rounds`` (reductions included),
        ``reductions`` (global sums: two per step, one with ``two_level``), ``restarts``;
        with ``two_level`` also ``coarse_dim`` and ``parts``.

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
    preconditioner = choice(preconditioner, "preconditioner", PRECONDITIONERS)
    if preconditioner == "two_level":
        method: IterativeMethod = TwoLevelCG(anchored, tolerance=tolerance, max_iterations=max_iterations,
                                             check=check, **options)
    else:
        method = ConjugateGradient(anchored, preconditioner=preconditioner, tolerance=tolerance,
                                   max_iterations=max_iterations, check=check, **options)
    return method.solve(initial)


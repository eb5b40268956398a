"""Partial localization: locate every free node the null space of ``M_ff`` does not move.

A free node is localizable iff ``Null(R_f)`` vanishes on its coordinates
(chen2022-angle-tetrahedra Lemma 4), so the nodes it does not move are
located exactly even when others cannot be.  The solve reuses the pinned
factorization of :func:`optloc.linalg.nullspace.rf_nullspace`.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.linalg as la

from ..exceptions import InputError, SolverError
from ..linalg.nullspace import NullSpace, rf_nullspace
from ..linalg.tolerances import NODE_TOL, RANK_RTOL
from ..system import AnchoredSystem, ConstraintSystem
from .result import OPTIMAL, PARTIAL, Solution

__all__ = ["localize_partial", "solve_with_nullspace", "solve_masked"]




def localize_partial(anchored: AnchoredSystem, *, rank_tolerance: float = RANK_RTOL,
                     node_tolerance: float = NODE_TOL, nullspace: NullSpace | None = None) -> Solution:
    """Locate every localizable free node; the others are NaN and listed in ``unlocalizable``.

    Unlike ``solve_closed_form(..., partial=True)``, which sets aside only the
    components no constraint ties to an anchor, this also handles numerically
    singular remainders (coplanar anchors, nodes with too few constraints):
    one unknown per null direction is pinned, the rest is solved with the
    factorization of the verdict, and the nodes the null space does not move
    come out exact.

    Parameters
    ----------
    anchored : AnchoredSystem
        The system, its anchors and their positions.
    rank_tolerance : float
        Relative eigenvalue tolerance of the rank decision
        (:data:`~optloc.linalg.tolerances.RANK_RTOL`).
    node_tolerance : float
        Null-space norm above which a node is unlocalizable
        (:data:`~optloc.linalg.tolerances.NODE_TOL`).
    nullspace : NullSpace, optional
        A result of :func:`~optloc.linalg.nullspace.rf_nullspace` to reuse.

    Returns
    -------
    Solution
        Status ``"partial"`` when some free nodes could not be located.

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    >>> sol = localize_partial(ConstraintSystem([b], 4).anchored([0, 2], [[0, 0, 0], [2, 4, 6]]))
    >>> sol.positions[1].tolist(), sol.unlocalizable, sol.status
    ([1.0, 2.0, 3.0], [3], 'partial')
    """
    pa = anchored.require_positions("localize_partial")
    ns = nullspace or rf_nullspace(anchored, rank_tolerance=rank_tolerance)
    return solve_with_nullspace(anchored.system, ns, pa, ns.freedom(node_tolerance))


def solve_with_nullspace(system: ConstraintSystem, ns: NullSpace, pa: np.ndarray, freedom: np.ndarray) -> Solution:
    """The minimum-norm solve through the pinned factorization of ``ns``; nodes with ``freedom > 0`` are NaN."""
    t0 = time.perf_counter()
    part = system.partition(np.flatnonzero(_mask_from(ns, system.n)))
    scalar = ns.block == 1
    b = -(part.K_fa @ pa) if scalar else -(part.M_fa @ pa.reshape(-1))
    sch = ns.schur
    x = np.full(b.shape, np.nan)
    if ns.free.size:
        if sch is None or (sch["S"].size and sch["factorization"] is None):
            raise SolverError("no factorization available for the partial solve")
        alive, s, p, f = sch["alive"], sch["S"], sch["P"], sch["factorization"]
        a = (part.K_ff if scalar else part.M_ff).tocsc()[alive][:, alive]
        bl = b[alive]
        xa = np.zeros_like(bl)
        if p.size and sch["Sc"] is not None:  # Schur complement on the pins, minimum-norm along the null directions
            a_sp = a[s][:, p]
            rhs = bl[p] - a_sp.T @ f.lu.solve(bl[s]) if s.size else bl[p]
            xa[p] = la.pinvh((sch["Sc"] + sch["Sc"].T) / 2, atol=ns.rank_tolerance * max(ns.norm1, 1e-300)) @ rhs
        if s.size:
            r = bl[s] - a[s][:, p] @ xa[p]
            xs = f.lu.solve(r)
            xa[s] = xs + f.lu.solve(r - a[s][:, s] @ xs)  # one step of iterative refinement
        x[alive] = xa
        # the minimum-norm solution (orthogonal to the null space): a located node whose null
        # components are below node_tol then moves by at most node_tol times the null coordinates
        # of the truth, however the pins were chosen
        x = np.nan_to_num(x)
        for idx, q in ns.pieces:
            x[idx] -= q @ (q.T @ x[idx])
    positions = np.full((system.n, 3), np.nan)
    positions[part.anchors] = pa
    if ns.free.size:
        positions[ns.free] = x.reshape(ns.free.size, 3)
        positions[ns.free[freedom > 0]] = np.nan
    res = float(np.linalg.norm(system.residuals(np.nan_to_num(positions)))) if system.n_rows else 0.0
    unloc = [system.labels[i] for i in ns.free[freedom > 0]]
    return Solution(positions=positions, free=ns.free, labels=system.labels, method="closed_form:partial",
                    status=PARTIAL if unloc else OPTIMAL, residual_norm=res, solve_time=time.perf_counter() - t0,
                    stop_reason="direct solve, null directions pinned", unlocalizable=unloc,
                    info={"pinned": int(0 if sch is None else sch["P"].size), "lambda_min": ns.lambda_min})


def solve_masked(anchored: AnchoredSystem, unlocalizable: np.ndarray, *, rank_tolerance: float = RANK_RTOL) -> Solution:
    """Least-squares estimates of the free nodes a verdict locates; the nodes it does not are NaN.

    For noisy systems judged by the verdict at random placements
    (:func:`~optloc.localizability.placement_verdict`): with noise ``M_ff``
    is nonsingular even where exact rows would leave directions free, so the
    least-squares solve goes through (exactly singular parts, such as nodes
    without rows, are pinned as in :func:`localize_partial`) and the nodes
    the verdict calls unlocalizable are withdrawn.  The located nodes keep the
    least-squares estimate, which is covariant under translations and
    rotations of the whole problem (deflating the soft directions instead
    would tie the estimate to the coordinate origin); their coupling to the
    withdrawn nodes goes through rows of the size of the noise.

    Parameters
    ----------
    anchored : AnchoredSystem
        The system, its anchors and their positions.
    unlocalizable : numpy.ndarray of bool, shape (n,)
        Free nodes not to locate.
    rank_tolerance : float
        For the exactly singular parts (:data:`~optloc.linalg.tolerances.RANK_RTOL`).

    Returns
    -------
    Solution
        Status ``"partial"`` when some free nodes are not located.

    Examples
    --------
    Node 3 hangs on one weak row (weight 1e-3) that the verdict does not count:

    >>> from optloc.constraints import ConstraintBatch
    >>> exact = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    >>> weak = ConstraintBatch([[3, 1]], weights=[[1e-3, -1e-3]])
    >>> a = ConstraintSystem([exact, weak], 4).anchored([0, 2], [[0, 0, 0], [2, 4, 6]])
    >>> sol = solve_masked(a, np.array([False, False, False, True]))
    >>> sol.positions[1].round(12).tolist(), sol.unlocalizable, sol.status
    ([1.0, 2.0, 3.0], [3], 'partial')
    """
    system = anchored.system
    unloc = np.asarray(unlocalizable, bool)
    if unloc.shape != (system.n,):
        raise InputError(f"unlocalizable: expected a boolean mask of shape ({system.n},), got {unloc.shape}")
    sol = localize_partial(anchored, rank_tolerance=rank_tolerance)
    unloc = unloc | ~np.isfinite(sol.positions).all(axis=1)
    unloc[anchored.anchors] = False
    sol.positions[unloc] = np.nan
    sol.unlocalizable = [system.labels[i] for i in np.flatnonzero(unloc)]
    sol.status = PARTIAL if sol.unlocalizable else OPTIMAL
    sol.stop_reason = "direct solve; nodes the verdict does not locate withdrawn"
    sol.residual_norm = float(np.linalg.norm(system.residuals(np.nan_to_num(sol.positions)))) if system.n_rows else 0.0
    return sol


def _mask_from(ns: NullSpace, n: int) -> np.ndarray:
    m = np.ones(n, bool)
    m[ns.free] = False
    return m

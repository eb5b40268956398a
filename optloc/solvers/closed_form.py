"""Closed-form solve ``p_f = -M_ff^{-1} M_fa p_a`` (fang2020-mixed-measurements (42)).

For scalar-weight systems ``M = K (x) I_3``: one ``n_f x n_f`` factorization
and three right-hand sides.  Otherwise the ``3 n_f`` system is factored.  The
factorization is SciPy's SuperLU in symmetric mode (no pivoting, which is
stable for these positive definite matrices) with METIS nested dissection
(minimum degree on ``A^T + A`` for small matrices; see
``benchmarks/RESULTS.md`` for the measurements behind the choice), followed by
one step of iterative refinement.

A singular ``M_ff`` is never solved silently: free nodes that no constraint
couples to an anchor are found structurally; the factorization's pivots and
the smallest eigenvalue (Lanczos on its inverse) flag the rest, and then the
exact null space (:func:`optloc.linalg.nullspace.rf_nullspace`, the checker's
own test, so both give one verdict) names the free nodes it moves (chen2022
Lemma 4): :class:`~optloc.exceptions.NotLocalizableError`, or with
``partial=True`` a solution of every other node.
"""

from __future__ import annotations

import time
import warnings
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph

from .._utils.checks import matrix_norm1
from ..exceptions import IllConditionedWarning, NotLocalizableError, SolverError
from ..linalg.factor import Factorization, factor_spd, unanchored
from ..linalg.nullspace import rf_nullspace
from ..linalg.tolerances import BORDERLINE, NODE_TOL, RANK_RTOL
from ..system import AnchoredSystem
from .partial import localize_partial
from .result import OPTIMAL, PARTIAL, Solution

__all__ = ["solve_closed_form", "coordinate_blocks"]


def solve_closed_form(
    anchored: AnchoredSystem,
    *,
    rank_tolerance: float = RANK_RTOL,
    refine: bool = True,
    partial: bool = False,
) -> Solution:
    """Locate the free nodes by the closed form.

    The singularity test here is on the given matrix.  With noisy
    constraints a nonsingular ``M_ff`` does not mean localizable (noise turns
    free directions into weakly penalized ones), and this function does not
    run the verdict that noise cannot flip: call
    :func:`~optloc.pipeline.check_problem` or
    :func:`~optloc.pipeline.placement_check` first (``optloc solve`` always
    does).

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints, the anchors and their positions
        (:meth:`ConstraintSystem.anchored <optloc.system.ConstraintSystem.anchored>`).
    rank_tolerance : float
        Relative eigenvalue tolerance of the singularity test
        (:data:`~optloc.linalg.tolerances.RANK_RTOL`).
    refine : bool
        One step of iterative refinement.
    partial : bool
        Instead of raising, locate every free node the null space of
        ``M_ff`` does not move; the others are returned as NaN and listed in
        ``Solution.unlocalizable`` (status ``"partial"``).

    Returns
    -------
    Solution

    Raises
    ------
    NotLocalizableError
        When ``M_ff`` is singular; ``.nodes`` lists the unlocalizable free nodes.

    References
    ----------
    fang2020-mixed-measurements eq. (42); chen2022-angle-tetrahedra Theorem 1.

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> from optloc.system import ConstraintSystem
    >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    >>> sol = solve_closed_form(ConstraintSystem([b], 3).anchored([0, 2], [[0, 0, 0], [2, 4, 6]]))
    >>> sol.positions[1].tolist()
    [1.0, 2.0, 3.0]
    """
    t0 = time.perf_counter()
    if not isinstance(anchored, AnchoredSystem):
        raise TypeError(f"anchored: expected an AnchoredSystem (ConstraintSystem.anchored(...)), "
                        f"got {type(anchored).__name__}")
    rtol = float(rank_tolerance)
    system, part = anchored.system, anchored.partition
    free, anc = part.free, part.anchors
    pa = anchored.require_positions("solve_closed_form")
    if not anc.size:
        raise NotLocalizableError(
            "not localizable by these constraints: there are no anchors, so nothing fixes "
            "the translation of the network", nodes=[system.labels[i] for i in free], nullity=3 * free.size)
    if system.is_scalar:
        a, rhs, block = part.K_ff, -(part.K_fa @ pa), 1
    else:
        a, rhs, block = part.M_ff, -(part.M_fa @ pa.reshape(-1)), 3
    positions = anchored.full_positions()
    info = {"scalar": system.is_scalar, "n_free": int(free.size)}
    dead_nodes = np.zeros(free.size, bool)
    if free.size:
        fa = part.K_fa if system.is_scalar else part.M_fa
        dead = unanchored(a, fa)
        if dead.any():
            bad = np.unique(np.repeat(np.arange(free.size), block)[dead])
            if not partial:  # name every unlocalizable node, not only the cut-off ones
                return _singular(anchored, rtol, partial, t0)
            dead_nodes[bad] = True
            alive = ~np.repeat(dead_nodes, block)
            a, rhs = a[alive][:, alive], rhs[alive]
        keep = free[~dead_nodes]
        if keep.size:
            solved = _solve_blocks(a.tocsc(), rhs, rtol, refine, block)
            if solved.x is None:
                return _singular(anchored, rtol, partial, t0)
            info.update(solved.info)
            positions[keep] = solved.x.reshape(keep.size, 3)
            lam, norm = solved.info["lambda_min"], solved.info["norm1"]
            if lam <= BORDERLINE * rtol * norm:
                warnings.warn(f"M_ff is nonsingular but ill-conditioned (lambda_min / ||M_ff||_1 = "
                              f"{lam / norm:.1e}, within a factor {BORDERLINE:g} of "
                              f"the threshold {rtol:g}): fewer than six digits of the estimates are certain",
                              IllConditionedWarning, stacklevel=2)
    res = float(np.linalg.norm(system.residuals(np.nan_to_num(positions)))) if system.n_rows else 0.0
    return Solution(
        positions=positions,
        free=free,
        labels=system.labels,
        method="closed_form",
        status=PARTIAL if dead_nodes.any() else OPTIMAL,
        residual_norm=res,
        solve_time=time.perf_counter() - t0,
        stop_reason="direct solve",
        unlocalizable=[system.labels[i] for i in free[dead_nodes]],
        info=info,
    )


class BlockSolve(NamedTuple):
    """One factor-and-solve: ``x`` is None when the singularity indicators call for the exact test."""

    x: np.ndarray | None
    factorization: Factorization | None
    info: dict


def coordinate_blocks(a: sp.spmatrix) -> list[np.ndarray]:
    """Groups of coordinates (0, 1, 2 = x, y, z) that ``M_ff`` couples, from its sparsity.

    Unknown ``u`` is coordinate ``u % 3`` of a node.  Tetrahedral and gravity
    constraints never couple x or y with z, so their ``M_ff`` is, after a
    permutation, block diagonal with an x-y block and a z block.

    Examples
    --------
    >>> import scipy.sparse as sp
    >>> m = sp.csr_matrix(np.array([[2.0, 1, 0], [1, 2, 0], [0, 0, 1]]))
    >>> [g.tolist() for g in coordinate_blocks(m)]
    [[0, 1], [2]]
    """
    coo = a.tocoo()
    couple = np.zeros((3, 3), bool)
    nz = coo.data != 0
    couple[coo.row[nz] % 3, coo.col[nz] % 3] = True
    np.fill_diagonal(couple, True)
    _, label = csgraph.connected_components(sp.csr_matrix(couple | couple.T), directed=False)
    return [np.flatnonzero(label == g) for g in np.unique(label)]


def _solve_blocks(a, rhs, rtol, refine, block) -> BlockSolve:
    """:func:`_solve_spd` on each coordinate block of ``M_ff`` (one block for ``K_ff``).

    The blocks are factored one after the other (less fill and memory than
    the whole matrix); each is tested against the whole matrix's norm, so the
    decision to call the exact test is the one the whole matrix would give.
    """
    groups = coordinate_blocks(a) if block == 3 else [np.arange(1)]
    if len(groups) == 1:
        return _solve_spd(a, rhs, rtol, refine)
    norm1 = matrix_norm1(a)
    nodes = a.shape[0] // 3
    x = np.empty_like(rhs)
    info = {"lambda_min": np.inf, "norm1": norm1, "fill_nnz": 0,
            "coordinate_blocks": [g.tolist() for g in groups]}
    for g in groups:
        idx = (3 * np.arange(nodes)[:, None] + g).ravel()
        part = _solve_spd(a[idx][:, idx].tocsc(), rhs[idx], rtol, refine, norm1)
        if part.x is None:
            return part
        x[idx] = part.x
        info["lambda_min"] = min(info["lambda_min"], part.info["lambda_min"])
        info["fill_nnz"] += part.info["fill_nnz"]
        info["ordering"] = part.info["ordering"]
    info["cond_estimate"] = norm1 / info["lambda_min"] if info["lambda_min"] > 0 else np.inf
    return BlockSolve(x, None, info)


def _solve_spd(a, rhs, rtol, refine, scale=None) -> BlockSolve:
    """Factor and solve; ``x`` is None when the singularity indicators call for the exact test.

    ``scale`` replaces ``||a||_1`` in the eigenvalue test (a block of a larger matrix).
    """
    f = factor_spd(a)
    if f.suspect(rtol, scale):
        return BlockSolve(None, f, {})
    x = f.lu.solve(rhs)
    if refine:
        x = x + f.lu.solve(rhs - a @ x)
    if not np.isfinite(x).all():
        raise SolverError("closed-form solve produced non-finite values")
    norm1 = f.norm1 if scale is None else scale
    info = {
        "lambda_min": f.lambda_min,
        "norm1": norm1,
        "cond_estimate": norm1 / f.lambda_min if f.lambda_min > 0 else np.inf,
        "fill_nnz": int(f.lu.L.nnz + f.lu.U.nnz),
        "ordering": "METIS_ND" if hasattr(f.lu, "_perm") else "MMD_AT_PLUS_A",
    }
    return BlockSolve(x, f, info)


def _singular(anchored: AnchoredSystem, rtol: float, partial: bool, t0: float) -> Solution:
    """The exact verdict for a suspect ``M_ff``: raise, or locate what can be located."""
    labels = anchored.labels
    ns = rf_nullspace(anchored, rank_tolerance=rtol)
    if ns.borderline:
        warnings.warn(f"the rank decision of M_ff is borderline (an eigenvalue within a factor {BORDERLINE:g} "
                      f"of {rtol:g} * ||M_ff||_1): which nodes are listed as unlocalizable depends on the "
                      "tolerance", IllConditionedWarning, stacklevel=3)
    freedom = ns.freedom(NODE_TOL)
    bad = np.flatnonzero(freedom > 0)
    if ns.nullity and not partial:
        lab = [labels[i] for i in ns.free]
        why = (f"M_ff has a null space of dimension {ns.nullity}" if ns.complete else
               f"M_ff has a null space of dimension at least {ns.nullity}")
        raise NotLocalizableError(_message(lab, bad, why), nodes=[lab[b] for b in bad], nullity=ns.nullity)
    sol = localize_partial(anchored, nullspace=ns)
    sol.method, sol.solve_time = "closed_form", time.perf_counter() - t0
    sol.info.update(nullity=ns.nullity, null_method=ns.stats.get("null_method", ns.method))
    return sol


def _message(labels, bad, why: str) -> str:
    names = ", ".join(repr(labels[b]) for b in bad[:20])
    more = f" and {len(bad) - 20} more" if len(bad) > 20 else ""
    return f"not localizable by these constraints: free nodes {names}{more} cannot be located ({why})"

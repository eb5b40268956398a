"""Closed-form solve ``p_f = -M_ff^{-1} M_fa p_a`` (fang2020-mixed-measurements (42)).

For scalar-weight systems ``M = K (x) I_3``: one ``n_f x n_f`` factorization
and three right-hand sides.  Otherwise the ``3 n_f`` system is factored.  The
factorization is SciPy's SuperLU in symmetric mode (no pivoting, which is
stable for these positive definite matrices) with the minimum-degree ordering
on ``A^T + A`` (see ``benchmarks/RESULTS.md`` for the measurements behind the
choice), followed by one step of iterative refinement.

A singular ``M_ff`` is never solved silently: free nodes that no constraint
couples to an anchor are found structurally, and the rest by the smallest
eigenvalue of the factored matrix (Lanczos on its inverse); a singular system
raises :class:`~optloc.exceptions.NotLocalizableError` naming the free nodes
whose coordinates the null space of ``M_ff`` moves (chen2022 Lemma 4).
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla

from .._utils.checks import as_float_array, check_finite
from .._utils.nullspace import psd_nullspace
from ..exceptions import InputError, NotLocalizableError, SolverError
from ..system import ConstraintSystem
from .result import OPTIMAL, PARTIAL, Solution

__all__ = ["solve_closed_form", "RANK_RTOL", "NODE_TOL"]

#: ``M_ff`` counts as singular when ``lambda_min <= RANK_RTOL * ||M_ff||_1``.
#: Solutions of systems above it lose about ``-log10(cond) `` of 16 digits, so
#: 1e-10 keeps at least six digits whenever a result is returned.
RANK_RTOL = 1e-10
#: A free node is unlocalizable when a unit null vector of ``M_ff`` has a
#: component above this on one of its coordinates.
NODE_TOL = 1e-6


def solve_closed_form(
    system: ConstraintSystem,
    anchors,
    anchor_positions,
    *,
    rtol: float = RANK_RTOL,
    refine: bool = True,
    partial: bool = False,
) -> Solution:
    """Locate the free nodes by the closed form.

    Parameters
    ----------
    system : ConstraintSystem
        Constraints of the network.
    anchors : array_like
        Boolean mask of length ``n`` or anchor indices.
    anchor_positions : array_like
        ``(n_a, 3)`` in the order of increasing anchor index, or ``(n, 3)``
        (only anchor rows are read).
    rtol : float
        Relative eigenvalue tolerance of the singularity test.
    refine : bool
        One step of iterative refinement.
    partial : bool
        Instead of raising, locate the free nodes outside the components of
        the constraint graph that no constraint ties to an anchor; those are
        returned as NaN and listed in ``Solution.unlocalizable`` (status
        ``"partial"``).  A numerically singular remainder still raises.

    Returns
    -------
    Solution

    Raises
    ------
    NotLocalizableError
        When ``M_ff`` is singular; ``.nodes`` lists the unlocalizable free nodes.

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    >>> sol = solve_closed_form(ConstraintSystem([b], 3), [0, 2], [[0, 0, 0], [2, 4, 6]])
    >>> sol.positions[1].tolist()
    [1.0, 2.0, 3.0]
    """
    t0 = time.perf_counter()
    part = system.partition(anchors)
    free, anc = part.free, part.anchors
    pa = as_float_array(anchor_positions, "anchor_positions", (-1, 3))
    if pa.shape[0] == system.n and anc.size != system.n:
        pa = pa[anc]
    if pa.shape[0] != anc.size:
        raise InputError(f"anchor_positions: expected {anc.size} rows (one per anchor), got {pa.shape[0]}")
    check_finite(pa, "anchor_positions", [system.labels[a] for a in anc])
    if not anc.size:
        raise NotLocalizableError(
            "not localizable by these constraints: there are no anchors, so nothing fixes "
            "the translation of the network", nodes=[system.labels[i] for i in free], nullity=3 * free.size)
    if system.is_scalar:
        a, rhs, block = part.K_ff, -(part.K_fa @ pa), 1
    else:
        a, rhs, block = part.M_ff, -(part.M_fa @ pa.reshape(-1)), 3
    positions = np.full((system.n, 3), np.nan)
    positions[anc] = pa
    info = {"scalar": system.is_scalar, "n_free": int(free.size)}
    dead_nodes = np.zeros(free.size, bool)
    if free.size:
        fa = part.K_fa if system.is_scalar else part.M_fa
        dead = _unanchored(a, fa)
        if dead.any():
            bad = np.unique(np.repeat(np.arange(free.size), block)[dead])
            if not partial:
                lab = [system.labels[i] for i in free]
                raise NotLocalizableError(_message(lab, bad, "no constraint couples them to an anchor"),
                                          nodes=[lab[b] for b in bad], nullity=int(dead.sum()) * (3 // block))
            dead_nodes[bad] = True
            alive = ~np.repeat(dead_nodes, block)
            a, rhs = a[alive][:, alive], rhs[alive]
        keep = free[~dead_nodes]
        if keep.size:
            x, extra = _solve_spd(a, rhs, block, rtol, refine, system, keep)
            info.update(extra)
            positions[keep] = x.reshape(keep.size, 3)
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


def _unanchored(a: sp.spmatrix, fa: sp.spmatrix) -> np.ndarray:
    """Unknowns with no constraint, or in components of ``a`` with no anchor coupling.

    ``a`` is block diagonal over the components of its graph, so these can be
    set aside exactly and the rest solved alone.
    """
    ncomp, comp = csgraph.connected_components(a != 0, directed=False)
    coupled = np.diff(fa.tocsr().indptr) > 0
    anchored = np.zeros(ncomp, bool)
    anchored[np.unique(comp[coupled])] = True
    return (a.diagonal() <= 0) | ~anchored[comp]


def _solve_spd(a, rhs, block, rtol, refine, system, free):
    nf = free.size
    lab = [system.labels[i] for i in free]
    node_of = np.repeat(np.arange(nf), block)
    diag = a.diagonal()
    scale = float(abs(a).sum(axis=0).max())
    a = a.tocsc()
    try:
        lu = spla.splu(a, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options={"SymmetricMode": True})
    except RuntimeError:
        lu = None
    # Two cheap singularity tests; either one triggers the exact null-space
    # computation.  Pivots of an unpivoted LDL^T are Schur-complement
    # diagonals: a tiny one relative to its diagonal entry flags a
    # (near-)dependent unknown.  Lanczos on the inverse catches
    # near-singularity the pivots can hide.
    if lu is not None:
        pivots = np.abs(lu.U.diagonal()) / np.abs(diag[np.argsort(lu.perm_c)])  # perm_c: original -> position
        lam_min = _lambda_min(a, lu)
        suspect = pivots.min() <= rtol or lam_min <= rtol * scale
    else:
        lam_min, suspect = 0.0, True
    if suspect:
        _, v, complete = psd_nullspace(a, rtol)
        if v.shape[1]:  # an empty null space means the estimate was pessimistic
            weight = np.sqrt(np.bincount(node_of, weights=(v**2).sum(axis=1), minlength=nf))
            bad = np.flatnonzero(weight > NODE_TOL)
            nullity = int(v.shape[1] * (3 // block))
            why = (f"M_ff has a null space of dimension {nullity}" if complete else
                   f"M_ff has a null space of dimension at least {nullity}; only the nodes its first "
                   f"{v.shape[1]} null vectors move are listed")
            raise NotLocalizableError(
                _message(lab, bad, why),
                nodes=[lab[b] for b in bad],
                nullity=nullity,
            )
    if lu is None:
        raise SolverError("factorization of M_ff failed although it is not singular within tolerance")
    x = lu.solve(rhs)
    if refine:
        x = x + lu.solve(rhs - a @ x)
    if not np.isfinite(x).all():
        raise SolverError("closed-form solve produced non-finite values")
    info = {
        "lambda_min": lam_min,
        "norm1": scale,
        "cond_estimate": scale / lam_min if lam_min > 0 else np.inf,
        "fill_nnz": int(lu.L.nnz + lu.U.nnz),
        "ordering": "MMD_AT_PLUS_A",
    }
    return x, info


def _lambda_min(a: sp.csc_matrix, lu) -> float:
    """Smallest eigenvalue of an SPD matrix from its factorization."""
    n = a.shape[0]
    if n <= 2:
        return float(np.linalg.eigvalsh(a.toarray())[0])  # at most 2 x 2
    op = spla.LinearOperator((n, n), matvec=lu.solve, dtype=float)
    v0 = np.random.default_rng(0).standard_normal(n)  # fixed seed: reproducible verdicts
    try:
        mu = spla.eigsh(op, k=1, which="LA", tol=1e-4, return_eigenvectors=False,
                        v0=v0, maxiter=max(300, n))[0]
    except spla.ArpackNoConvergence as exc:
        mu = float(np.max(exc.eigenvalues)) if len(exc.eigenvalues) else np.inf
    return float(1.0 / mu) if np.isfinite(mu) and mu > 0 else 0.0


def _message(labels, bad, why: str) -> str:
    names = ", ".join(repr(labels[b]) for b in bad[:20])
    more = f" and {len(bad) - 20} more" if len(bad) > 20 else ""
    return f"not localizable by these constraints: free nodes {names}{more} cannot be located ({why})"

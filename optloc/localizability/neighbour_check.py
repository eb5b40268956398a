"""Distributed check: each free node decides its own localizability (chen2022 Lemma 4).

chen2022-angle-tetrahedra Lemma 4: node ``i`` is localizable iff
``Null(M_ff)`` is orthogonal to its coordinates ``E_i``, so node ``i`` only
needs its own rows of a basis of the null space, which a distributed
orthogonal iteration delivers (chen2022 reference [27], Lin, Han and Cao
2020, Algorithm 2).  Here: block subspace iteration on ``M_ff`` (``K_ff``
for scalar systems) with a Chebyshev filter that damps the unwanted upper
spectrum, and Rayleigh-Ritz.

What is local and what is not:

* products ``M_ff X``: node ``i`` holds its rows of ``X`` and of ``M_ff``
  (built from the constraints it shares with its neighbours), so one product
  is one exchange with the neighbours (counted in ``exchanges``);
* the ``k x k`` Gram and Rayleigh matrices ``X^T X``, ``X^T M_ff X`` and the
  spectral bound are network-wide sums/maxima, which a network computes by
  (max-)consensus; they are counted in ``reductions`` and computed exactly
  here.  Each node then applies the same small ``k x k`` transforms to its rows.

The decision uses the verdict's tolerances (Ritz value ``<= rtol ||M_ff||_1``
is a null direction; a node is unlocalizable when the null Ritz vectors have
norm ``> node_tol`` on its rows).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as la

from .._utils.checks import as_seed_rng
from ..exceptions import InputError, OptlocWarning
from ..linalg.tolerances import NODE_TOL, RANK_RTOL
from ..system import AnchoredSystem

__all__ = ["distributed_check", "DistributedCheck", "RESIDUAL_TOL"]

#: Ritz pairs are converged when ``||A x - theta x|| <= RESIDUAL_TOL * ||A||_1``.
RESIDUAL_TOL = 1e-11


@dataclass
class DistributedCheck:
    """Per-node decisions of the distributed check.

    Attributes
    ----------
    decisions : dict
        Free node label -> True when the node decided it is localizable
        (provisional when ``converged`` is False).
    localizable : bool
        Every free node decided it is, and the iteration converged: an
        unconverged check never reports a network localizable.
    unlocalizable_nodes : list
    nullity : int
        Null Ritz vectors found (times 3 for scalar systems).
    iterations, exchanges, reductions : int
        Filter-and-Ritz iterations, neighbour exchanges (products with
        ``M_ff``), network-wide reductions.
    converged : bool
    ritz_values : numpy.ndarray
    """

    decisions: dict
    localizable: bool
    unlocalizable_nodes: list
    nullity: int
    iterations: int
    exchanges: int
    reductions: int
    converged: bool
    ritz_values: np.ndarray = field(default_factory=lambda: np.zeros(0))


def distributed_check(anchored: AnchoredSystem, *, block_size: int = 16, degree: int = 10,
                      max_iterations: int = 300, rank_tolerance: float = RANK_RTOL,
                      node_tolerance: float = NODE_TOL, seed: int | np.random.Generator | None = None
                      ) -> DistributedCheck:
    """Neighbour-only orthogonal iteration by which each free node decides its localizability.

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints and the anchors (positions are not needed).
    block_size : int
        Initial number of iterated vectors; doubled while every Ritz value is
        null (the null space may be larger than the block).
    degree : int
        Degree of the Chebyshev filter (exchanges per iteration).
    max_iterations : int
    rank_tolerance, node_tolerance : float
        As in :func:`~optloc.localizability.check_localizability`.
    seed : None, int or numpy.random.Generator
        Starting block.

    Returns
    -------
    DistributedCheck

    References
    ----------
    chen2022-angle-tetrahedra Lemma 4 and its reference [27] (Algorithm 2).

    Examples
    --------
    >>> from optloc import ConstraintBatch, ConstraintSystem
    >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    >>> d = distributed_check(ConstraintSystem([b], 4).anchored([0, 2]), seed=0)
    >>> d.decisions
    {1: True, 3: False}
    """
    if block_size < 1 or degree < 1 or max_iterations < 1:
        raise InputError("block_size, degree, max_iterations: expected positive integers")
    rtol, ntol = float(rank_tolerance), float(node_tolerance)
    rng = as_seed_rng(seed)
    system, part = anchored.system, anchored.partition
    scalar = system.is_scalar
    a = (part.K_ff if scalar else part.M_ff).tocsr()
    nu, block = a.shape[0], 1 if scalar else 3
    free = part.free
    if nu == 0:
        return DistributedCheck({}, True, [], 0, 0, 0, 0, True)
    bound = float(abs(a).sum(axis=1).max())  # Gershgorin: max-consensus of the row sums
    counts = {"exchanges": 0, "reductions": 1, "iterations": 0}
    k = min(block_size, nu)
    while True:
        theta, x, converged = _iterate(a, k, bound, degree, max_iterations, rtol, rng, counts)
        null = theta <= rtol * bound
        if not null.all() or k == nu:
            break
        k = min(2 * k, nu)  # every Ritz value is null: the null space may be larger than the block
    v = x[:, null]
    weight = np.sqrt(np.bincount(np.arange(nu) // block, weights=(v**2).sum(axis=1), minlength=free.size))
    ok = weight <= ntol
    labels = [system.labels[i] for i in free]
    if not converged:
        warnings.warn(f"the distributed check did not converge in {max_iterations} iterations (null Ritz "
                      "vectors not resolved): no verdict; raise max_iterations or block_size, or use "
                      "check_localizability", OptlocWarning, stacklevel=2)
    return DistributedCheck(
        decisions={labels[j]: bool(ok[j]) for j in range(free.size)}, localizable=bool(ok.all()) and converged,
        unlocalizable_nodes=[labels[j] for j in np.flatnonzero(~ok)], nullity=int(null.sum()) * (3 // block),
        iterations=counts["iterations"], exchanges=counts["exchanges"], reductions=counts["reductions"],
        converged=converged, ritz_values=theta)


def _iterate(a, k, bound, degree, max_iterations, rtol, rng, counts):
    nu = a.shape[0]
    x = rng.standard_normal((nu, k))
    theta, x = _ritz(a, x, counts)
    converged = False
    for _ in range(max_iterations):
        counts["iterations"] += 1
        upper = max(float(theta[-1]), 1e-3 * bound)  # damp [theta_k, bound]
        if upper >= bound:  # the block already spans everything
            converged = True
            break
        x = _chebyshev(a, x, degree, upper, bound, counts)
        theta, x = _ritz(a, x, counts)
        res = np.linalg.norm(a @ x - x * theta, axis=0)
        counts["exchanges"] += 1
        counts["reductions"] += 1
        # the null candidates and the smallest non-null pair decide; the rest may lag
        want = min(int((theta <= rtol * bound).sum()) + 1, k)
        if (res[:want] <= RESIDUAL_TOL * bound).all():
            converged = True
            break
    return theta, x, converged


def _ritz(a, x, counts):
    """Rayleigh-Ritz: two k x k reductions, then every node transforms its rows."""
    counts["exchanges"] += 1
    counts["reductions"] += 2
    g = x.T @ x
    h = x.T @ (a @ x)
    g, h = (g + g.T) / 2, (h + h.T) / 2
    # drop directions the block has lost (numerically dependent columns)
    w, u = la.eigh(g)
    keep = w > 1e-14 * w[-1]
    basis = u[:, keep] / np.sqrt(w[keep])
    theta, q = la.eigh(basis.T @ h @ basis)
    xq = x @ (basis @ q)
    if xq.shape[1] < x.shape[1]:  # refill with random directions to keep the block size
        extra = np.random.default_rng(xq.shape[1]).standard_normal((x.shape[0], x.shape[1] - xq.shape[1]))
        return _ritz(a, np.concatenate([xq, extra], axis=1), counts)
    return np.maximum(theta, 0.0), xq


def _chebyshev(a, x, m, lo, hi, counts):
    """Chebyshev filter of degree ``m`` damping ``[lo, hi]`` (Zhou and Saad 2007), lower bound 0."""
    e, c = (hi - lo) / 2, (hi + lo) / 2
    sigma = e / (0.0 - c)
    sigma1 = sigma
    y = (a @ x - c * x) * (sigma1 / e)
    counts["exchanges"] += 1
    for _ in range(2, m + 1):
        sigma2 = 1.0 / (2.0 / sigma1 - sigma)
        y_new = (a @ y - c * y) * (2.0 * sigma2 / e) - (sigma * sigma2) * x
        counts["exchanges"] += 1
        x, y, sigma = y, y_new, sigma2
    return y

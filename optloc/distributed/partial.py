"""Aperiodic law with partial communication, chen2022-angle-tetrahedra (44)-(46), Theorem 6.

At each instant ``t_k`` only some free-free links are up.  Node ``i`` uses,
for each block ``L_ff[i, j]``, the latest value of ``p_j`` it has received:
the current one if the link is up now, else the one of ``t_{k-1}`` (2-jointly
localizable schedules: every coupled pair is up at one of any two consecutive
instants).  A node's own estimate is always current.  With
``C_k = D + O_k`` (diagonal blocks and the off-diagonal blocks up at
``t_k``) and ``S_k`` the blocks up at ``t_{k-1}`` only,

    p(t_{k+1}) = p(t_k) - k_c Delta_k (C_k p(t_k) + S_k p(t_{k-1}) + L_fa p_a),

which is (44) with ``L^{t_k} = C_k`` and ``L^{t_{k-1}} = S_k``.  (The paper's
``L^{t_k} + L^{t_{k-1}} = L_ff`` counts the diagonal once; read literally, with
the diagonal in every ``L^{t}``, the sum would hold it twice.)  The error
obeys ``[e_{k+1}; e_k] = T_k [e_k; e_{k-1}]`` with
``T_k = [[I - a_k C_k, -a_k S_k], [I, 0]]``; the spectral radius of the
product of the ``T_k`` over one period decides convergence.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import ArrayLike

from .._utils.checks import positive
from ..exceptions import InputError, OptlocWarning
from ..solvers.result import Solution
from ..system import AnchoredSystem
from ._schedules import check_schedule, intervals_array, lemma5_conditions
from .base import Cost, IterativeMethod, rate_budget
from .spectral import SpectralBounds, checked_bounds

__all__ = ["partial_communication", "partial_cycle_radius", "PARTIAL_DENSE_LIMIT"]

#: Up to this many free nodes the period map is formed densely (order ``6 n_f``).
PARTIAL_DENSE_LIMIT = 250


class PartialLaw(IterativeMethod):
    """The iteration (44) on precomputed ``C_k``, ``S_k``; budget from ``info["rate"]`` (:func:`rate_budget`)."""

    method = "partial_communication"
    exact_measure = True  # step() evaluates the full gradient at the new estimate

    def __init__(self, anchored: AnchoredSystem, *, steps: Sequence[float], current: Sequence[sp.csr_matrix],
                 stale: Sequence[sp.csr_matrix], links_up: Sequence[int], m_ff: sp.spmatrix,
                 **options: Any) -> None:
        super().__init__(anchored, **options)
        self.steps, self.current, self.stale, self.links_up = steps, current, stale, links_up
        self.m_ff = m_ff.tocsr()
        self.const = self.part.M_fa @ self.pa.reshape(-1)

    def start(self, x0: np.ndarray) -> None:
        # the initial estimates are exchanged once at setup, so p(t_{-1}) = p(t_0)
        self.x = x0.reshape(-1).copy()
        self.x_prev = self.x.copy()
        self.t = 0

    def step(self) -> float:
        k = self.t % len(self.steps)
        g = self.current[k] @ self.x + self.stale[k] @ self.x_prev + self.const
        self.x_prev, self.x = self.x, self.x - self.steps[k] * g
        self.t += 1
        # each up link carries one value each way; one round per instant
        self.count(Cost(2 * self.links_up[k], 1))
        return self.relative_bound(float(np.linalg.norm(self.m_ff @ self.x + self.const)))

    def default_budget(self, bound0: float) -> int:
        return rate_budget(self.info.get("rate", 1.0), bound0, self.tolerance)

    def step_cost(self) -> Cost:
        return Cost(0, 0)  # counted in step(): the links up change from instant to instant

    def estimate(self) -> np.ndarray:
        return self.x.reshape(-1, 3)


def partial_communication(anchored: AnchoredSystem, *, intervals: ArrayLike, links: Sequence[Sequence[tuple]],
                          gain: float = 1.0, delta0: float | None = None, force: bool = False,
                          bounds: SpectralBounds | None = None, check: bool = False,
                          initial: ArrayLike | None = None, **options: Any) -> Solution:
    """Aperiodic law on a 2-jointly localizable schedule of links (44).

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints, anchors and anchor positions.
    intervals : array_like
        Sampling intervals of one period, repeated cyclically.
    links : sequence of sequences of label pairs
        Free-free links up at each instant of the period (repeated
        cyclically).  Links touching an anchor are ignored (anchor positions
        are delivered once at setup).
    gain : float
        ``k_c``.
    delta0 : float, optional
        ``Delta_0`` of Theorem 6 (default ``min Delta_k``).
    force : bool
        Run a schedule that the spectral check finds divergent (with a warning).
    bounds, check, initial, **options
        As in :func:`~optloc.distributed.laws.gradient_descent` (``check``:
        name the unlocalizable free nodes by the closed form's test when
        ``M_ff`` is singular; off by default).

    Returns
    -------
    Solution
        ``error_bound`` and status as for every iterative method
        (:mod:`optloc.distributed.base`; default budget from ``info["rate"]``).
        ``info["theorem6"]`` holds ``rho_H1``, ``norm_H2`` and ``holds``;
        ``info["rho_cycle"]`` the spectral radius of the error map over one
        period (``info["rho_exact"]`` False when it comes from ARPACK);
        ``info["link_uses"]`` the links used, the unit of chen2022 Table I.

    Raises
    ------
    InputError
        A coupled free pair is up at neither of two consecutive instants (not
        2-jointly localizable), an unknown label, or a divergent schedule
        without ``force``.
    NotLocalizableError
        ``M_ff`` singular.

    References
    ----------
    chen2022-angle-tetrahedra Definition 2, (44)-(46), Theorem 6.

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> from optloc.system import ConstraintSystem
    >>> b = ConstraintBatch([[0, 1, 2], [1, 2, 3]], weights=[[1.0, -2.0, 1.0], [1.0, -2.0, 1.0]])
    >>> s = ConstraintSystem([b], 4)
    >>> sol = partial_communication(s.anchored([0, 3], [[0, 0, 0], [3, 3, 3]]), intervals=[0.2, 0.1],
    ...                             links=[[(1, 2)], []], tolerance=1e-12)
    >>> sol.positions[1].round(8).tolist(), sol.info["rho_cycle"] < 1
    ([1.0, 1.0, 1.0], True)
    """
    anchored.require_positions("partial_communication")
    part = anchored.partition
    gain = positive(gain, "gain")
    d = intervals_array(intervals)
    b = checked_bounds(anchored, bounds=bounds, check=check)
    sets = _link_sets(anchored, links)
    period = math.lcm(d.size, len(sets))
    steps = [gain * d[k % d.size] for k in range(period)]
    current, stale, up = _split(anchored, [sets[k % len(sets)] for k in range(period)])
    m_ff = part.M_ff.tocsr()
    theorem = theorem6_conditions(b, m_ff, np.array([d[k % d.size] for k in range(period)]), gain, stale, delta0)
    rho, exact = partial_cycle_radius(steps, current, stale)
    check_schedule(rho, theorem["holds"], "Theorem 6", force)
    method = PartialLaw(anchored, steps=steps, current=current, stale=stale, links_up=up, m_ff=m_ff, spectral=b,
                        **options)
    method.info.update(intervals=d.tolist(), gain=gain, theorem6=theorem, rho_cycle=rho, rho_exact=exact,
                       rate=rho ** (1.0 / period), lambda_min=b.lam_min, lambda_max=b.lam_max)
    sol = method.solve(initial)
    sol.info["link_uses"] = int(sum(up[k % period] for k in range(sol.iterations)))
    return sol


def theorem6_conditions(bounds: SpectralBounds, m_ff: sp.spmatrix, intervals: np.ndarray, gain: float,
                        stale: Sequence[sp.spmatrix], delta0: float | None) -> dict:
    """Theorem 6: ``rho(H_1) < 1`` and ``||H_2||_inf <= 1`` for every instant of the period.

    ``H_1 = [[I - k Delta_0 L, 0], [I, 0]]`` has the eigenvalues of
    ``I - k Delta_0 L`` and zero; ``H_2``'s top block row is
    ``[k Delta_k S_k - k Delta~_k L, -k Delta_k S_k]``.
    """
    lem = lemma5_conditions(bounds, intervals, gain, delta0)
    d0 = lem["delta0"]
    norm_h2 = 0.0
    for dk, s in zip(intervals, stale):
        left = abs(gain * dk * s - gain * (dk - d0) * m_ff).sum(axis=1)
        right = gain * dk * abs(s).sum(axis=1)
        norm_h2 = max(norm_h2, float(np.max(np.asarray(left + right))))
    rho_h1 = lem["rho_delta0"]
    return {"delta0": d0, "rho_H1": rho_h1, "norm_H2": norm_h2, "holds": bool(rho_h1 < 1 and norm_h2 <= 1)}


def partial_cycle_radius(steps: Sequence[float], current: Sequence[sp.spmatrix],
                         stale: Sequence[sp.spmatrix]) -> tuple[float, bool]:
    """Spectral radius of ``prod_k T_k`` over one period; ``(radius, exact)``.

    Dense for at most :data:`PARTIAL_DENSE_LIMIT` free nodes, otherwise ARPACK
    on the period map as an operator (``exact`` False; a warning if it fails
    to converge, then the run relies on the divergence monitor).
    """
    n = current[0].shape[0]
    if n <= 3 * PARTIAL_DENSE_LIMIT:
        eye = np.eye(n)
        prod = np.eye(2 * n)
        for a, c, s in zip(steps, current, stale):
            t = np.block([[eye - a * c.toarray(), -a * s.toarray()], [eye, np.zeros((n, n))]])
            prod = t @ prod
        return float(np.max(np.abs(la.eigvals(prod)))), True

    def apply(v):
        x, y = v[:n], v[n:]
        for a, c, s in zip(steps, current, stale):
            x, y = x - a * (c @ x + s @ y), x
        return np.concatenate([x, y])

    op = spla.LinearOperator((2 * n, 2 * n), matvec=apply, dtype=float)
    try:
        mu = spla.eigs(op, k=1, which="LM", tol=1e-6, maxiter=5000, return_eigenvectors=False,
                       v0=np.random.default_rng(0).standard_normal(2 * n))
        return float(np.abs(mu).max()), False
    except spla.ArpackNoConvergence:
        warnings.warn("partial_communication: the period map's spectral radius did not converge (ARPACK); "
                      "convergence is not verified in advance", OptlocWarning, stacklevel=3)
        return 0.0, False


def _link_sets(anchored: AnchoredSystem, links) -> list:
    system = anchored.system
    if isinstance(links, (str, bytes)) or not hasattr(links, "__len__") or len(links) == 0:
        raise InputError("links: expected a non-empty sequence (one entry per instant) of label pairs")
    index = {lab: i for i, lab in enumerate(system.labels)}
    anchor = anchored.mask
    sets = []
    for k, instant in enumerate(links):
        s = set()
        for pair in instant:
            try:
                a, b = (index[v] for v in pair)
            except (KeyError, TypeError, ValueError):
                raise InputError(f"links[{k}]: expected pairs of node labels, got {pair!r}") from None
            if a != b and not (anchor[a] or anchor[b]):
                s.add((min(a, b), max(a, b)))
        sets.append(s)
    return sets


def _split(anchored: AnchoredSystem, sets) -> tuple[list, list, list]:
    """``C_k``, ``S_k`` (sparse, ``3 n_f`` square) and links up per instant."""
    system, part = anchored.system, anchored.partition
    m = part.M_ff.tocoo()
    free = part.free
    ni, nj = free[m.row // 3], free[m.col // 3]
    lo, hi = np.minimum(ni, nj), np.maximum(ni, nj)
    diag = ni == nj
    key = lo * system.n + hi
    coupled = np.unique(key[~diag])
    current, stale, up = [], [], []
    period = len(sets)
    for k in range(period):
        now = _keys(sets[k], system.n)
        before = _keys(sets[k - 1], system.n)
        on_now = np.isin(key, now) & ~diag
        on_before = np.isin(key, before) & ~diag & ~on_now
        missing = coupled[~np.isin(coupled, np.concatenate([now, before]))]
        if missing.size:
            a, b = divmod(int(missing[0]), system.n)
            raise InputError(f"links: the coupled free nodes {system.labels[a]!r} and {system.labels[b]!r} are up "
                             f"at neither instant {k - 1 if k else period - 1} nor {k} of the period: the schedule is "
                             f"not 2-jointly localizable (chen2022 Definition 2)")
        keep_c = diag | on_now
        shape = m.shape
        current.append(sp.csr_matrix((m.data[keep_c], (m.row[keep_c], m.col[keep_c])), shape=shape))
        stale.append(sp.csr_matrix((m.data[on_before], (m.row[on_before], m.col[on_before])), shape=shape))
        up.append(int(np.isin(coupled, now).sum()))
    return current, stale, up


def _keys(pairs: set, n: int) -> np.ndarray:
    return np.array([a * n + b for a, b in pairs], dtype=np.int64)

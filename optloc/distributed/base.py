"""Shared base of the neighbour-only methods: message counting and the iteration loop.

Two pieces, used by every method in :mod:`optloc.distributed`:

:class:`NeighbourStructure` -- who talks to whom
    Built from an :class:`~optloc.system.AnchoredSystem` (the positions are not needed).
    Constraint ``c`` (numbered across ``system.batches`` in order, batch ``b``
    rows at ``offset[b] .. offset[b+1]``) has an **owner** -- the node that
    built it, ``ConstraintBatch.owner``, or its first node when the owner is
    -1 -- and **members** (the nodes it touches; the owner need not be one).
    Two nodes are **neighbours** when one owns a constraint touching the
    other (it measured it) or when ``edges`` joins them.  A constraint is
    **local** when its free members are pairwise neighbours (anchor values
    are constant and delivered at setup); otherwise values relay through its
    owner.  Costs (:class:`Cost`: messages, rounds) count
    one message per (sender, receiver) pair per round, however many numbers
    it carries:

    * :meth:`~NeighbourStructure.product_cost` -- one neighbour-only
      evaluation of ``M_ff x + M_fa p_a`` (a gradient step): round 1, every
      free node sends its value to the members of its local constraints and
      to the owners of its non-local ones; round 2 (only if some constraint
      is non-local), each such owner sends ``W_cj^T (sum_l W_cl x_l)`` back
      to the free members.
    * :meth:`~NeighbourStructure.owner_exchange_cost` -- free members send to
      owners, owners send back (two rounds: one ADMM iteration).
    * :meth:`~NeighbourStructure.setup_cost` -- anchors send their fixed
      positions once to the members and owners of their constraints (one
      round; a relay at setup counts as one message).
    * :meth:`~NeighbourStructure.reduction_cost` -- a global sum or max over a
      BFS spanning tree of the neighbour graph (up and down: ``2 depth``
      rounds, ``2 (n - components)`` messages).

    Stopping tests of :class:`IterativeMethod` are monitoring and are not
    counted; a method whose *algorithm* needs a global quantity (e.g. a
    spectral estimate) counts it with :meth:`~NeighbourStructure.reduction_cost`.

:class:`IterativeMethod` -- the loop (after pymanopt's ``Optimizer``)
    A subclass implements four hooks and inherits stopping rules, history,
    error tracking, message counting and the shared
    :class:`~optloc.solvers.result.Solution`:

    * ``start(x0)``: set up the state from the ``(n_f, 3)`` initial free
      estimate; may call ``self.count(cost)`` for one-off protocol costs and
      fill ``self.info``;
    * ``step() -> float``: one iteration; returns the method's estimate of
      the **error bound** at the new estimate (``inf``/NaN means broken); it
      is the exact bound when the class sets ``exact_measure = True``, else
      (a recursive or one-step-old residual) the base verifies it before
      stopping;
    * ``estimate() -> ndarray``: current ``(n_f, 3)`` free estimate;
    * ``step_cost() -> Cost``: messages and rounds of one step (default
      ``structure.product_cost()``).

    Optionally ``default_budget(bound0)`` (the iteration budget when
    ``max_iterations`` is None, from the initial error bound; e.g.
    :func:`rate_budget` from the spectral rate) and ``verification_failed()``.

    **The stopping measure is the same for every method**: the error bound
    ``||M_ff x + M_fa p_a||_F / (lambda_lower * extent)`` of
    :func:`~optloc.distributed.spectral.relative_error_bound`, an upper bound
    on ``||x - x*||_F / extent`` (``x*`` the exact minimizer, ``extent`` the
    diagonal of the anchors' bounding box, ``lambda_lower`` a certified lower
    bound on ``lambda_min(M_ff)``).  ``tolerance`` is on it
    (:data:`DEFAULT_TOLERANCE`).  :meth:`IterativeMethod.solve` stops on

    * an error bound at most ``tolerance`` (exact, computed at the estimate
      returned) -> status :data:`~optloc.solvers.result.OPTIMAL`;
    * ``max_iterations`` -> status :data:`~optloc.solvers.result.MAX_ITERATIONS`;
    * :data:`STALL_CHECKS` failed verifications (a tolerance below the
      rounding floor) -> status :data:`~optloc.solvers.result.INACCURATE`;
    * divergence (non-finite estimate, or measure above ``divergence_factor``
      times the first one) -> :class:`~optloc.exceptions.ConvergenceError`,
      or status :data:`~optloc.solvers.result.DIVERGED` plus a :class:`~optloc.exceptions.DivergenceWarning`
      when ``on_divergence="return"``: never silently.

    What the bound costs.  ``lambda_lower`` is computed once, before the
    iteration, from ``M_ff`` (:func:`~optloc.distributed.spectral.checked_bounds`:
    dense eigenvalues up to 1500 unknowns, else Lanczos and two sparse
    factorizations); a network would gather its constraints' rows to one node
    and broadcast the bound, one reduction, reported as
    ``info["error_bound_cost"]`` (``NeighbourStructure.reduction_cost``; not in
    the totals).  Evaluating the bound needs ``||M_ff x + M_fa p_a||``: one
    neighbour-only product and one sum-reduction, monitoring like every
    stopping test (not counted).  A known bound can be passed as
    ``lambda_lower`` (or ``spectral=SpectralBounds``) to skip the computation;
    a singular ``M_ff`` raises ``NotLocalizableError``.

    ``Solution.error_bound`` holds the bound at the returned estimate;
    ``Solution.info`` holds ``messages``, ``rounds`` (totals, setup included),
    ``errors`` (RMS Euclidean error over the free nodes per iteration,
    ``errors[0]`` for the initial estimate; only when ``truth`` is given),
    ``measures`` (per step), ``cum_messages`` / ``cum_rounds`` (totals after
    each iteration, index 0 = after setup), ``history_iterations``,
    ``lambda_lower``, ``extent``, ``error_bound_cost``, ``max_iterations``
    (the budget used) and whatever the subclass put in ``self.info``.
    ``Solution.history`` holds full ``(n, 3)`` position arrays every
    ``history_every`` iterations (including iteration 0), or None when
    ``history_every=0``.
"""

from __future__ import annotations

import time
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
from numpy.typing import ArrayLike

from .._utils.checks import as_float_array, choice
from ..exceptions import ConvergenceError, DivergenceWarning, InputError
from ..solvers.result import DIVERGED, INACCURATE, MAX_ITERATIONS, OPTIMAL, Solution
from ..system import AnchoredSystem, ConstraintSystem
from ._schedules import LocalGradient, initial_free
from .spectral import SpectralBounds, anchor_extent, checked_bounds, relative_error_bound

__all__ = ["Cost", "NeighbourStructure", "IterativeMethod", "DEFAULT_TOLERANCE", "BUDGET_CAP", "rate_budget"]

#: Default ``tolerance`` of every iterative method, on the relative error bound
#: ``Solution.error_bound`` (1e-8 of the anchors' extent: 4e-6 on fang2020 Fig. 5).
DEFAULT_TOLERANCE = 1e-8
#: Largest iteration budget :func:`rate_budget` gives.
BUDGET_CAP = 2_000_000
#: After this many failed verifications (the method's own estimate passed ``tolerance``, the
#: exact bound did not: a tolerance below the rounding floor) the run stops as ``"inaccurate"``.
STALL_CHECKS = 20


def rate_budget(rate: float, bound0: float, tolerance: float, *, fallback: int = 10_000) -> int:
    """Iterations for an error bound ``bound0`` contracting by ``rate`` per step to reach ``tolerance``.

    Twice ``log(bound0 / tolerance) / -log(rate)`` plus 100 (the margin covers
    the transient growth of non-normal iterations and the slower start of a
    bound dominated by fast modes), capped at :data:`BUDGET_CAP`; ``fallback``
    when the rate is unknown or not below 1.

    Examples
    --------
    >>> rate_budget(0.5, 1.0, 2.0**-10)
    120
    """
    if not (0 <= rate < 1) or not np.isfinite(bound0):
        return fallback
    if bound0 <= tolerance or rate == 0:
        return 100
    need = np.log(bound0 / max(tolerance, np.finfo(float).tiny)) / -np.log(rate)
    return int(min(BUDGET_CAP, 2 * np.ceil(need) + 100))


class Cost(NamedTuple):
    """Messages and rounds of one protocol step."""

    messages: int
    rounds: int


class NeighbourStructure:
    """Owners, members, neighbours and protocol costs of a system (see module docstring).

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints and anchors (positions are not read).
    edges : array_like of int, shape (e, 2), optional
        Extra neighbour pairs (e.g. ``Network.edges``, the measurement graph).

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> b = ConstraintBatch([[1, 2, 3]], weights=[[1., -2, 1]], owner=[0])  # 0 measured 1, 2, 3
    >>> s = NeighbourStructure(ConstraintSystem([b], 4).anchored([0, 3]))
    >>> s.neighbours(0).tolist(), s.local.tolist()   # 1 and 2 are not neighbours: relay via 0
    ([1, 2, 3], [False])
    >>> s.product_cost()   # 1, 2 -> 0, then 0 -> 1, 2
    Cost(messages=4, rounds=2)
    """

    def __init__(self, anchored: AnchoredSystem, *, edges: ArrayLike | None = None) -> None:
        if not isinstance(anchored, AnchoredSystem):
            raise TypeError(f"anchored: expected an AnchoredSystem, got {type(anchored).__name__}")
        system = anchored.system
        self.n = system.n
        self.anchor_mask = anchored.mask
        self.free = anchored.free
        self.offset = np.cumsum([0] + [b.m for b in system.batches])
        owners, rows, cols = [], [], []
        for b, off in zip(system.batches, self.offset):
            own = np.where(b.owner >= 0, b.owner, b.nodes[:, 0])
            owners.append(own)
            rows.append(np.repeat(np.arange(off, off + b.m), b.k))
            cols.append(b.nodes.ravel())
        self.owner = np.concatenate(owners) if owners else np.zeros(0, np.int64)
        nc = self.n_constraints
        r = np.concatenate(rows) if rows else np.zeros(0, np.int64)
        c = np.concatenate(cols) if cols else np.zeros(0, np.int64)
        #: ``(n_constraints, n)`` 0/1 incidence of members.
        self.incidence = sp.csr_matrix((np.ones(r.size), (r, c)), shape=(nc, self.n))
        own_inc = sp.csr_matrix((np.ones(nc), (np.arange(nc), self.owner)), shape=(nc, self.n))
        star = own_inc.T @ self.incidence
        adj = star + star.T
        if edges is not None:
            e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
            if e.size and (e.min() < 0 or e.max() >= self.n):
                raise InputError(f"edges: node index out of range 0..{self.n - 1}")
            adj = adj + sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(self.n, self.n))
            adj = adj + adj.T
        adj = adj.tocsr()
        adj.setdiag(0)
        adj.eliminate_zeros()
        #: Symmetric boolean ``(n, n)`` neighbour graph.
        self.adjacency = (adj > 0).astype(np.int8).tocsr()
        self.local = self._local_constraints(system)
        self._reduction: Cost | None = None

    @property
    def n_constraints(self) -> int:
        """Number of constraints."""
        return int(self.owner.size)

    def neighbours(self, i: int) -> np.ndarray:
        """Neighbours of node ``i``."""
        return self.adjacency.indices[self.adjacency.indptr[i]:self.adjacency.indptr[i + 1]]

    def _local_constraints(self, system: ConstraintSystem) -> np.ndarray:
        adj = self.adjacency
        out = []
        for b in system.batches:
            ii, jj = np.triu_indices(b.k, 1)
            a, c = b.nodes[:, ii].ravel(), b.nodes[:, jj].ravel()
            # anchor values are constant and delivered once at setup: only free pairs matter
            linked = (np.asarray(adj[a, c]).ravel() > 0) | self.anchor_mask[a] | self.anchor_mask[c]
            linked = linked.reshape(b.m, -1)
            out.append(linked.all(axis=1))
        return np.concatenate(out) if out else np.zeros(0, bool)

    def _pairs(self, senders: sp.csr_matrix, receivers: sp.csr_matrix) -> sp.csr_matrix:
        """Distinct ordered (sender, receiver) pairs, sender != receiver, through shared constraints."""
        pairs = (senders.T @ receivers).tocsr()
        pairs.setdiag(0)
        pairs.eliminate_zeros()
        return pairs

    def _rows(self, keep: np.ndarray) -> sp.csr_matrix:
        return sp.diags(keep.astype(float)) @ self.incidence

    def product_cost(self) -> Cost:
        """Messages and rounds of one neighbour-only evaluation of ``M_ff x + M_fa p_a``."""
        free_cols = sp.diags((~self.anchor_mask).astype(float))
        loc = self._rows(self.local)
        direct = self._pairs(loc @ free_cols, loc @ free_cols)
        far = ~self.local
        own = sp.csr_matrix((far.astype(float), (np.arange(self.n_constraints), self.owner)),
                            shape=(self.n_constraints, self.n))
        gather = self._pairs(self._rows(far) @ free_cols, own)
        scatter = self._pairs(own, self._rows(far) @ free_cols)
        round1 = ((direct + gather) > 0).sum()
        return Cost(int(round1 + scatter.nnz), 1 + int(far.any()))

    def owner_exchange_cost(self) -> Cost:
        """Free members to owners and back: two rounds (one ADMM iteration)."""
        free_cols = sp.diags((~self.anchor_mask).astype(float))
        own = sp.csr_matrix((np.ones(self.n_constraints), (np.arange(self.n_constraints), self.owner)),
                            shape=(self.n_constraints, self.n))
        gather = self._pairs(self.incidence @ free_cols, own)
        return Cost(2 * gather.nnz, 2 if gather.nnz else 0)

    def setup_cost(self) -> Cost:
        """Anchors send their positions once to every node sharing a constraint (or owning one)."""
        anc_cols = sp.diags(self.anchor_mask.astype(float))
        own = sp.csr_matrix((np.ones(self.n_constraints), (np.arange(self.n_constraints), self.owner)),
                            shape=(self.n_constraints, self.n))
        pairs = self._pairs(self.incidence @ anc_cols, self.incidence + own)
        return Cost(int(pairs.nnz), 1 if pairs.nnz else 0)

    def reduction_cost(self) -> Cost:
        """One global sum/max by convergecast and broadcast over BFS spanning trees.

        Each tree is rooted near the centre of its component (the middle of a
        double-sweep path, then steepest descent of the eccentricity through
        neighbours), so its depth is close to the radius, about half the
        diameter, rather than a corner node's eccentricity (up to the
        diameter).  Finding the root (a few dozen BFS floods) is not counted:
        it is done once per network, not per solve.
        """
        if self._reduction is None:
            self._reduction = self._reduction_cost()
        return self._reduction

    def _reduction_cost(self) -> Cost:
        ncomp, label = csgraph.connected_components(self.adjacency, directed=False)
        depth = 0
        for comp in range(ncomp):
            start = int(np.flatnonzero(label == comp)[0])
            depth = max(depth, self._centre_depth(start))
        return Cost(2 * (self.n - ncomp), 2 * depth)

    def _centre_depth(self, start: int) -> int:
        """Depth of a BFS tree rooted near the centre: the middle of a double-sweep path, then descent."""
        def bfs(i: int) -> np.ndarray:
            return csgraph.shortest_path(self.adjacency, unweighted=True, indices=i)

        d0 = bfs(start)
        reach = np.isfinite(d0)
        u = int(np.argmax(np.where(reach, d0, -1)))
        du = bfs(u)
        v = int(np.argmax(np.where(reach, du, -1)))
        dv = bfs(v)
        length = du[v]
        middle = np.flatnonzero(reach & (du + dv == length) & (du == length // 2))
        root = int(middle[0]) if middle.size else start
        depth = int(bfs(root)[reach].max())
        for _ in range(32):  # descend the eccentricity through neighbours (a few BFS floods each)
            ecc = {int(j): int(bfs(int(j))[reach].max()) for j in self.neighbours(root)}
            best = min(ecc, key=ecc.get, default=root)
            if not ecc or ecc[best] >= depth:
                break
            root, depth = best, ecc[best]
        return min(depth, int(d0[reach].max()))


class IterativeMethod(ABC):
    """Base of the neighbour-only iterations: stopping rules, history, counting.

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints, anchors and anchor positions.
    max_iterations : int, optional
        Iteration budget (default: ``default_budget``, 10,000 unless the
        method scales it from its spectral rate).
    tolerance : float
        Threshold on the relative error bound (module docstring).
    divergence_factor : float
        Divergence when the measure exceeds this multiple of the first one.
    history_every : int
        Record the estimate every this many iterations (0: no history).
    truth : array_like, optional
        ``(n, 3)`` positions; gives ``info["errors"]``.
    edges : array_like, optional
        Extra neighbour pairs for :class:`NeighbourStructure`.
    on_divergence : {"raise", "return"}
        Raise :class:`ConvergenceError`, or warn and return status ``"diverged"``.
    callback : callable, optional
        ``callback(iteration, estimate, measure)`` after each step.
    lambda_lower : float, optional
        A known lower bound on ``lambda_min(M_ff)`` (default: computed).
    spectral : SpectralBounds, optional
        Spectral bounds of ``M_ff`` already computed (their certified ``lower``).
    check : bool
        When ``M_ff`` is singular, name the free nodes that cannot be located
        by the closed form's test (:func:`~optloc.distributed.spectral.checked_bounds`).

    Attributes
    ----------
    anchored : AnchoredSystem
    system : ConstraintSystem
    part : Partition
        ``anchored.partition``.
    pa : numpy.ndarray
        ``(n_a, 3)`` anchor positions.
    structure : NeighbourStructure
    """

    #: ``Solution.method``: the registry name of :mod:`optloc.methods`.
    method = "iterative"
    #: True when ``step`` returns the exact error bound at ``estimate()``.
    exact_measure = False

    def __init__(self, anchored: AnchoredSystem, *, max_iterations: int | None = None,
                 tolerance: float = DEFAULT_TOLERANCE, divergence_factor: float = 1e8, history_every: int = 0,
                 truth: ArrayLike | None = None, edges: ArrayLike | None = None, on_divergence: str = "raise",
                 callback: Callable[[int, np.ndarray, float], object] | None = None,
                 lambda_lower: float | None = None, spectral: SpectralBounds | None = None,
                 check: bool = False) -> None:
        if not isinstance(anchored, AnchoredSystem):
            raise TypeError(f"anchored: expected an AnchoredSystem, got {type(anchored).__name__}")
        system = anchored.system
        self.anchored, self.system = anchored, system
        self.part, self.pa = anchored.partition, anchored.require_positions(self.method)
        if max_iterations is not None and int(max_iterations) < 1:
            raise InputError(f"max_iterations: expected at least 1, got {max_iterations}")
        if not tolerance >= 0:
            raise InputError(f"tolerance: expected a non-negative number, got {tolerance}")
        if not divergence_factor > 1:
            raise InputError(f"divergence_factor: expected a number above 1, got {divergence_factor}")
        if int(history_every) < 0:
            raise InputError(f"history_every: expected a non-negative int, got {history_every}")
        self.max_iterations = None if max_iterations is None else int(max_iterations)
        self.tolerance = float(tolerance)
        self.divergence_factor, self.history_every = float(divergence_factor), int(history_every)
        self.on_divergence = choice(on_divergence, "on_divergence", ("raise", "return"))
        self.truth = None if truth is None else as_float_array(truth, "truth", (system.n, 3))[self.part.free]
        self.structure = NeighbourStructure(anchored, edges=edges)
        self.callback = callback
        self.info: dict = {}
        self.messages = self.rounds = 0
        if lambda_lower is None:
            lambda_lower = checked_bounds(anchored, bounds=spectral, check=check).lower
        elif not lambda_lower > 0:
            raise InputError(f"lambda_lower: expected a positive lower bound on lambda_min(M_ff), got {lambda_lower}")
        self.lambda_lower, self.extent = float(lambda_lower), anchor_extent(anchored)
        self.gradient = LocalGradient(anchored)  # verifies the bound: M_ff x + M_fa p_a

    # ------------------------------------------------------------ hooks
    @abstractmethod
    def start(self, x0: np.ndarray) -> None:
        """Set up the state from the ``(n_f, 3)`` initial estimate."""

    @abstractmethod
    def step(self) -> float:
        """Advance one iteration; return the relative stopping measure."""

    @abstractmethod
    def estimate(self) -> np.ndarray:
        """Current ``(n_f, 3)`` free estimate."""

    def step_cost(self) -> Cost:
        """Messages and rounds of one step."""
        return self.structure.product_cost()

    def default_budget(self, bound0: float) -> int:
        """Iteration budget when ``max_iterations`` is None (``bound0``: the initial error bound)."""
        return 10_000

    def verification_failed(self) -> None:
        """Called when ``step``'s estimate passed the tolerance and the exact bound did not."""
        return None  # default: keep iterating

    def relative_bound(self, gradient_norm: float) -> float:
        """The relative error bound for a gradient norm ``||M_ff x + M_fa p_a||_F``."""
        return relative_error_bound(gradient_norm, self.lambda_lower, self.extent)

    def error_bound(self, x: np.ndarray) -> float:
        """Exact relative error bound at the ``(n_f, 3)`` estimate ``x`` (one product)."""
        if not np.isfinite(x).all():
            return float("inf")
        return self.relative_bound(float(np.linalg.norm(self.gradient(x)))) if x.size else 0.0

    def converged(self, measure: float) -> bool:
        """Error bound at most ``tolerance`` (verified at the estimate unless the measure is exact)."""
        if not measure <= self.tolerance:
            return False
        if self.exact_measure or self.error_bound(self.estimate()) <= self.tolerance:
            return True
        self.failed_checks += 1
        self.verification_failed()
        return False

    # ------------------------------------------------------------ loop
    def count(self, cost: Cost) -> None:
        """Add a protocol cost to the totals."""
        self.messages += int(cost.messages)
        self.rounds += int(cost.rounds)

    def positions(self, x: np.ndarray) -> np.ndarray:
        """Full ``(n, 3)`` positions from a free estimate."""
        return self.anchored.full_positions(x)

    def _error(self, x: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.sum((x - self.truth) ** 2, axis=1)))) if x.size else 0.0

    def _final(self, status: str, it: int, bound: float) -> tuple[str, str]:
        """Status and stop reason from the exact bound at the estimate returned."""
        tol = self.tolerance
        if bound <= tol:
            return OPTIMAL, (f"error bound {bound:.3g} <= tolerance {tol:g} "
                             f"(||M_ff x + M_fa p_a|| / (lambda_lower extent)) at iteration {it}")
        if status == INACCURATE:
            return INACCURATE, (f"stalled at iteration {it}: the method's residual passed tolerance {tol:g} "
                                f"{STALL_CHECKS} times but the exact error bound stays at {bound:.3g} "
                                f"(rounding floor?)")
        if status == OPTIMAL:  # the method's own evaluation passed; the shared one, summed otherwise, did not
            return INACCURATE, (f"stopped at iteration {it}: the method's evaluation of the error bound passed "
                                f"tolerance {tol:g} but the shared evaluation at the estimate returned gives "
                                f"{bound:.3g} (the two differ only by rounding: at the rounding floor)")
        return MAX_ITERATIONS, f"reached max_iterations={self.max_iterations} with error bound {bound:.3g} > {tol:g}"

    def solve(self, initial: ArrayLike | None = None) -> Solution:
        """Run from ``initial`` (``(n, 3)`` or ``(n_f, 3)``; default zeros) to a stop."""
        t0 = time.perf_counter()
        x0 = initial_free(initial, self.system.n, self.part.free)
        self.messages = self.rounds = self.failed_checks = 0
        self.count(self.structure.setup_cost())
        self.start(x0.copy())  # x0 also seeds the error and history
        bound0 = self.error_bound(x0)
        if self.max_iterations is None:
            self.max_iterations = int(self.default_budget(bound0))
        per_step = self.step_cost()
        errors = [] if self.truth is None else [self._error(x0)]
        history, hist_it = ([self.positions(x0)], [0]) if self.history_every else (None, [])
        measures, cum_m, cum_r = [], [self.messages], [self.rounds]
        status, reason, it = MAX_ITERATIONS, f"reached max_iterations={self.max_iterations}", 0
        for it in range(1, self.max_iterations + 1):
            measure = float(self.step())
            self.count(per_step)
            x = self.estimate()
            measures.append(measure)
            cum_m.append(self.messages)
            cum_r.append(self.rounds)
            if self.truth is not None:
                errors.append(self._error(x))
            if self.history_every and it % self.history_every == 0:
                history.append(self.positions(x))
                hist_it.append(it)
            if self.callback is not None:
                self.callback(it, x, measure)
            if not (np.isfinite(measure) and np.isfinite(x).all()) or \
                    measure > self.divergence_factor * max(measures[0], np.finfo(float).tiny):
                status = DIVERGED
                reason = f"diverged at iteration {it} (measure {measure:.3g}, first {measures[0]:.3g})"
                break
            if self.converged(measure):
                status = OPTIMAL
                break
            if self.failed_checks >= STALL_CHECKS:
                status = INACCURATE
                break
        if status == DIVERGED:
            msg = f"{self.method}: {reason}; check the step size / penalty and the spectral bounds"
            if self.on_divergence == "raise":
                raise ConvergenceError(msg)
            warnings.warn(msg, DivergenceWarning, stacklevel=2)
        x = self.estimate()
        bound = self.error_bound(x)
        if status != DIVERGED:
            status, reason = self._final(status, it, bound)
        pos = self.positions(x)
        res = float(np.linalg.norm(self.system.residuals(pos))) if np.isfinite(pos).all() else float("inf")
        info = dict(self.info, messages=self.messages, rounds=self.rounds, measures=measures,
                    cum_messages=cum_m, cum_rounds=cum_r, history_iterations=hist_it,
                    messages_per_step=per_step.messages, rounds_per_step=per_step.rounds,
                    lambda_lower=self.lambda_lower, extent=self.extent, max_iterations=self.max_iterations,
                    error_bound_cost=tuple(self.structure.reduction_cost()))
        if self.truth is not None:
            info["errors"] = errors
        return Solution(positions=pos, free=self.part.free, labels=self.system.labels, method=self.method,
                        status=status, residual_norm=res, solve_time=time.perf_counter() - t0, iterations=it,
                        stop_reason=reason, info=info, history=history, error_bound=bound)

"""Accelerated neighbour-only iterations: Chebyshev semi-iteration and heavy ball.

The gradient law ``x <- x - alpha (M_ff x + M_fa p_a)`` with the best step
``alpha = 2 / (lambda_min + lambda_max)`` contracts by ``(kappa - 1) / (kappa + 1)``
per step, ``kappa = lambda_max / lambda_min`` of ``M_ff``; localization systems
have ``kappa`` of 1e5-1e7 (benchmarks/RESULTS.md).  Chebyshev semi-iteration
(Golub & Varga 1961; Saad 2003, Algorithm 12.1) uses the same one product
``M_ff d`` per step, node by node, and contracts by
``(sqrt(kappa) - 1) / (sqrt(kappa) + 1)``; heavy ball (Polyak 1964) has the
same asymptotic rate.  Both need an interval ``[a, b]`` containing the
spectrum, found neighbour-only by :func:`neighbour_spectral_bounds`:

* ``b_G``: the Gershgorin bound ``max_i sum_j |M_ff[i, j]|`` (each node its
  rows, then one max-reduction); a guaranteed upper bound.
* Chebyshev moments ``mu_l = v^T T_l(B) v`` of ``B = 2 M_ff / b_G - I`` for a
  random ``v`` (``seed``): the three-term recurrence ``y_{l+1} = 2 B y_l - y_{l-1}``
  is one neighbour-only product per step and no reduction; each node sums
  its share of ``v^T y_l``, ``y_l^T y_l`` and ``y_{l+1}^T y_l``
  (``mu_{2l} = 2 y_l^T y_l - mu_0``, ``mu_{2l+1} = 2 y_{l+1}^T y_l - mu_1``),
  and one sum-reduction gives all moments.
* The modified Chebyshev algorithm (Gautschi 2004, section 2.1.7, here in a
  scaled form that avoids the ``2^-l`` underflow of monic Chebyshev
  moments) turns ``2 s`` moments into the ``s x s`` Jacobi (Lanczos)
  matrix of ``v``; its extreme eigenvalues are the Ritz values
  ``theta_min >= lambda_min`` and ``theta_max <= lambda_max`` of ``s``
  Lanczos steps, without Lanczos's two reductions per step.  ``s`` doubles
  from ``min_steps`` until ``theta_min`` changes by less than ``stable``.

Used interval: ``a = (1 - margin_low) theta_min``,
``b = min(b_G, (1 + margin_high) theta_max)``.  Above ``b`` the Chebyshev
polynomial grows: an eigenvalue beyond ``b + a`` diverges, which the base
class detects and reports (``ConvergenceError``); below ``a`` it only slows.

Block-Jacobi preconditioning (``preconditioner="block_jacobi"``).  Node ``i``
knows its own 3 x 3 diagonal block ``D_i`` of ``M_ff`` (``K_ff[i, i]``
scalar); the iteration runs on ``D^{-1} M_ff`` (Saad 2003, Algorithm 12.1
with the preconditioned residual ``z = D^{-1} r``), whose spectrum is that of
the symmetric ``S = D^{-1/2} M_ff D^{-1/2}`` (:func:`jacobi_scaling`).  The
moments are those of ``S`` (``D^{-1/2}`` applied node by node around the
same product), ``b_G`` is the Gershgorin bound of ``S`` (each node its
rows, after one exchange of the ``D_j^{-1/2}``; one max-reduction).  A step
costs what an unpreconditioned one does; the rate follows ``kappa(S)``,
which is invariant to a per-node rescaling of the unknowns and far less
sensitive than ``kappa(M_ff)`` to the spread of node degrees and constraint
weights.  (The module has no heavy-ball class: Chebyshev has the same rate
and needs no momentum tuning.)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
from numpy.typing import ArrayLike

from .._utils.checks import as_seed_rng, choice
from ..exceptions import InputError
from ..linalg.products import matmul_columns
from ..solvers.closed_form import solve_closed_form
from ..solvers.result import Solution
from ..system import AnchoredSystem
from .base import DEFAULT_TOLERANCE, Cost, IterativeMethod, NeighbourStructure
from .cg import block_jacobi

__all__ = ["SpectralEstimate", "neighbour_spectral_bounds", "modified_chebyshev", "solve_chebyshev", "Chebyshev",
           "JacobiScaling", "jacobi_scaling", "PRECONDITIONERS", "RESTARTS"]

#: Preconditioners of :func:`solve_chebyshev`, :func:`neighbour_spectral_bounds` and
#: :func:`~optloc.distributed.laws.gradient_descent` (``"none"``: the papers' law).
PRECONDITIONERS = ("none", "block_jacobi")
#: When adaptive Chebyshev restarts its recurrence (``restart=`` of :func:`solve_chebyshev`).
RESTARTS = ("cycle", "update")


class SpectralEstimate(NamedTuple):
    """Spectral interval of ``M_ff`` (or of ``S``, preconditioned) from :func:`neighbour_spectral_bounds`."""

    lower: float        #: ``a`` used by the iterations
    upper: float        #: ``b`` used by the iterations
    theta_min: float    #: smallest Ritz value (>= lambda_min)
    theta_max: float    #: largest Ritz value (<= lambda_max)
    gershgorin: float   #: guaranteed upper bound
    steps: int          #: products spent
    cost: Cost          #: messages and rounds spent


def _operator(anchored: AnchoredSystem) -> tuple[Callable[[np.ndarray], np.ndarray], float]:
    """``x -> M_ff x`` on ``(n_f, 3)`` arrays, and the Gershgorin bound of ``M_ff``."""
    part = anchored.partition
    if anchored.system.is_scalar:
        k = part.K_ff.tocsr()
        gersh = float(abs(k).sum(axis=1).max()) if k.shape[0] else 0.0
        return (lambda x: matmul_columns(k, x)), gersh
    m = part.M_ff.tocsr()
    gersh = float(abs(m).sum(axis=1).max()) if m.shape[0] else 0.0
    return (lambda x: (m @ x.reshape(-1)).reshape(-1, 3)), gersh


class JacobiScaling(NamedTuple):
    """Block-Jacobi scaling of ``A = M_ff`` (``K_ff`` for scalar systems) from :func:`jacobi_scaling`."""

    inverse: np.ndarray      #: ``D^{-1}``: ``(n_f,)`` scalar or ``(n_f, 3, 3)`` blocks
    half: np.ndarray         #: ``D^{-1/2}``, same shapes (symmetric square roots)
    scaled: sp.csr_matrix    #: ``S = D^{-1/2} A D^{-1/2}``
    gershgorin: float        #: ``max_k sum_l |S_kl|``: an upper bound on ``lambda_max(S)``

    def apply(self, r: np.ndarray) -> np.ndarray:
        """``D^{-1} r`` for an ``(n_f, 3)`` array: node by node, no exchange."""
        if self.inverse.ndim == 1:
            return self.inverse[:, None] * r
        return np.einsum("nij,nj->ni", self.inverse, r)

    def operator(self) -> Callable[[np.ndarray], np.ndarray]:
        """``y -> S y`` on ``(n_f, 3)`` arrays."""
        s = self.scaled
        if self.inverse.ndim == 1:
            return lambda y: matmul_columns(s, y)
        return lambda y: (s @ y.reshape(-1)).reshape(-1, 3)


def jacobi_scaling(anchored: AnchoredSystem) -> JacobiScaling:
    """The block-Jacobi preconditioner ``D`` of ``M_ff`` and the symmetric scaled matrix ``S``.

    ``D`` is the block diagonal of ``M_ff`` (node ``i``'s own 3 x 3 block,
    :func:`~optloc.distributed.cg.block_jacobi`; ``K_ff[i, i]`` for scalar
    systems).  ``D^{-1} M_ff`` is similar to ``S = D^{-1/2} M_ff D^{-1/2}``,
    so both have the same real, positive spectrum; a product with ``S`` is
    neighbour-only at the cost of ``M_ff``'s (node ``j`` scales its value by
    its own ``D_j^{-1/2}`` before sending, node ``i`` the sum after).  The
    upper bound is the Gershgorin bound of ``S``: node ``i`` forms its rows
    from its own rows of ``M_ff`` and its neighbours' ``D_j^{-1/2}`` (one
    exchange, priced by :func:`neighbour_spectral_bounds` as one product),
    then one max-reduction.  The rows of ``D^{-1} M_ff`` would need no
    exchange but are looser (about 1.5-2x on random networks) and, unlike
    ``S``, change under a per-node rescaling of the unknowns.

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints and anchors (positions are not read).

    Returns
    -------
    JacobiScaling

    Raises
    ------
    InputError
        A free node in no constraint (a singular diagonal block; ``M_ff`` is then singular too).

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> from optloc.system import ConstraintSystem
    >>> b = ConstraintBatch([[0, 1, 2], [1, 2, 3]], weights=[[1., -2, 1], [1, -2, 1]])
    >>> js = jacobi_scaling(ConstraintSystem([b], 4).anchored([0, 3]))  # K_ff = [[5, -4], [-4, 5]]
    >>> js.scaled.toarray().round(12).tolist(), round(js.gershgorin, 12)
    ([[1.0, -0.8], [-0.8, 1.0]], 1.8)
    """
    part = anchored.partition
    inv = block_jacobi(anchored)
    if inv.ndim == 1:
        half = np.sqrt(inv)
        a = part.K_ff.tocsr()
        scale = sp.diags(half)
    else:
        w, v = np.linalg.eigh(inv)  # batched 3 x 3: D_i^{-1} = V diag(w) V^T, w > 0
        half = np.einsum("nij,nj,nkj->nik", v, np.sqrt(w), v)
        a = part.M_ff.tocsr()
        n = inv.shape[0]
        idx, ptr = np.arange(n), np.arange(n + 1)
        scale = sp.bsr_matrix((half, idx, ptr), shape=a.shape)
    s = (scale @ a @ scale).tocsr()
    s = ((s + s.T) * 0.5).tocsr()  # symmetric up to rounding: make it exactly so for Lanczos / eigvalsh
    gersh = float(abs(s).sum(axis=1).max()) if a.shape[0] else 0.0
    return JacobiScaling(inv, half, s, gersh)


def modified_chebyshev(mu: np.ndarray, *, rtol: float = 1e-13) -> tuple[np.ndarray, np.ndarray]:
    """Jacobi matrix ``(alpha, beta)`` of a measure on ``[-1, 1]`` from Chebyshev moments.

    ``mu[l] = int T_l dlambda`` for ``l < 2 N``; returns ``alpha`` (N) and
    ``beta`` (N, ``beta[0] = mu[0]``), stopping early when the measure is
    exhausted (``sigma_kk <= rtol sigma_00``).

    References
    ----------
    Gautschi (2004), Orthogonal Polynomials: Computation and Approximation,
    Algorithm 2.1 (modified Chebyshev algorithm), with ``sigma`` scaled by
    ``2^(k+l)`` so monic Chebyshev moments do not underflow.

    Examples
    --------
    >>> t = np.array([-0.5, 0.25, 0.75])               # three-point measure
    >>> mu = np.array([np.cos(l * np.arccos(t)).sum() for l in range(6)])
    >>> a, b = modified_chebyshev(mu)
    >>> np.round(np.sort(la.eigvalsh_tridiagonal(a, np.sqrt(b[1:]))), 12).tolist()
    [-0.5, 0.25, 0.75]
    """
    mu = np.asarray(mu, float)
    n = mu.size // 2
    four_b = np.full(2 * n, 1.0)  # 4 b_l: b_1 = 1/2, b_l = 1/4 (monic Chebyshev)
    four_b[1] = 2.0
    prev2 = np.zeros(2 * n)
    prev = np.concatenate([[mu[0]], 2.0 * mu[1:2 * n]])
    alpha, beta = [mu[1] / mu[0]], [mu[0]]
    for k in range(1, n):
        cur = np.zeros(2 * n)
        l = np.arange(k, 2 * n - k)
        cur[l] = prev[l + 1] - 2 * alpha[-1] * prev[l] - 4 * beta[-1] * prev2[l] + four_b[l] * prev[l - 1]
        if not (np.isfinite(cur[k]) and cur[k] > rtol * abs(mu[0])):
            break
        alpha.append(0.5 * (cur[k + 1] / cur[k] - prev[k] / prev[k - 1]))
        beta.append(cur[k] / (4.0 * prev[k - 1]))
        prev2, prev = prev, cur
    return np.array(alpha), np.array(beta)


def neighbour_spectral_bounds(anchored: AnchoredSystem, *, min_steps: int = 8, max_steps: int = 8,
                              stable: float = 0.05, margin_low: float = 0.0, margin_high: float = 0.0,
                              seed: int | np.random.Generator | None = 0, edges: ArrayLike | None = None,
                              preconditioner: str = "none") -> SpectralEstimate:
    """Neighbour-only spectral interval of ``M_ff``, or of the block-Jacobi ``S`` (see module docstring).

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints and anchors (positions are not read).
    min_steps, max_steps : int
        First and largest number of moment steps (doubling in between).
    stable : float
        Stop doubling when ``theta_min`` changed by less than this fraction.
    margin_low, margin_high : float
        Safety margins of the returned interval.
    seed : None, int or Generator
        Start vector.
    edges : array_like, optional
        Extra neighbour pairs (message counting).
    preconditioner : {"none", "block_jacobi"}
        ``"block_jacobi"``: the interval of ``D^{-1} M_ff``, i.e. of the
        symmetric ``S = D^{-1/2} M_ff D^{-1/2}`` (:func:`jacobi_scaling`):
        the moments of ``S`` (same products and messages) and its Gershgorin
        bound (one more product's exchange, for the neighbours' ``D_j^{-1/2}``).

    Returns
    -------
    SpectralEstimate

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> from optloc.system import ConstraintSystem
    >>> b = ConstraintBatch([[0, 1, 2], [1, 2, 3]], weights=[[1., -2, 1], [1, -2, 1]])
    >>> est = neighbour_spectral_bounds(ConstraintSystem([b], 4).anchored([0, 3]), min_steps=4)
    >>> round(est.theta_min, 6), round(est.theta_max, 6)   # K_ff = [[5, -4], [-4, 5]]
    (1.0, 9.0)
    >>> est = neighbour_spectral_bounds(ConstraintSystem([b], 4).anchored([0, 3]), min_steps=4,
    ...                                 preconditioner="block_jacobi")
    >>> round(est.theta_min, 6), round(est.theta_max, 6), round(est.gershgorin, 6)  # S = [[1, -.8], [-.8, 1]]
    (0.2, 1.8, 1.8)
    """
    pre = choice(preconditioner, "preconditioner", PRECONDITIONERS)
    if pre == "none":
        op, gersh = _operator(anchored)
        return _moment_bounds(anchored, op, gersh, min_steps=min_steps, max_steps=max_steps, stable=stable,
                              margin_low=margin_low, margin_high=margin_high, seed=seed, edges=edges)
    return _jacobi_bounds(anchored, jacobi_scaling(anchored), min_steps=min_steps, max_steps=max_steps,
                          stable=stable, margin_low=margin_low, margin_high=margin_high, seed=seed, edges=edges)


def _jacobi_bounds(anchored: AnchoredSystem, js: JacobiScaling, **options: Any) -> SpectralEstimate:
    """The moment estimate on ``S``, plus the exchange of ``D_j^{-1/2}`` behind its Gershgorin rows."""
    est = _moment_bounds(anchored, js.operator(), js.gershgorin, **options)
    per = NeighbourStructure(anchored, edges=options.get("edges")).product_cost()
    return est._replace(cost=Cost(est.cost.messages + per.messages, est.cost.rounds + per.rounds))


def _moment_bounds(anchored: AnchoredSystem, op: Callable[[np.ndarray], np.ndarray], gersh: float, *,
                   min_steps: int, max_steps: int, stable: float, margin_low: float, margin_high: float,
                   seed: int | np.random.Generator | None, edges: ArrayLike | None) -> SpectralEstimate:
    """:func:`neighbour_spectral_bounds` for the symmetric operator ``op`` with spectrum in ``[0, gersh]``."""
    part = anchored.partition
    structure = NeighbourStructure(anchored, edges=edges)
    if not part.free.size or gersh <= 0:
        raise InputError("neighbour_spectral_bounds: M_ff is empty or zero; nothing to estimate")
    per, red = structure.product_cost(), structure.reduction_cost()
    v = as_seed_rng(seed).standard_normal((part.free.size, 3))
    v /= np.linalg.norm(v)

    def b_op(x):
        return 2.0 / gersh * op(x) - x

    # y_0 = v, y_1 = B v, y_{l+1} = 2 B y_l - y_{l-1}; running sums y_l.y_l and y_{l+1}.y_l
    y_prev, y = v, b_op(v)
    sq, cross = [1.0, float(np.vdot(y, y))], [float(np.vdot(y, v))]
    steps, target, theta_old, reductions = 1, max(int(min_steps), 2), None, 1  # 1: max-reduction for b_G
    while True:
        while steps < target:
            y_prev, y = y, 2.0 * b_op(y) - y_prev
            cross.append(float(np.vdot(y, y_prev)))
            sq.append(float(np.vdot(y, y)))
            steps += 1
        reductions += 1
        mu = np.empty(2 * steps)
        mu[0::2] = 2.0 * np.array(sq[:steps]) - 1.0
        mu[1::2] = 2.0 * np.array(cross[:steps]) - cross[0]
        alpha, beta = modified_chebyshev(mu)
        ritz = la.eigvalsh_tridiagonal(alpha, np.sqrt(np.maximum(beta[1:], 0.0)))
        theta_min, theta_max = [float((t + 1.0) * gersh / 2.0) for t in (ritz[0], ritz[-1])]
        done = theta_old is not None and abs(theta_min - theta_old) <= stable * theta_min
        if done or 2 * target > max_steps or alpha.size < steps:
            break
        theta_old, target = theta_min, 2 * target
    cost = Cost(steps * per.messages + reductions * red.messages, steps * per.rounds + reductions * red.rounds)
    lower = (1.0 - margin_low) * max(theta_min, 0.0)
    upper = min(gersh, (1.0 + margin_high) * theta_max)
    return SpectralEstimate(lower, upper, theta_min, theta_max, gersh, steps, cost)


class Chebyshev(IterativeMethod):
    """Chebyshev semi-iteration on ``M_ff x = -M_fa p_a``; use :func:`solve_chebyshev`.

    ``bounds``, ``adaptive``, ``seed``, ``preconditioner``, ``restart`` as there,
    ``cycle_min`` the shortest cycle; the rest are
    :class:`~optloc.distributed.base.IterativeMethod`'s.
    ``step`` returns the error bound of the recursively updated residual; when
    it passes, the base checks the true residual, and a failed check restarts
    the cycle from it (residual replacement).
    """

    method = "chebyshev"

    def __init__(self, anchored: AnchoredSystem, *, bounds: tuple[float, float] | None = None,
                 adaptive: bool = True, seed: int | np.random.Generator | None = 0, cycle_min: int = 50,
                 preconditioner: str = "none", restart: str | None = None, **options: Any) -> None:
        self.preconditioner = choice(preconditioner, "preconditioner", PRECONDITIONERS)
        if restart is None:  # a restart discards the polynomial built so far (1.2-1.7x more steps)
            restart = "update"
        self.restart = choice(restart, "restart", RESTARTS)
        super().__init__(anchored, **options)
        self.op, gersh = _operator(anchored)
        #: ``r -> D^{-1} r`` (node-local), or None for the papers' unpreconditioned iteration
        self.apply: Callable[[np.ndarray], np.ndarray] | None = None
        if self.preconditioner == "block_jacobi":
            js = jacobi_scaling(anchored)
            self.apply, gersh = js.apply, js.gershgorin
        part = self.part
        scalar = anchored.system.is_scalar
        self.c = -(part.K_fa @ self.pa if scalar else (part.M_fa @ self.pa.reshape(-1)).reshape(-1, 3))
        if bounds is None:
            if self.apply is None:
                est = neighbour_spectral_bounds(anchored, seed=seed)
            else:  # the spectrum of D^{-1} M_ff is that of S: its moments, same messages.  Up to 16
                # steps (8 more products): the smallest Ritz value of 8 is often 10x above lambda_min(S),
                # which the adaptive cycles then pay for; beyond 16 the moments lose accuracy
                est = _jacobi_bounds(anchored, js, min_steps=8, max_steps=16, stable=0.05, margin_low=0.0,
                                     margin_high=0.0, seed=seed, edges=None)
            self.estimate_cost = est.cost
            # a Ritz value outside (0, b_G) means the moments lost accuracy: take the
            # resolution of an s-step polynomial instead; adaptation corrects either
            ok = np.isfinite(est.theta_min) and 0 < est.theta_min < gersh
            self.a, self.b = (est.theta_min if ok else gersh / (4.0 * est.steps**2)), gersh
        else:
            self.a, self.b = (float(v) for v in bounds)
            self.estimate_cost = Cost(0, 0)
            if not 0 < self.a < self.b:
                raise InputError(f"bounds: expected 0 < a < b, got {bounds}")
        self.adaptive, self.cycle_min = bool(adaptive), int(cycle_min)
        self.reduction = self.structure.reduction_cost()

    def start(self, x0: np.ndarray) -> None:
        self.count(self.estimate_cost)
        self.x = x0
        self.norm0 = max(float(np.linalg.norm(self.c)), np.finfo(float).tiny)
        self.info.update(bounds_initial=(self.a, self.b), bound_updates=0, cycles=0,
                         preconditioner=self.preconditioner)
        self._restart()

    def _precondition(self) -> None:
        """``z = D^{-1} r`` (node-local; ``z`` is ``r`` itself without a preconditioner)."""
        self.z = self.r if self.apply is None else self.apply(self.r)

    def _decay_norm(self) -> float:
        """Norm in which ``r_k = p_k(M_ff D^{-1}) r_0`` is bounded by ``max |p_k|``: ``||r||_{D^{-1}}``."""
        if self.apply is None:
            return float(np.linalg.norm(self.r))
        # M_ff D^{-1} is self-adjoint in the D^{-1} inner product, not in the Euclidean one
        return float(np.sqrt(max(float(np.vdot(self.r, self.z)), 0.0)))

    def _restart(self) -> None:
        """New cycle from the current estimate (one product for the true residual)."""
        self.r = self.c - self.op(self.x)
        self._precondition()
        theta, delta = (self.b + self.a) / 2, (self.b - self.a) / 2
        self.sigma, self.delta = theta / delta, delta
        self.rho = 1.0 / self.sigma
        self.d = self.z / theta
        self.k, self.r0 = 0, self._decay_norm()
        self.cycle = max(self.cycle_min, int(np.ceil(np.sqrt(self.b / self.a))))
        self.next_check = self.cycle

    def step(self) -> float:
        # Saad (2003) Algorithm 12.1 with the preconditioned residual z = D^{-1} r in the update
        self.x = self.x + self.d
        self.r = self.r - self.op(self.d)
        self._precondition()
        rho = 1.0 / (2.0 * self.sigma - self.rho)
        self.d = rho * self.rho * self.d + (2.0 * rho / self.delta) * self.z
        self.rho, self.k = rho, self.k + 1
        rel = self.relative_bound(float(np.linalg.norm(self.r)))
        if self.adaptive and self.k == self.next_check:
            self._adapt()
        return rel

    def verification_failed(self) -> None:
        # the recursive residual drifted from the true one: restart from the true residual
        self.count(self.structure.product_cost())
        self._restart()

    def default_budget(self, bound0: float) -> int:
        return 1_000_000

    def _adapt(self) -> None:
        """End of a cycle: one reduction of ``||r||``; lower ``a`` if the decay shows modes below it.

        ``k`` counts the steps since the last restart, so with ``restart="update"`` (no restart while
        ``a`` holds) the check compares the whole polynomial since then with ``1 / T_k``.
        """
        self.count(self.reduction)
        self.info["cycles"] += 1
        q = self._decay_norm() / max(self.r0, np.finfo(float).tiny)
        x0 = (self.b + self.a) / (self.b - self.a)
        t0 = np.cosh(self.k * np.arccosh(x0))  # 1 / T_k(x0): bound for modes in [a, b]
        updated = bool(0 < q and q * t0 > 2.0)
        if updated:
            # the slowest mode obeys T_k(x(lam)) / T_k(x0) = q: solve for lam below a
            xs = np.cosh(np.arccosh(min(q * t0, t0)) / self.k)
            lam = ((self.b + self.a) - xs * (self.b - self.a)) / 2
            self.a = max(0.8 * lam, self.a * 1e-3, np.finfo(float).eps * self.b)
            self.info["bound_updates"] += 1
        # a restart discards the polynomial built so far (about 40 % more steps with cycles of
        # sqrt(b / a) on an exact interval); keep it while a holds, unless T_k nears overflow
        if self.restart == "cycle" or updated or (self.k + self.cycle) * np.arccosh(x0) > 300.0:
            self.count(self.structure.product_cost())  # the restart's true residual
            self._restart()
        else:
            self.next_check += self.cycle

    def estimate(self) -> np.ndarray:
        return self.x


def solve_chebyshev(anchored: AnchoredSystem, *, bounds: tuple[float, float] | None = None,
                    adaptive: bool = True, tolerance: float = DEFAULT_TOLERANCE, max_iterations: int = 1_000_000,
                    check: bool = False, initial: ArrayLike | None = None,
                    seed: int | np.random.Generator | None = 0, preconditioner: str = "none",
                    restart: str | None = None, **options: Any) -> Solution:
    """Locate the free nodes by neighbour-only Chebyshev semi-iteration.

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints, anchors and anchor positions.
    bounds : (float, float), optional
        Spectral interval ``(a, b)`` of ``M_ff``.  Default: ``b`` the
        Gershgorin bound, ``a`` the smallest Ritz value of 8 neighbour-only
        moment steps (:func:`neighbour_spectral_bounds`), then lowered adaptively.
    adaptive : bool
        Restart in cycles of ``max(cycle_min, sqrt(b / a))`` steps; at the end
        of each, one reduction of ``||r||`` compares the decay with the bound
        ``1 / T_k`` of the interval and, when slower, moves ``a`` to the
        eigenvalue that explains the observed decay (times 0.8).
    tolerance : float
        On the relative error bound ``||M_ff x + M_fa p_a|| / (lambda_lower
        extent)`` (:mod:`optloc.distributed.base`), verified with the true
        residual before stopping.
    max_iterations : int
    check : bool
        Refuse a non-localizable system first by the closed form's verdict
        (a centralized factorization, so off by default: the method itself
        is neighbour-only).  Without it a singular ``M_ff`` is still refused
        (``NotLocalizableError``) by the spectral computation behind the
        error bound, which names only the free nodes in no constraint.
    initial : array_like, optional
        ``(n, 3)`` or ``(n_f, 3)`` start (default zeros).
    seed : None, int or Generator
        Start vector of the spectral estimate.
    restart : {"cycle", "update"}, optional
        With ``adaptive``: restart the recurrence (one product for the true
        residual) at the end of every cycle (``"cycle"``), or only when the
        check lowers ``a`` (``"update"``; the check then covers every step
        since the last restart).  Default ``"update"`` (``"cycle"`` took
        1.2-1.7x the steps: ``benchmarks/PRECONDITIONING.md``).
    preconditioner : {"none", "block_jacobi"}
        ``"none"`` (default): the papers' gradient law, accelerated.
        ``"block_jacobi"``: iterate on ``D^{-1} M_ff`` (``D`` each node's own
        3 x 3 block of ``M_ff``, :func:`jacobi_scaling`; node-local, so a step
        costs the same messages and rounds); ``bounds`` are then of its
        spectrum, that of ``S = D^{-1/2} M_ff D^{-1/2}``.  The rate follows
        ``kappa(S)``: invariant to a per-node rescaling of the unknowns, far
        less sensitive to the spread of degrees and constraint weights.
    **options
        :class:`~optloc.distributed.base.IterativeMethod` options.

    Returns
    -------
    Solution
        ``error_bound``: the relative distance bound at the estimate (status
        ``"optimal"`` when at most ``tolerance``; the same bound on
        ``||M_ff x + M_fa p_a||`` whatever the preconditioner).  ``info``:
        messages, rounds (estimate, restarts and reductions included),
        ``bounds`` used last, ``cycles``, ``bound_updates``,
        ``lambda_lower``, ``preconditioner``.

    Raises
    ------
    NotLocalizableError
        When ``M_ff`` is singular.
    ConvergenceError
        When the iteration diverges (an upper bound below ``lambda_max``).

    References
    ----------
    Golub & Varga (1961), Chebyshev semi-iterative methods; Saad (2003),
    Iterative Methods for Sparse Linear Systems, Algorithm 12.1.  The system
    is fang2020-mixed-measurements (42).

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> from optloc.system import ConstraintSystem
    >>> b = ConstraintBatch([[0, 1, 2], [1, 2, 3]], weights=[[1., -2, 1], [1, -2, 1]])
    >>> sol = solve_chebyshev(ConstraintSystem([b], 4).anchored([0, 3], [[0, 0, 0], [3, 6, 9]]))
    >>> sol.status, bool(sol.error_bound <= 1e-8), np.round(sol.positions[1:3], 6).tolist()
    ('optimal', True, [[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]])
    >>> sol = solve_chebyshev(ConstraintSystem([b], 4).anchored([0, 3], [[0, 0, 0], [3, 6, 9]]),
    ...                       preconditioner="block_jacobi")
    >>> sol.status, np.round(sol.positions[1:3], 6).tolist()
    ('optimal', [[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]])
    """
    choice(preconditioner, "preconditioner", PRECONDITIONERS)  # before the closed form of check=True
    if restart is not None:
        choice(restart, "restart", RESTARTS)
    if check:
        solve_closed_form(anchored)  # raises NotLocalizableError, naming the nodes
    method = Chebyshev(anchored, bounds=bounds, adaptive=adaptive, seed=seed, tolerance=tolerance,
                       max_iterations=max_iterations, check=check, preconditioner=preconditioner, restart=restart,
                       **options)
    sol = method.solve(initial)
    sol.info["bounds"] = (method.a, method.b)
    return sol

"""Neighbour-only consensus ADMM on the constraints ``sum_j W_j p_j = 0``.

The cost ``J(p) = sum_c ||sum_j W_cj p_j||^2`` splits over constraints.  The
owner of constraint ``c`` keeps a local copy ``z_cj`` of every free position
the constraint touches (anchors are fixed data ``b_c = sum_{j anchor} W_cj p_j``)
and a scaled dual ``u_cj``; node ``j`` keeps its estimate ``x_j``
(Boyd et al. 2011, section 7.1, global consensus with local variables; over-
relaxation, section 3.4.3, with ``alpha``):

* owner:  ``z_c = argmin ||A_c z + b_c||^2 + rho_c/2 ||z - (x_c - u_c)||^2``,
  by the Woodbury identity ``z_c = v_c - A_c^T g_c`` with ``v_c = x_c - u_c``,
  ``g_c = S_c^{-1} (A_c v_c + b_c)`` and the ``r x r`` matrix
  ``S_c = rho_c/2 I + A_c A_c^T`` (``(rho_c/2 + |w_c|^2) I`` for scalar weights);
* relaxed copy ``zh_c = alpha z_c + (1 - alpha) x_c``;
* node:   ``x_j = sum_c rho_c (zh_cj + u_cj) / R_j``, ``R_j = sum_{c ni j} rho_c``
  (the mean of what its owners send, for one ``rho``);
* owner:  ``u_c += zh_c - x_c`` (with the new ``x``).

**Vectorized form.**  Nothing per (constraint, member) slot is needed: after
the first iteration ``sum_c rho_c u_cj = 0`` at every node, so the node update
is ``x_j <- x_j - alpha t_j / R_j`` with the owners' messages
``t = sum_c A_c^T rho_c g_c``, and ``u_c`` enters only through ``a_c = A_c u_c``
(``r`` numbers per constraint), which obeys
``a_c <- s_c - s_c' + (1 - alpha) a_c - alpha A_c A_c^T g_c`` with
``s_c = A_c x_c`` before and ``s_c'`` after the node update.  One iteration is
one product ``s = C x`` (members to owners), the small solves ``g = S^{-1}
(s - a + b)`` (diagonal for scalar constraints, one block-diagonal sparse
product for blocks) and one product ``t = C^T (rho g)`` (owners to members):
the same two rounds, the same iterates to rounding
(``tests/test_admm.py`` keeps the slot-by-slot form as the reference).

**Penalties.**  ``penalty="uniform"``: one ``rho`` (default
:func:`default_rho`); ``penalty="scaled"``: ``rho_c = rho * n_c`` with ``n_c``
the mean squared row norm of constraint ``c``'s free part (``|w_c|^2`` for
scalar weights), which each owner knows, so no reduction picks it (each
owner's prox is unchanged when its constraint's weights are scaled, and the
iterates when all are).  For
scalar constraints with scaled penalties ``rho_c S_c^{-1}`` is the constant
``rho / gamma`` (``gamma = rho/2 + 1``) and the per-constraint state
collapses to node sums ``ah_j = sum_c w_cj a_c``: with ``q = K_ff x + K_fa p_a``
(``K = C^T C``, the neighbour-only product of the gradient law),
``t = rho / gamma (q - ah)`` and
``ah <- q - q' + (1 - alpha) ah - alpha / gamma (q - ah)`` (``form="nodes"``, the
default then): one product per iteration, which is also the error bound's.

**Warm start.**  ``initial`` sets ``x``; ``dual_start="fitted"`` also sets the
duals to those of a minimizer at ``x``, ``u_c = -(2 / rho_c) A_c^T r_c(x)``
(``r_c`` the residual), so a previous solution restarts near the fixed point
when measurements change (``"zero"``: ``u = 0``, the default).

Stops, as every iterative method (:mod:`optloc.distributed.base`), when the
error bound ``||M_ff x + M_fa p_a|| / (lambda_lower extent)`` at the node
estimates ``x`` is at most ``tolerance``: Boyd's primal and dual residual
test (section 3.3) says when the iteration has settled, not how far ``x`` is
from the minimizer (at a loose tolerance it stopped 10 % of the extent away on
fang2020 Fig. 5).  With ``adaptive=True`` the primal residual
``||u^{k+1} - u^k||`` and dual residual ``rho ||x^{k+1} - x^k||`` (per copy;
both weighted by ``rho_c / rho``) drive residual balancing and are reported
(``info["primal"]``, ``info["dual"]``), from node and constraint sums
(``u = P D - A^T H``).  The fixed point is the minimizer of ``J``, the closed form.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike

from .._utils.checks import choice
from ..exceptions import InputError
from ..solvers.closed_form import solve_closed_form
from ..solvers.result import Solution
from ..system import AnchoredSystem
from .base import DEFAULT_TOLERANCE, Cost, IterativeMethod
from .blocks import ConstraintBlock, StackedRows, block_diagonal

__all__ = ["ADMM", "solve_admm", "default_rho", "RHO_SCALE", "SCALED_RHO", "PENALTIES"]

#: Default penalty: ``rho = RHO_SCALE * median_c ||A_c||_F^2 / k_c``, the mean
#: squared block norm of a constraint, which makes ADMM invariant to scaling
#: the weights; the factor 0.3 was best or near best on the bundled problems
#: (iterations to tolerance 1e-9 at 0.1, 0.3, 1, 3, 10 times the scale).
RHO_SCALE = 0.3
#: Default factor of ``penalty="scaled"``: ``rho_c = SCALED_RHO * n_c``; best of 0.003-0.05 on the 10^3
#: relative-position network (benchmarks/ADMM.md), near the uniform default 0.3 |w|^2 / k for k about 15-30.
SCALED_RHO = 0.01
#: The penalty choices of :func:`solve_admm`.
PENALTIES = ("uniform", "scaled")


def _mul(a: sp.spmatrix, x: np.ndarray) -> np.ndarray:
    """``a`` applied to each coordinate row of ``x`` ``(3, n)``: three single-vector products.

    Three ``csr_matvec`` calls on contiguous rows run faster than one
    ``csr_matvecs`` on an ``(n, 3)`` array (about 0.6 of its time here).
    """
    return np.stack([a @ x[0], a @ x[1], a @ x[2]])


class ADMM(IterativeMethod):
    """Consensus ADMM (see module docstring); use :func:`solve_admm`.

    Extra parameters: ``rho`` (None: the default of ``penalty``), ``penalty``
    (``"uniform"`` or ``"scaled"``), ``relaxation`` (``alpha``), ``dual_start``
    (``"zero"`` or ``"fitted"``), ``form`` (``"auto"``, ``"rows"`` or ``"nodes"``:
    how the same iterates are computed), ``adaptive`` (residual balancing,
    Boyd (3.13): multiply every penalty by ``tau`` when the primal residual
    exceeds ``mu`` times the dual one, divide in the opposite case, at most
    ``adapt_iterations`` times); the rest are
    :class:`~optloc.distributed.base.IterativeMethod`'s.
    """

    method = "admm"
    exact_measure = True  # step() evaluates the gradient at the new node estimates

    def __init__(self, anchored: AnchoredSystem, *, rho: float | None = None, adaptive: bool = False,
                 mu: float = 10.0, tau: float = 2.0, adapt_iterations: int = 1000, penalty: str = "uniform",
                 relaxation: float = 1.0, dual_start: str = "zero", form: str = "auto", **options: Any) -> None:
        super().__init__(anchored, **options)
        system = anchored.system
        if rho is not None and not rho > 0:
            raise InputError(f"rho: expected a positive penalty, got {rho}")
        if not (mu > 1 and tau > 1):
            raise InputError(f"mu, tau: expected numbers above 1, got mu={mu}, tau={tau}")
        if not 0 < relaxation < 2:
            raise InputError(f"relaxation: expected alpha in (0, 2), got {relaxation}")
        self.penalty = choice(penalty, "penalty", PENALTIES)
        self.dual_start = choice(dual_start, "dual_start", ("zero", "fitted"))
        form = choice(form, "form", ("auto", "rows", "nodes"))
        self.adaptive, self.mu, self.tau, self.adapt_iterations = bool(adaptive), mu, tau, int(adapt_iterations)
        self.alpha = float(relaxation)
        nf = self.part.free.size
        fidx = np.full(system.n, -1)
        fidx[self.part.free] = np.arange(nf)
        pa_full = np.zeros((system.n, 3))
        pa_full[self.part.anchors] = self.pa
        self.blocks = [ConstraintBlock(b, fidx, pa_full) for b in system.batches]
        rows = StackedRows(self.blocks, nf)
        self.copies = np.asarray(rows.incidence_s.sum(axis=1) + rows.incidence_b.sum(axis=1)).ravel()
        if self.penalty == "uniform":
            self.rho = default_rho(self.blocks) if rho is None else float(rho)
            base_s, base_b = np.ones(rows.m_s), np.ones(rows.m_b)
        else:
            self.rho = SCALED_RHO if rho is None else float(rho)
            base_s, base_b = rows.row_norms()
        nodes_ok = self.penalty == "scaled" and not self.adaptive and rows.m_s > 0
        if form == "nodes" and not nodes_ok:
            raise InputError("form: 'nodes' needs penalty='scaled', adaptive=False and scalar constraints")
        self.form = "nodes" if nodes_ok and form != "rows" else "rows"
        self._setup_rows(rows, base_s, base_b)

    def _setup_rows(self, rows: StackedRows, base_s: np.ndarray, base_b: np.ndarray) -> None:
        """Matrices of the kernels; a constraint with a zero penalty (no free weight under ``"scaled"``) is inert."""
        keep_s, keep_b = base_s > 0, base_b > 0
        row_b = np.repeat(keep_b, rows.r)
        self.C = rows.C[keep_s].tocsr()
        self.C_t = self.C.T.tocsr()
        self.b_s, self.ww, self.base_s = rows.b_s[keep_s].T.copy(), rows.ww[keep_s], base_s[keep_s]
        self.inc_s = rows.incidence_s[:, keep_s].tocsr()
        self.G = rows.G[row_b].tocsr()
        self.G_t = self.G.T.tocsr()
        self.b_b, self.base_b, self.r_b = rows.b_b[row_b], base_b[keep_b], rows.r[keep_b]
        self.aat_b = [a[keep] for a, keep in zip(rows.aat, np.split(keep_b, np.cumsum([a.shape[0] for a in rows.aat])))]
        self.AAT_b = block_diagonal(self.aat_b)
        self.inc_b = rows.incidence_b[:, keep_b].tocsr()
        self.has_s, self.has_b = self.C.shape[0] > 0, self.G.shape[0] > 0
        # the error bound's gradient M_ff x + M_fa p_a, on the smaller normal matrices (monitoring)
        self.K = (self.C_t @ self.C).tocsr()
        self.f_s = _mul(self.C_t, self.b_s)
        self.M_b = (self.G_t @ self.G).tocsr()
        self.f_b = (self.G_t @ self.b_b).reshape(-1, 3).T.copy() if self.has_b else np.zeros((3, self.C.shape[1]))
        self._factor()

    def _factor(self) -> None:
        """Per-constraint penalties, ``S_c^{-1} = (rho_c / 2 I + A_c A_c^T)^{-1}`` and the node weights ``R_j``."""
        self.rho_s, self.rho_b = self.rho * self.base_s, self.rho * self.base_b
        self.rho_rows_b = np.repeat(self.rho_b, self.r_b)
        self.sinv_s = 1.0 / (0.5 * self.rho_s + self.ww)
        invs, off = [], 0
        for a in self.aat_b:
            m, r = a.shape[0], a.shape[1]
            # m blocks of r x r (r <= 6 rows per block constraint)
            invs.append(np.linalg.inv(a + 0.5 * self.rho_b[off:off + m, None, None] * np.eye(r)))
            off += m
        self.Sinv_b = block_diagonal(invs)
        self.R = self.inc_s @ self.rho_s + self.inc_b @ self.rho_b
        # "nodes" form: rho_c = beta |w_c|^2 makes rho_c S_c^{-1} the constant beta / gamma, gamma = beta / 2 + 1
        self.gamma = 0.5 * self.rho + 1.0

    def step_cost(self) -> Cost:
        return self.structure.owner_exchange_cost()

    # ------------------------------------------------------------ kernels
    def _gradient(self, x: np.ndarray, q: np.ndarray | None = None) -> np.ndarray:
        """``M_ff x + M_fa p_a`` as ``(3, n_f)``; ``q``: its scalar part when already known."""
        g = (_mul(self.K, x) + self.f_s) if q is None else q.copy()
        if self.has_b:
            g += (self.M_b @ x.T.reshape(-1)).reshape(-1, 3).T + self.f_b
        return g

    def _block_apply(self, x: np.ndarray) -> np.ndarray:
        return self.G @ np.ascontiguousarray(x.T).reshape(-1)

    def _block_adjoint(self, y: np.ndarray) -> np.ndarray:
        return (self.G_t @ y).reshape(-1, 3).T

    def _duals(self) -> None:
        """``g_c = S_c^{-1} (A_c v_c + b_c)`` (``A v = s - a``); owners' messages ``t = sum_c A_c^T rho_c g_c``."""
        t = np.zeros_like(self.x)
        if self.has_s and self.form == "nodes":
            t += (self.rho / self.gamma) * (self.q - self.ahat)
        elif self.has_s:
            self.g_s = self.sinv_s * (self.s_s - self.a_s + self.b_s)
            t += _mul(self.C_t, self.rho_s * self.g_s)
        if self.has_b:
            self.g_b = self.Sinv_b @ (self.s_b - self.a_b + self.b_b)
            t += self._block_adjoint(self.rho_rows_b * self.g_b)
        self.t = t

    def start(self, x0: np.ndarray) -> None:
        self.x = np.ascontiguousarray(x0.T)
        fitted = self.dual_start == "fitted"
        grad0 = self._gradient(self.x)
        # fitted duals: u_c = -(2 / rho_c) A_c^T r_c(x0), the multipliers of a minimizer at x0
        self.pu = -2.0 * grad0 if fitted else None  # sum_c rho_c u_cj per node; zero after the first step
        if self.has_s and self.form == "nodes":
            self.q = _mul(self.K, self.x) + self.f_s
            self.ahat = -(2.0 / self.rho) * self.q if fitted else np.zeros_like(self.x)
        elif self.has_s:
            self.s_s = _mul(self.C, self.x)
            self.a_s = -(2.0 / self.rho_s) * self.ww * (self.s_s + self.b_s) if fitted else np.zeros_like(self.s_s)
        if self.has_b:
            self.s_b = self._block_apply(self.x)
            self.a_b = -(2.0 / self.rho_rows_b) * (self.AAT_b @ (self.s_b + self.b_b)) if fitted else \
                np.zeros_like(self.s_b)
        self._duals()
        if self.adaptive:  # u = P D - A^T H (node and constraint terms) for the primal residual
            self.D = np.zeros_like(self.x)
            self.H_s = np.zeros((3, self.C.shape[0]))
            self.H_b = np.zeros(self.G.shape[0])
            if fitted and self.has_s:
                self.H_s = (2.0 / self.rho_s) * (self.s_s + self.b_s)
            if fitted and self.has_b:
                self.H_b = (2.0 / self.rho_rows_b) * (self.s_b + self.b_b)
            self.T = 2.0 * grad0 if fitted else np.zeros_like(self.x)
        self.info.update(rho_initial=self.rho, rho_changes=0, penalty=self.penalty, relaxation=self.alpha,
                         form=self.form, dual_start=self.dual_start)

    def step(self) -> float:
        al = self.alpha
        upd = -al * self.t
        if self.pu is not None:
            upd += (1.0 - al) * self.pu
            self.pu = None
        x_new = self.x + upd / self.R
        q_new = None
        if self.has_s and self.form == "nodes":
            q_new = _mul(self.K, x_new) + self.f_s
            self.ahat = self.q - q_new + (1.0 - al) * self.ahat - (al / self.gamma) * (self.q - self.ahat)
            self.q = q_new
        elif self.has_s:
            s_new = _mul(self.C, x_new)
            self.a_s = self.s_s - s_new + (1.0 - al) * self.a_s - al * self.ww * self.g_s
            self.s_s = s_new
        if self.has_b:
            s_new = self._block_apply(x_new)
            self.a_b = self.s_b - s_new + (1.0 - al) * self.a_b - al * (self.AAT_b @ self.g_b)
            self.s_b = s_new
        if self.adaptive:
            primal, dual = self._residuals(self.x - x_new)
            self.info.update(primal=primal, dual=dual)
            self._balance(primal, dual)
        self.x = x_new
        self._duals()
        return self.relative_bound(float(np.linalg.norm(self._gradient(x_new, q_new))))

    def _residuals(self, delta: np.ndarray) -> tuple[float, float]:
        """Primal ``||u^{k+1} - u^k||`` and dual ``rho ||x^{k+1} - x^k||`` (per copy), penalty-weighted.

        With ``u = P D - A^T H``: ``||P dD - A^T dH||^2`` in the norm weighted by
        ``rho_c / rho`` is ``sum_j R_j |dD_j|^2 - 2 <dD, A^T rho dH> + sum_c rho_c dH_c^T A_c A_c^T dH_c``
        over ``rho``; ``A^T rho dH`` is ``alpha (t - T)`` (``T = A^T rho H`` is kept).
        """
        al = self.alpha
        dd = delta - al * self.D
        p2 = float(np.einsum("j,cj,cj->", self.R, dd, dd)) - 2.0 * al * float(np.vdot(dd, self.t - self.T))
        if self.has_s:
            dh = self.g_s - self.H_s
            p2 += al**2 * float(np.einsum("c,ic,ic->", self.rho_s * self.ww, dh, dh))
            self.H_s = self.H_s + al * dh
        if self.has_b:
            dh = self.g_b - self.H_b
            p2 += al**2 * float(np.vdot(dh, self.rho_rows_b * (self.AAT_b @ dh)))
            self.H_b = self.H_b + al * dh
        self.D = self.D + dd
        self.T = self.T + al * (self.t - self.T)
        dual = float(np.sqrt(self.rho * np.einsum("j,cj,cj->", self.R, delta, delta)))
        return float(np.sqrt(max(p2, 0.0) / self.rho)), dual

    def _balance(self, primal: float, dual: float) -> None:
        if self.info["rho_changes"] >= self.adapt_iterations:
            return
        if primal > self.mu * dual:
            factor = self.tau
        elif dual > self.mu * primal:
            factor = 1.0 / self.tau
        else:
            return
        self.rho *= factor
        # scaled duals u = y / rho; T = A^T rho H is unchanged
        if self.has_s:
            self.a_s, self.H_s = self.a_s / factor, self.H_s / factor
        if self.has_b:
            self.a_b, self.H_b = self.a_b / factor, self.H_b / factor
        self.D = self.D / factor
        self._factor()
        self.info["rho_changes"] += 1

    def default_budget(self, bound0: float) -> int:
        return 100_000

    def estimate(self) -> np.ndarray:
        return self.x.T


def default_rho(blocks: Sequence[ConstraintBlock]) -> float:
    """``RHO_SCALE`` times the median over constraints of the mean squared free block norm."""
    scales = np.concatenate([bt.scale() for bt in blocks]) if blocks else np.ones(1)
    return RHO_SCALE * float(np.median(scales))


def _norm(a: np.ndarray) -> float:
    return float(np.sqrt(np.einsum("ij,ij->", a, a)))


def solve_admm(anchored: AnchoredSystem, *, rho: float | None = None, adaptive: bool = False,
               tolerance: float = DEFAULT_TOLERANCE, max_iterations: int = 100_000, check: bool = False,
               initial: ArrayLike | None = None, penalty: str = "uniform", relaxation: float = 1.0,
               dual_start: str = "zero", **options: Any) -> Solution:
    """Locate the free nodes by neighbour-only consensus ADMM.

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints, anchors and anchor positions (any constraints:
        scalar or block, mixed).
    rho : float, optional
        ``penalty="uniform"``: the penalty, default ``RHO_SCALE`` times the
        median mean squared block norm of the constraints.
        ``penalty="scaled"``: the factor of each constraint's mean squared
        row norm, default :data:`SCALED_RHO`.
    adaptive : bool
        Residual balancing (Boyd et al. 2011, (3.13)), ``mu=10, tau=2``.
    tolerance : float
        On the relative error bound ``||M_ff x + M_fa p_a|| / (lambda_lower
        extent)`` (:mod:`optloc.distributed.base`).
    max_iterations : int
    check : bool
        Refuse a non-localizable system first by the closed form's verdict
        (a centralized factorization, so off by default: the method itself
        is neighbour-only).  Without it a singular ``M_ff`` is still refused
        (``NotLocalizableError``) by the spectral computation behind the
        error bound, which names only the free nodes in no constraint.
    initial : array_like, optional
        ``(n, 3)`` or ``(n_f, 3)`` start (default zeros), e.g. the positions
        of a previous solve.
    penalty : {"uniform", "scaled"}
        One penalty for all constraints, or ``rho_c`` proportional to each
        constraint's mean squared row norm (module docstring).
    relaxation : float
        Over-relaxation ``alpha`` in ``(0, 2)`` (1: none; Boyd et al. 2011, 3.4.3).
    dual_start : {"zero", "fitted"}
        Duals at the start: zero, or those of a minimizer at ``initial``
        (a warm start from a previous solution).
    **options
        ``mu, tau, adapt_iterations``, ``form`` (``"auto"``, ``"rows"``,
        ``"nodes"``: the computation of the same iterates) and the
        :class:`~optloc.distributed.base.IterativeMethod` options
        (``truth, history_every, edges, on_divergence, callback``...).

    Returns
    -------
    Solution
        ``error_bound`` (status ``"optimal"`` when at most ``tolerance``);
        ``info`` holds messages, rounds (two per iteration), errors, ``rho``
        (last), ``penalty``, ``relaxation``, ``form``, ``dual_start``, and
        with ``adaptive`` the last ``primal`` and ``dual`` residuals.

    Raises
    ------
    NotLocalizableError
        When ``M_ff`` is singular (nodes named only with ``check``).

    References
    ----------
    Boyd, Parikh, Chu, Peleato, Eckstein (2011), Distributed optimization and
    statistical learning via ADMM, (3.12)-(3.13), (7.6).  The cost is
    fang2020-mixed-measurements (39).

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> from optloc.system import ConstraintSystem
    >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    >>> sol = solve_admm(ConstraintSystem([b], 3).anchored([0, 2], [[0, 0, 0], [2, 4, 6]]))
    >>> sol.status, np.round(sol.positions[1], 6).tolist(), sol.info["rounds_per_step"]
    ('optimal', [1.0, 2.0, 3.0], 2)
    >>> warm = solve_admm(ConstraintSystem([b], 3).anchored([0, 2], [[0, 0, 0], [2, 4, 6.2]]),
    ...                   initial=sol.positions, dual_start="fitted", penalty="scaled", relaxation=1.5)
    >>> warm.status, np.round(warm.positions[1], 6).tolist(), warm.info["form"]
    ('optimal', [1.0, 2.0, 3.1], 'nodes')
    """
    if check:
        solve_closed_form(anchored)  # raises NotLocalizableError, naming the nodes
    method = ADMM(anchored, rho=rho, adaptive=adaptive, tolerance=tolerance, max_iterations=max_iterations,
                  check=check, penalty=penalty, relaxation=relaxation, dual_start=dual_start, **options)
    sol = method.solve(initial)
    sol.info["rho"] = method.rho
    return sol

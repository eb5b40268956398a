"""Maximum-likelihood refinement on the raw measurements, with the local frames as nuisance parameters.

:func:`refine` minimizes

    C(p, Q) = 1/2 sum_records c_k^2 rho(z_k / c_k^2),   z_k = sum_rows w (y - h(p, Q))^2,

over the free positions ``p`` and the frames ``Q`` of every node with a
frame-dependent record (anchors included: their frames are nuisances too),
anchors fixed.  ``h`` is the one measurement model
(:func:`optloc.measurements.exact_values`), ``y`` the record values, ``w``
the row weights of the Fisher information (:func:`~optloc.accuracy.fisher.row_weights`:
``1 / s^2``, ``2 / s^2`` per row of bearings and gravity, relative noise
``(|y| s)^2`` for ratios), so ``z_k`` is the record's squared normalized
residual, about chi-square with :data:`RECORD_DOF` degrees of freedom under
its sigma.  With ``rho(u) = u`` ("linear") this is maximum likelihood under
the simulator's Gaussian noise.

Sigmas.  A record without sigma (NaN) takes ``sigma[kind]`` when given;
otherwise the median sigma of the kind's records that have one; otherwise
:data:`DEFAULT_RELATIVE_SIGMA` in the kind's unit (radians for angles,
bearings and gravity, relative for ratios, times the median edge length of
the initial estimate for distances and relative positions).  A record with
sigma 0 is exact: it gets the large finite weight of
:data:`~optloc.accuracy.fisher.EXACT_WEIGHT` (as in the Fisher information,
never a division by zero) and the plain quadratic loss.

Robust losses act on whole records, never on derived constraints:
``"huber"`` (``rho = u`` for ``u <= 1``, ``2 sqrt(u) - 1`` above) and
``"cauchy"`` (``rho = log(1 + u)``).  ``f_scale`` (default
:data:`DEFAULT_F_SCALE` = 3) is the threshold in sigmas for a scalar record;
a record of ``d`` degrees of freedom uses the chi-square(``d``) quantile with
the same tail probability as ``f_scale^2`` under chi-square(1), so every kind
is down-weighted at the same rarity (0.27 % of the records at 3 sigma).
The robust cost is minimized by iteratively reweighted Gauss-Newton
(weights ``rho'(z / c^2)``, recomputed at every iteration).

Rotations.  A frame is updated on the right, ``Q <- Q exp([w]_x)``, the
parametrization of :mod:`~optloc.accuracy.jacobian`, so ``w`` is a small
rotation in the node's own frame and the Jacobian's frame columns are used as
they are, at the current frames (re-centred after every step).

Engine.  ``engine="lm"`` (the default) is a Levenberg-Marquardt loop on the
project's sparse factorization: the damped normal equations
``(J^T W J + lambda D) dx = J^T W r`` (``D`` the diagonal of ``J^T W J``, Nielsen's
update of ``lambda``), with the frame unknowns eliminated first by their
3 x 3 block Schur complement (each frame appears only in its own node's
records) and the reduced position system factored by
:func:`optloc.linalg.factor.splu_spd` (nested dissection above 2,000
unknowns); from :data:`ITERATIVE_MIN` unknowns up it is solved instead by
conjugate gradients preconditioned by a lagged factor of its frames-fixed
block (:class:`_StepSolver`: 207 s to 21 s at 10^4 relative-position
nodes, same optimum).  ``engine="scipy"`` runs :func:`scipy.optimize.least_squares`
(``method="trf"``, sparse callable Jacobian, ``tr_solver="lsmr"``,
``x_scale="jac"``) on ``x = (p, w)`` with ``Q = Q_0 exp([w]_x)`` (the frame
columns multiplied by the right Jacobian of SO(3)); its robust losses act on
residual components, not records.  Measured on this machine (2 cores, two
benchmark processes at once; mixed network of mean degree 12, realistic
noise, from the truth perturbed by 0.5 per coordinate, quadratic loss, same
final cost; ``python benchmarks/bench_refine.py --engines``):

==========  ========================  ==============================
free nodes  ``lm``: s (iterations)    ``scipy`` trf: s (evaluations)
==========  ========================  ==============================
200         1.6 (6)                   12.3 (20)
1,000       21 (12)                   345 (200, budget exhausted)
==========  ========================  ==============================

The trust-region subproblem of ``trf`` is solved by LSMR on the whitened
Jacobian, whose condition number is that of the network (10^3-10^4 here), so
each of its iterations costs hundreds of sparse products, and it needs more
iterations than a factored Gauss-Newton step (which converges quadratically
on these small-residual problems).  Ceres (``pyceres``) and GTSAM would need
the model and its Jacobians rewritten as their factors; the factored loop
reuses :func:`~optloc.accuracy.jacobian.measurement_jacobian` as it is.

Stopping rule.  After an accepted step the fit has converged (status
``"optimal"``, or ``"partial"`` with unlocated nodes) when no position moved
by more than ``tolerance`` times the median edge length ``L`` and no frame
by more than ``tolerance`` radians, or the cost fell by less than
``tolerance^2`` relative; ``max_iterations`` steps (accepted or not) without
that give ``"max_iterations"``.

Nodes left unlocated.  Free nodes with NaN in ``initial_positions`` are
judged first: the measurement Jacobian (frames as nuisances) at a placement
where they are drawn at random in the box of the located nodes (seeded) gives
the nodes the measurements determine (:func:`~optloc.accuracy.identifiability.identifiability`).
With ``locate_undetermined`` the located nodes are first fitted alone (on
the records among them, so that the others are placed from positions at the
accuracy of the measurements, not of the start), then the nodes with ranges
(distances, ratios) to four or more of them are placed by multilateration
and mirror-ambiguous groups by their joint fit
(:func:`~optloc.accuracy.stitch.place_by_ranges`), then the rest in waves
from the nodes located so far (:func:`initial_guesses`), each wave refined
alone with everything else fixed; then all are refined together.  The others stay NaN and
are listed in ``Solution.unlocalizable``; records that touch them are left
out.

After the fit.  ``info`` holds the normalized residual of every record, a
chi-square test of the whole fit, the records whose residuals are
implausible under their sigma (Bonferroni at ``outlier_alpha``), and the
per-node standard deviations from the inverse Fisher information at the
estimate (:func:`~optloc.accuracy.crb.crb`; keys in :func:`refine`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import replace

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import scipy.stats as st
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .._utils.checks import as_float_array, as_seed_rng, choice, positive
from ..data_types import ArrayLike, Seed
from ..exceptions import DegenerateNeighbourhoodError, InputError, SolverError
from ..linalg.factor import splu_spd
from ..measurements import Measurements, MeasurementTable, exact_values
from ..solvers.result import MAX_ITERATIONS, OPTIMAL, PARTIAL, Solution
from .crb import crb
from .fisher import DEFAULT_RELATIVE_SIGMA, EXACT_WEIGHT, row_weights
from .frames import estimate_frames
from .jacobian import FRAME_KINDS, VALUE_DIM, measurement_jacobian
from .stitch import RANGE_KINDS, place_by_ranges, stitched_start
from .sync import DIRECTION_KINDS, frame_start

__all__ = ["refine", "refinement_start", "initial_guesses", "LOSSES", "ENGINES", "RECORD_DOF", "DEFAULT_F_SCALE",
           "DEFAULT_RELATIVE_SIGMA", "OUTLIER_ALPHA"]

#: Robust losses on records (module docstring).
LOSSES = ("linear", "huber", "cauchy")
#: Optimization engines (module docstring).
ENGINES = ("lm", "scipy")
#: Degrees of freedom of a record's normalized residual: bearings and gravity are unit vectors.
RECORD_DOF = {"relative_position": 3, "bearing": 2, "gravity": 2, "distance": 1, "angle": 1, "ratio": 1,
              "z_angle": 1, "ray_plane_angle": 1}
#: Robust-loss threshold in sigmas of a scalar record.
DEFAULT_F_SCALE = 3.0
#: Family-wise probability of naming a record an outlier when every record follows its sigma.
OUTLIER_ALPHA = 0.01
#: Multilateration is used when the smallest singular value of its system exceeds this fraction of the largest.
MULTILATERATION_RCOND = 0.05
#: Offsets (relative to the neighbours' spread) of the starts of a wave's nodes placed at the mean of
#: their neighbours (rule 4 of :func:`initial_guesses`); each node keeps the start that fits its records best.
MULTISTART = (0.1, 0.5, 1.0, 1.0)
#: A node joins a wave when the records it shares with located nodes have this many degrees of freedom.
WAVE_SUPPORT = 4
#: Iterations of each initialization wave (its nodes alone, the rest fixed).
WAVE_ITERATIONS = 30
#: A candidate start must locate this share of the free nodes the best-covering one locates (:func:`refinement_start`).
START_COVERAGE = 0.8
#: A start whose records' median normalized residual (per degree of freedom) is at most this fits about as
#: well as the noise allows (sqrt of the median of chi2(1) is 0.67): costlier starts are not computed.
GOOD_START_MISFIT = 1.5
#: Rounds of re-placing the nodes whose records mostly fail after the fit (:func:`_repair`).
REPAIR_ROUNDS = 2
#: Share of a node's records beyond the robust threshold at which :func:`_repair` re-places it.
MISPLACED_SHARE = 0.25
#: Reduced position systems with at least this many unknowns are solved by preconditioned CG (:class:`_StepSolver`).
ITERATIVE_MIN = 9000
#: Relative residual of the CG steps: ``min(CG_FORCING, max(CG_RTOL, |g| / |g_0|))`` (an inexact Newton forcing
#: term: loose while the gradient is large, tight near the optimum); and the CG iterations after which the
#: lagged preconditioner is refreshed.
CG_RTOL = 1e-6
CG_FORCING = 1e-2
CG_MAXITER = 60
#: Step tolerance of the fit of the located nodes before the others are placed (:func:`_prefit`): it only
#: feeds their placement, and the joint fit converges after it.
PREFIT_TOLERANCE = 1e-3
_LENGTH_KINDS = ("relative_position", "distance")


# ------------------------------------------------------------------ records and weights
def _involved(t: MeasurementTable) -> np.ndarray:
    """``(m, 1 + k)`` every node a record touches (measuring node first)."""
    to = t.to.reshape(len(t), -1)
    return np.column_stack([t.at, to])


def _subset(meas: Measurements, keep_nodes: np.ndarray,
            touching: np.ndarray | None = None) -> tuple[Measurements, np.ndarray]:
    """The records whose nodes are all in ``keep_nodes`` (mask), and their global ids in ``meas``.

    With ``touching`` (mask), only those of them that involve one of its nodes.
    """
    tables, ids = {}, []
    for (kind, t), off in zip(meas.tables.items(), meas.offsets.values()):
        nodes = _involved(t)
        keep = keep_nodes[nodes].all(axis=1)
        if touching is not None:
            keep &= touching[nodes].any(axis=1)
        if keep.any():
            tables[kind] = MeasurementTable(kind, t.at[keep], t.to[keep], t.value[keep], t.sigma[keep],
                                            t.source_index[keep])
            ids.append(off + np.flatnonzero(keep))
    sub = Measurements.__new__(Measurements)  # the records were validated once already
    sub.network, sub.tables = meas.network, tables
    sub._starts = np.concatenate([[0], np.cumsum([len(t) for t in tables.values()])]).astype(np.int64)
    sub._cache = {}
    return sub, (np.concatenate(ids) if ids else np.empty(0, np.int64))


def _fill_sigmas(meas: Measurements, sigma: Mapping[str, float] | None, length: float) -> dict:
    """Kind -> sigma for the records without one (module docstring)."""
    sigma = dict(sigma or {})
    out = {}
    for kind, t in meas.tables.items():
        s = t.sigma.astype(float)
        if not np.isnan(s).any():
            continue
        if kind in sigma:
            out[kind] = float(sigma[kind])
        elif np.isfinite(s).any():
            out[kind] = float(np.median(s[np.isfinite(s)]))
        else:
            out[kind] = DEFAULT_RELATIVE_SIGMA * (length if kind in _LENGTH_KINDS else 1.0)
    return out


def _flat_values(meas: Measurements) -> np.ndarray:
    return np.concatenate([t.value.reshape(-1) for t in meas.tables.values()]) if meas.tables else np.empty(0)


def _model(meas: Measurements, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    vals = [exact_values(k, t.at, t.to, p, q).reshape(-1) for k, t in meas.tables.items()]
    return np.concatenate(vals) if vals else np.empty(0)


def _median_edge(net, p: np.ndarray) -> float:
    e = net.edges
    if not len(e):
        return 1.0
    d = np.linalg.norm(p[e[:, 1]] - p[e[:, 0]], axis=1)
    d = d[np.isfinite(d) & (d > 0)]
    return float(np.median(d)) if d.size else 1.0


class _Fit:
    """Fixed data of one fit: records, values, weights, per-record bookkeeping and the loss."""

    def __init__(self, meas: Measurements, p: np.ndarray, q: np.ndarray, sigma: dict, loss: str, f_scale: float):
        self.meas = meas
        self.y = _flat_values(meas)
        kinds = [k for k, t in meas.tables.items() for _ in range(len(t))]
        self.kind = np.array(kinds, dtype=object)
        dim = np.array([VALUE_DIM[k] for k in kinds], np.int64)
        self.row_record = np.repeat(np.arange(dim.size), dim)
        self.dof = np.array([RECORD_DOF[k] for k in kinds], np.int64)
        jac = measurement_jacobian(meas, p, q, colinear="clip")
        # ratio noise is relative to the measured ratio: fixed weights during the fit
        self.w, self.n_exact, _ = row_weights(meas, replace(jac, values=self.y), sigma, EXACT_WEIGHT)
        s_rec = np.concatenate([np.where(np.isnan(t.sigma), sigma.get(k, np.nan), t.sigma)
                                for k, t in meas.tables.items()]) if meas.tables else np.empty(0)
        self.exact = s_rec == 0
        self.loss = loss
        # per-record threshold on z: the chi2(dof) quantile with the tail of f_scale^2 under chi2(1)
        tail = st.chi2.sf(f_scale**2, 1)
        c2 = {d: float(st.chi2.isf(tail, d)) for d in np.unique(self.dof).tolist()}
        self.c2 = np.array([c2[d] for d in self.dof.tolist()]) if self.dof.size else np.empty(0)

    def z(self, h: np.ndarray) -> np.ndarray:
        """Squared normalized residual per record."""
        r = self.y - h
        return np.bincount(self.row_record, self.w * r * r, minlength=self.dof.size)

    def cost(self, z: np.ndarray) -> float:
        u = z / self.c2
        if self.loss == "huber":
            rho = np.where(u <= 1, u, 2 * np.sqrt(np.maximum(u, 1.0)) - 1)
        elif self.loss == "cauchy":
            rho = np.log1p(u)
        else:
            rho = u
        rho = np.where(self.exact, u, rho)
        return float(0.5 * (self.c2 * rho).sum())

    def irls(self, z: np.ndarray) -> np.ndarray:
        """``rho'(z / c^2)`` per record (1 for the quadratic loss and exact records)."""
        u = z / self.c2
        if self.loss == "huber":
            d = np.where(u <= 1, 1.0, 1.0 / np.sqrt(np.maximum(u, 1.0)))
        elif self.loss == "cauchy":
            d = 1.0 / (1.0 + u)
        else:
            d = np.ones_like(u)
        return np.where(self.exact, 1.0, d)


# ------------------------------------------------------------------ Levenberg-Marquardt
def _rotate(q: np.ndarray, nodes: np.ndarray, w: np.ndarray) -> np.ndarray:
    out = q.copy()
    if nodes.size:
        out[nodes] = q[nodes] @ Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix()
    return out


def _columns(jac, pos_nodes: np.ndarray, frame_nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Jacobian columns of the unknown positions and of the unknown frames."""
    pos_col = np.full(jac.free.max(initial=-1) + 1, -1, np.int64)
    pos_col[jac.free] = 3 * np.arange(jac.free.size)
    pc = (pos_col[pos_nodes][:, None] + np.arange(3)).ravel() if pos_nodes.size else np.empty(0, np.int64)
    fidx = np.searchsorted(jac.frame_nodes, frame_nodes)
    fc = (jac.n_position + 3 * fidx[:, None] + np.arange(3)).ravel() if frame_nodes.size else np.empty(0, np.int64)
    return pc, fc


def _block_inverse(a: sp.csr_matrix, lam: float, floor: float) -> sp.csr_matrix:
    """Inverse of the (block diagonal, 3 x 3) damped frame part, as a sparse matrix."""
    nw = a.shape[0] // 3
    coo = a.tocoo()
    blocks = np.zeros((nw, 3, 3))
    np.add.at(blocks, (coo.row // 3, coo.row % 3, coo.col % 3), coo.data)
    d = np.maximum(np.einsum("nii->ni", blocks), floor)
    blocks[:, np.arange(3), np.arange(3)] += lam * d
    inv = np.linalg.inv(blocks)  # a batch of 3 x 3 frame blocks, one per frame
    ii = 3 * np.arange(nw)[:, None, None] + np.arange(3)[None, :, None]
    jj = 3 * np.arange(nw)[:, None, None] + np.arange(3)[None, None, :]
    return sp.csr_matrix((inv.ravel(), (np.broadcast_to(ii, inv.shape).ravel(),
                                        np.broadcast_to(jj, inv.shape).ravel())), shape=a.shape)


def _schur(app: sp.csr_matrix, apw, binv) -> sp.csr_matrix:
    """``S = A_pp - A_pw B^{-1} A_pw^T`` (``A_pp`` without frames), symmetrized against round-off."""
    m = app if apw is None else app - apw @ binv @ apw.T
    return 0.5 * (m + m.T)


class _StepSolver:
    """Damped Gauss-Newton steps ``(A + lam D) dx = g``, frame blocks eliminated first (module docstring).

    Eliminating a node's 3 x 3 frame block couples every pair of nodes it
    measures, so the reduced position matrix ``S`` has the pattern of the
    two-hop graph (at 10^4 relative-position nodes: 4.4e6 nonzeros, a 7.6 s
    factorization), while its frames-fixed block ``A_pp`` keeps the graph's own
    (1.2e6 nonzeros, 1.2 s).  ``S <= A_pp`` and the eigenvalues of
    ``A_pp^{-1} S`` lie in about [0.07, 1] (condition 14 on relative-position,
    9 on mixed networks of 10^3 nodes), and a factor from an earlier step still
    preconditions well (condition 15-46 after five steps).  So systems of at
    least :data:`ITERATIVE_MIN` unknowns are solved by conjugate gradients on
    ``S`` (applied as ``A_pp x - A_pw B^{-1} A_pw^T x``, never formed)
    preconditioned by a lagged factor of ``A_pp``, refactored only when CG
    needs more than :data:`CG_MAXITER` iterations; smaller systems are factored
    at every step.
    """

    def __init__(self, npos: int) -> None:
        self.npos = npos
        self.iterative = npos >= ITERATIVE_MIN
        self.factor = None
        self.factorizations = 0
        self.cg_iterations = 0
        self.rtol = CG_RTOL
        self._g0 = None

    def _factor(self, m: sp.spmatrix):
        self.factorizations += 1
        return splu_spd(m.tocsc())

    def _cg(self, app: sp.csr_matrix, apw, binv, b: np.ndarray) -> np.ndarray | None:
        """CG on ``S`` to the current forcing term; None when it does not get there within :data:`CG_MAXITER`."""
        n = self.npos
        if apw is None:
            op = spla.aslinearoperator(app)
        else:
            op = spla.LinearOperator((n, n), matvec=lambda x: app @ x - apw @ (binv @ (apw.T @ x)), dtype=float)
        pre = spla.LinearOperator((n, n), matvec=self.factor.solve, dtype=float)
        count = [0]

        def tick(_):
            count[0] += 1

        x, info = spla.cg(op, b, rtol=self.rtol, maxiter=CG_MAXITER, M=pre, callback=tick)
        self.cg_iterations += count[0]
        return x if info == 0 and np.isfinite(x).all() else None

    def _positions(self, app: sp.csr_matrix, apw, binv, b: np.ndarray) -> np.ndarray:
        if not self.iterative:
            return self._factor(_schur(app, apw, binv)).solve(b)
        if self.factor is not None:
            x = self._cg(app, apw, binv, b)
            if x is not None:
                return x
        self.factor = self._factor(app)  # lagged preconditioner, refreshed at this step
        x = self._cg(app, apw, binv, b)
        if x is not None:
            return x
        return self._factor(_schur(app, apw, binv)).solve(b)  # CG failed even so: factor S itself

    def step(self, a: sp.csr_matrix, g: np.ndarray, lam: float) -> np.ndarray:
        """The damped step; ``RuntimeError`` on an exactly singular pivot, as SuperLU.

        A truncated CG step still decreases the damped model (CG from zero
        does at every iteration), so the gain ratio of the LM loop stays valid.
        """
        npos = self.npos
        gn = float(np.linalg.norm(g))
        self._g0 = gn if self._g0 is None else self._g0
        self.rtol = min(CG_FORCING, max(CG_RTOL, gn / self._g0)) if self._g0 > 0 else CG_RTOL
        diag = a.diagonal()
        floor = 1e-12 * (float(diag.max()) if diag.size else 1.0)
        dp = np.maximum(diag[:npos], floor)
        app = (a[:npos, :npos] + sp.diags(lam * dp)).tocsr()
        if a.shape[0] == npos:
            return self._positions(app, None, None, g) if npos else np.empty(0)
        apw, aww = a[:npos, npos:].tocsr(), a[npos:, npos:]
        binv = _block_inverse(aww, lam, floor)
        gw = g[npos:]
        xp = self._positions(app, apw, binv, g[:npos] - apw @ (binv @ gw)) if npos else np.empty(0)
        xw = binv @ (gw - apw.T @ xp)
        return np.concatenate([xp, xw])


def _lm(fit: _Fit, p: np.ndarray, q: np.ndarray, pos_nodes: np.ndarray, frame_nodes: np.ndarray, length: float,
        max_iterations: int, tolerance: float, callback: Callable | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Levenberg-Marquardt with IRLS weights (module docstring)."""
    p, q = p.copy(), q.copy()
    z = fit.z(_model(fit.meas, p, q))
    cost = fit.cost(z)
    cost0 = cost
    lam, nu = 1e-4, 2.0
    it, converged, reason, last_step = 0, False, "", np.inf
    npos = 3 * pos_nodes.size
    solver = _StepSolver(npos)
    prev = None
    while it < max_iterations:
        try:
            jac = measurement_jacobian(fit.meas, p, q, colinear="clip")
        except DegenerateNeighbourhoodError:
            if prev is None:
                raise
            # the accepted step put three nodes on a line (an angle without derivative): step back
            p, q, z, cost = prev
            lam, nu, prev = lam * nu, nu * 2, None
            continue
        pc, fc = _columns(jac, pos_nodes, frame_nodes)
        j = jac.matrix[:, np.concatenate([pc, fc])].tocsr()
        wr = fit.w * fit.irls(z)[fit.row_record]
        r = fit.y - jac.values
        jw = sp.diags(np.sqrt(wr)) @ j
        a = (jw.T @ jw).tocsr()
        g = j.T @ (wr * r)
        if cost == 0 or not np.any(g):
            converged, reason = True, "zero residual" if cost == 0 else "zero gradient"
            break
        while it < max_iterations:
            it += 1
            try:
                dx = solver.step(a, g, lam)
            except RuntimeError:  # an exactly singular pivot: damp more
                lam, nu = lam * nu, nu * 2
                continue
            p_new = p.copy()
            p_new[pos_nodes] += dx[:npos].reshape(-1, 3)
            q_new = _rotate(q, frame_nodes, dx[npos:])
            z_new = fit.z(_model(fit.meas, p_new, q_new))
            cost_new = fit.cost(z_new)
            pred = 0.5 * (dx @ g) + 0.5 * lam * (dx @ (np.maximum(a.diagonal(), 0) * dx))
            rho = (cost - cost_new) / pred if pred > 0 else -1.0
            if np.isfinite(cost_new) and rho > 1e-4:
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                step_p = float(np.abs(dx[:npos]).max(initial=0.0)) / length
                step_w = float(np.abs(dx[npos:]).max(initial=0.0))
                last_step = max(step_p, step_w)
                drop = cost - cost_new
                prev = (p, q, z, cost)
                p, q, z, cost = p_new, q_new, z_new, cost_new
                if callback is not None:
                    callback(it, p, last_step)
                if last_step <= tolerance:
                    converged, reason = True, f"step below tolerance ({last_step:.2e})"
                elif drop <= tolerance**2 * max(cost, 1e-300):
                    converged, reason = True, f"relative cost decrease below tolerance^2 ({drop / cost:.2e})"
                break
            lam, nu = lam * nu, nu * 2
            if lam > 1e16:
                converged, reason = True, "no decrease along any damped step (local minimum)"
                break
        if converged:
            break
    if not converged:
        reason = f"max_iterations ({max_iterations}) reached"
    return p, q, {"iterations": it, "converged": converged, "reason": reason, "cost": cost, "initial_cost": cost0,
                  "last_step": last_step, "lambda": lam, "factorizations": solver.factorizations,
                  "cg_iterations": solver.cg_iterations}


def _right_jacobian(w: np.ndarray) -> np.ndarray:
    """Right Jacobian of SO(3) at rotation vectors ``w`` (m, 3): ``exp(w + d) ~ exp(w) exp(Jr d)``."""
    th = np.linalg.norm(w, axis=1)[:, None, None]
    k = np.zeros((w.shape[0], 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 0], k[:, 1, 2], k[:, 2, 0], k[:, 2, 1] = \
        -w[:, 2], w[:, 1], w[:, 2], -w[:, 0], -w[:, 1], w[:, 0]
    small = th < 1e-8
    ts = np.where(small, 1.0, th)
    a = np.where(small, 0.5, (1 - np.cos(ts)) / ts**2)
    b = np.where(small, 1.0 / 6.0, (ts - np.sin(ts)) / ts**3)
    return np.eye(3) - a * k + b * (k @ k)


def _scipy(fit: _Fit, p: np.ndarray, q: np.ndarray, pos_nodes: np.ndarray, frame_nodes: np.ndarray, length: float,
           max_iterations: int, tolerance: float, f_scale: float) -> tuple[np.ndarray, np.ndarray, dict]:
    """:func:`scipy.optimize.least_squares` (trf, sparse Jacobian, lsmr) on ``(p, w)``, ``Q = Q_0 exp(w)``."""
    q0 = q.copy()
    npos = 3 * pos_nodes.size
    sw = np.sqrt(fit.w)

    def unpack(x):
        pp = p.copy()
        pp[pos_nodes] = x[:npos].reshape(-1, 3)
        return pp, _rotate(q0, frame_nodes, x[npos:])

    def fun(x):
        pp, qq = unpack(x)
        return sw * (_model(fit.meas, pp, qq) - fit.y)

    def jac(x):
        pp, qq = unpack(x)
        mj = measurement_jacobian(fit.meas, pp, qq, colinear="clip")
        pc, fc = _columns(mj, pos_nodes, frame_nodes)
        jp = mj.matrix[:, pc]
        jf = mj.matrix[:, fc]
        if frame_nodes.size:
            jr = sp.block_diag(list(_right_jacobian(x[npos:].reshape(-1, 3))), format="csr")
            jf = jf @ jr
        return (sp.diags(sw) @ sp.hstack([jp, jf])).tocsr()

    x0 = np.concatenate([p[pos_nodes].reshape(-1), np.zeros(3 * frame_nodes.size)])
    scipy_loss = {"linear": "linear", "huber": "huber", "cauchy": "cauchy"}[fit.loss]
    res = least_squares(fun, x0, jac=jac, method="trf", tr_solver="lsmr", x_scale="jac", loss=scipy_loss,
                        f_scale=f_scale, max_nfev=max_iterations, xtol=tolerance, ftol=max(tolerance**2, 1e-15),
                        gtol=1e-15)
    pp, qq = unpack(res.x)
    z = fit.z(_model(fit.meas, pp, qq))
    return pp, qq, {"iterations": int(res.nfev), "converged": bool(res.status > 0), "reason": res.message,
                    "cost": fit.cost(z), "initial_cost": fit.cost(fit.z(_model(fit.meas, p, q0))),
                    "last_step": float("nan"), "lambda": float("nan")}


# ------------------------------------------------------------------ initialization of unlocated nodes
def initial_guesses(measurements: Measurements, positions: ArrayLike, frames: ArrayLike,
                    targets: ArrayLike, *, seed: Seed = 0, jitter: float = 0.1) -> np.ndarray:
    """Positions of unlocated nodes from their located neighbours.

    For each target node (NaN in ``positions``), in order of preference:

    1. the mean of ``p_i + Q_i v`` over the relative positions ``v`` that
       located nodes ``i`` measured to it;
    2. the least-squares intersection of the rays ``p_i + t Q_i b`` of the
       bearings ``b`` located nodes measured to it (two non-parallel rays);
    3. multilateration from the distances to four or more located nodes
       (the linear system of the differences of ``|x - p_k|^2 = d_k^2``),
       when that system is well posed (:data:`MULTILATERATION_RCOND`) and
       its solution fits every distance to half the shortest;
    4. the mean of its located graph neighbours, moved by a seeded random
       offset of ``jitter`` times their RMS distance to that mean (so
       nodes with the same neighbours do not start at one point; the
       refinement then fits their records).

    Parameters
    ----------
    measurements : Measurements
    positions : array_like, shape (n, 3)
        NaN rows where unknown.
    frames : array_like, shape (n, 3, 3)
        Local-to-global rotations (used for located measuring nodes).
    targets : array_like of int
        Nodes to place.
    seed : None, int or numpy.random.Generator
        Source of the offsets of rule 4.
    jitter : float
        Size of those offsets, relative to the neighbours' spread.

    Returns
    -------
    numpy.ndarray, shape (n, 3)
        ``positions`` with the targets filled where a located neighbour exists (NaN otherwise).

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> from optloc.measurements import simulate
    >>> net = random_network(20, sensors="relative_position", seed=0)
    >>> p = net.positions.copy(); p[net.free[0]] = np.nan
    >>> guess = initial_guesses(simulate(net), p, net.frames, [net.free[0]])
    >>> bool(np.allclose(guess, net.positions))
    True
    """
    net = measurements.network
    p = as_float_array(positions, "positions", (net.n, 3)).copy()
    q = as_float_array(frames, "frames", (net.n, 3, 3))
    targets = np.asarray(targets, np.int64).reshape(-1)
    located = np.isfinite(p).all(axis=1)
    is_target = np.zeros(net.n, bool)
    is_target[targets] = True
    out = p.copy()
    done = np.zeros(net.n, bool)
    # 1. relative positions measured by located nodes
    t = measurements.tables.get("relative_position")
    if t is not None:
        sel = located[t.at] & is_target[t.to]
        if sel.any():
            pts = p[t.at[sel]] + np.einsum("nij,nj->ni", q[t.at[sel]], t.value[sel])
            cnt = np.bincount(t.to[sel], minlength=net.n)
            acc = np.zeros((net.n, 3))
            np.add.at(acc, t.to[sel], pts)
            hit = cnt > 0
            out[hit] = acc[hit] / cnt[hit, None]
            done |= hit
    # 2. rays of bearings measured by located nodes
    t = measurements.tables.get("bearing")
    if t is not None:
        sel = located[t.at] & is_target[t.to] & ~done[t.to]
        if sel.any():
            u = np.einsum("nij,nj->ni", q[t.at[sel]], t.value[sel])
            proj = np.eye(3) - u[:, :, None] * u[:, None, :]
            a = np.zeros((net.n, 3, 3))
            b = np.zeros((net.n, 3))
            np.add.at(a, t.to[sel], proj)
            np.add.at(b, t.to[sel], np.einsum("nij,nj->ni", proj, p[t.at[sel]]))
            nodes = np.unique(t.to[sel])
            ev = np.linalg.eigvalsh(a[nodes])
            ok = ev[:, 0] > 1e-3 * ev[:, -1]  # two rays at more than about 2 degrees
            nodes = nodes[ok]
            if nodes.size:
                out[nodes] = np.linalg.solve(a[nodes], b[nodes][:, :, None])[:, :, 0]
                done[nodes] = True
    # 3. multilateration from distances (either direction)
    t = measurements.tables.get("distance")
    if t is not None:
        ends = np.concatenate([np.column_stack([t.at, t.to]), np.column_stack([t.to, t.at])])
        dist = np.concatenate([t.value, t.value])
        sel = is_target[ends[:, 0]] & ~done[ends[:, 0]] & located[ends[:, 1]]
        ends, dist = ends[sel], dist[sel]
        order = np.argsort(ends[:, 0], kind="stable")
        ends, dist = ends[order], dist[order]
        nodes, start, cnt = np.unique(ends[:, 0], return_index=True, return_counts=True)
        for j, s, c in zip(nodes.tolist(), start.tolist(), cnt.tolist()):
            if c < 4:
                continue
            pk, dk = p[ends[s : s + c, 1]], dist[s : s + c]
            a = 2.0 * (pk[1:] - pk[0])
            rhs = (pk[1:] ** 2).sum(1) - (pk[0] ** 2).sum() - dk[1:] ** 2 + dk[0] ** 2
            sol, _, _, sv = np.linalg.lstsq(a, rhs, rcond=None)
            # near-coplanar neighbours make the linear system ill-posed: keep well-posed, consistent fits
            fit = np.abs(np.linalg.norm(pk - sol, axis=1) - dk).max()
            if sv.size == 3 and sv[2] > MULTILATERATION_RCOND * sv[0] and fit <= 0.5 * dk.min():
                out[j], done[j] = sol, True
    # 4. mean of the located graph neighbours
    adj = net.adjacency
    rest = targets[~done[targets]]
    if rest.size:
        sub = adj[rest]
        sub = sub.multiply(located[None, :]).tocsr()
        sub.eliminate_zeros()
        cnt = np.diff(sub.indptr)
        sub.data[:] = 1.0
        pz = np.nan_to_num(p)
        c = np.maximum(cnt, 1)[:, None]
        mean = (sub @ pz) / c
        spread = np.sqrt(np.maximum((sub @ (pz * pz)).sum(axis=1, keepdims=True) / c - (mean * mean).sum(
            axis=1, keepdims=True), 0.0))
        ok = cnt > 0
        # one located neighbour has no spread: the others' typical one, so the node does not start on it
        wide = spread[ok & (spread[:, 0] > 0)]
        spread[ok & (spread[:, 0] == 0)] = float(np.median(wide)) if wide.size else 1.0
        offset = jitter * spread * as_seed_rng(seed).standard_normal(mean.shape)
        out[rest[ok]] = (mean + offset)[ok]
    return out


def _support(meas: Measurements, cur: np.ndarray) -> np.ndarray:
    """Per node not in ``cur``: degrees of freedom of its records whose other nodes are all in ``cur``."""
    out = np.zeros(cur.size)
    for kind, t in meas.tables.items():
        nodes = _involved(t)
        out_of = ~cur[nodes]
        one = out_of.sum(axis=1) == 1
        if one.any():
            who = nodes[one][out_of[one]]
            out += np.bincount(who, minlength=cur.size) * RECORD_DOF[kind]
    return out


def _fallback(meas: Measurements, p: np.ndarray, q: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Targets whose guess is only the mean of their neighbours (rule 4): its offset depends on the seed."""
    a = initial_guesses(meas, p, q, targets, seed=0, jitter=1.0)[targets]
    b = initial_guesses(meas, p, q, targets, seed=1, jitter=1.0)[targets]
    return ~np.isclose(a, b).all(axis=1)


def _frames(meas: Measurements, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`estimate_frames`, keeping ``q`` when two nodes of a record share a point (a zero vector)."""
    try:
        with np.errstate(invalid="ignore", divide="ignore"):
            return estimate_frames(meas, p)
    except np.linalg.LinAlgError:
        return q, np.zeros(q.shape[0], bool)


def _node_cost(meas: Measurements, z: np.ndarray, n: int) -> np.ndarray:
    """Per node, the sum of ``z`` over the records it takes part in."""
    out, r0 = np.zeros(n), 0
    for t in meas.tables.values():
        nodes = _involved(t)
        zz = z[r0 : r0 + len(t)]
        out += np.bincount(nodes.ravel(), np.repeat(zz, nodes.shape[1]), minlength=n)
        r0 += len(t)
    return out


def _wave(sub: Measurements, p: np.ndarray, q: np.ndarray, cur: np.ndarray, wave: np.ndarray,
          frame_nodes: np.ndarray, own_frames: bool, sigma: dict, loss: str, f_scale: float, length: float,
          tolerance: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Place ``wave`` from the nodes in ``cur`` and fit it alone, from several starts (:data:`MULTISTART`)."""
    now = cur.copy()
    now[wave] = True
    inwave = np.zeros_like(now)
    inwave[wave] = True
    wmeas, _ = _subset(sub, now, inwave)  # the records among the fixed nodes only add a constant
    wframes = np.intersect1d(wave, frame_nodes)
    best_p, best_q, best_c = None, None, None
    for jitter in MULTISTART:
        guess = initial_guesses(sub, p, q, wave, seed=rng, jitter=jitter)
        pf = np.where(now[:, None], np.where(np.isnan(p), guess, p), 0.0)
        qq = q.copy()
        if not np.isfinite(pf).all():  # a degenerate rule (e.g. rays meeting at a neighbour): skip this start
            continue
        if own_frames:
            qk, ok = _frames(wmeas, pf, qq)
            qq[wave[ok[wave]]] = qk[wave[ok[wave]]]
        with np.errstate(invalid="ignore", divide="ignore"):  # a start may put two nodes at one point
            fit = _Fit(wmeas, pf, qq, sigma, loss, f_scale)
            pf, qq, _ = _lm(fit, pf, qq, wave, wframes, length, WAVE_ITERATIONS, max(tolerance, 1e-6))
            c = _node_cost(wmeas, fit.z(_model(wmeas, pf, qq)), p.shape[0])
        c = np.where(np.isfinite(c), c, np.inf)
        if best_p is None:
            best_p, best_q, best_c = pf, qq, c
        else:  # each node keeps its best start (its frame with it)
            better = wave[c[wave] < best_c[wave]]
            best_p[better], best_q[better], best_c[better] = pf[better], qq[better], c[better]
    p = p.copy()
    if best_p is None:  # no usable start: the mean of the neighbours, unrefined
        best_p = np.where(now[:, None], initial_guesses(sub, p, q, wave, seed=rng), 0.0)
        best_q = q
    p[wave] = best_p[wave]
    return p, best_q


def _waves(sub: Measurements, p: np.ndarray, q: np.ndarray, located: np.ndarray, ranged: list, use: np.ndarray,
           frame_nodes: np.ndarray, own_frames: bool, sigma: dict, loss: str, f_scale: float, length: float,
           tolerance: float, rng: np.random.Generator) -> tuple:
    """Place the nodes of ``use`` not yet located, wave after wave (module docstring).

    Returns the positions, frames, the mask of nodes placed or located, the
    nodes initialized (``ranged`` first) and the number of waves.
    """
    initialized: list = list(ranged)
    waves = 0
    cur = located.copy()
    cur[ranged] = True
    pending = np.flatnonzero(use & ~cur)
    while pending.size:
        known, _ = _subset(sub, cur)
        if own_frames:
            qk, ok = _frames(known, np.where(cur[:, None], p, 0.0), q)
            q[ok] = qk[ok]
        support = _support(sub, cur)
        guess = initial_guesses(sub, p, q, pending, seed=rng, jitter=0.0)
        direct = np.isfinite(guess[pending]).all(axis=1) & ~_fallback(sub, p, q, pending)
        ready = pending[direct | (support[pending] >= WAVE_SUPPORT)]
        if not ready.size:  # sparse support everywhere: the best-supported nodes go first
            best = support[pending].max(initial=0)
            ready = pending[support[pending] == best] if best > 0 else ready
        if not ready.size:
            break
        p, q = _wave(sub, p, q, cur, ready, frame_nodes, own_frames, sigma, loss, f_scale, length, tolerance, rng)
        cur[ready] = True
        initialized += ready.tolist()
        pending = np.flatnonzero(use & ~cur)
        waves += 1
    return p, q, cur, initialized, waves


def _prefit(sub: Measurements, p: np.ndarray, q: np.ndarray, located: np.ndarray, free: np.ndarray,
            own_frames: bool, sigma: dict, loss: str, f_scale: float, length: float, max_iterations: int,
            tolerance: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Fit the located nodes on the records among them (the rest ignored); returns the iterations used."""
    known, _ = _subset(sub, located)
    if not known.n_records:
        return p, q, 0
    pz = np.where(located[:, None], p, 0.0)
    if own_frames:
        qk, ok = _frames(known, pz, q)
        q = q.copy()
        q[ok] = qk[ok]
    kframes = np.unique(np.concatenate([known.tables[k].at for k in FRAME_KINDS if k in known.tables]
                                       + [np.empty(0, np.int64)]))
    with np.errstate(invalid="ignore", divide="ignore"):
        kfit = _Fit(known, pz, q, sigma, loss, f_scale)
        pz, q, run = _lm(kfit, pz, q, free[located[free]], kframes, length, max_iterations,
                         max(tolerance, PREFIT_TOLERANCE))
    p = p.copy()
    p[located] = pz[located]
    return p, q, int(run["iterations"])


def _misplaced(meas: Measurements, z: np.ndarray, c2: np.ndarray, n: int) -> np.ndarray:
    """Nodes with two or more records, and :data:`MISPLACED_SHARE` of them, beyond the robust threshold."""
    bad, total, r0 = np.zeros(n), np.zeros(n), 0
    for t in meas.tables.values():
        nodes = _involved(t)
        fail = (z[r0 : r0 + len(t)] > c2[r0 : r0 + len(t)]).astype(float)
        bad += np.bincount(nodes.ravel(), np.repeat(fail, nodes.shape[1]), minlength=n)
        total += np.bincount(nodes.ravel(), minlength=n)
        r0 += len(t)
    return (bad >= 2) & (bad >= MISPLACED_SHARE * total)


def _repair(fit: _Fit, sub: Measurements, p: np.ndarray, q: np.ndarray, run: dict, use: np.ndarray,
            pos_nodes: np.ndarray, frame_nodes: np.ndarray, own_frames: bool, sigma: dict, loss: str,
            f_scale: float, length: float, max_iterations: int, tolerance: float,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict, list]:
    """Re-place the nodes whose records mostly fail (:func:`_misplaced`) from their neighbours and refit.

    A node the start put far off (the linear estimate of a soft network) can
    sit in a local minimum the joint fit does not leave; with its neighbours
    now at their fitted positions, a fresh placement (:func:`_wave`) finds
    the right one.  A round is kept only if the refit lowers the cost; the
    rounds share what is left of ``max_iterations``.
    """
    repaired: list = []
    movable = np.zeros(p.shape[0], bool)
    movable[pos_nodes] = True
    for _ in range(REPAIR_ROUNDS):
        budget = max_iterations - run["iterations"]
        bad = _misplaced(sub, fit.z(_model(sub, p, q)), fit.c2, p.shape[0]) & movable
        if budget <= 0 or not bad.any():
            break
        wave = np.flatnonzero(bad)
        start = p.copy()
        start[wave] = np.nan
        cp, cq = _wave(sub, start, q, use & ~bad, wave, frame_nodes, own_frames, sigma, loss, f_scale, length,
                       tolerance, rng)
        if not np.isfinite(cp[wave]).all():  # no usable start for some of them: keep the fit as it is
            break
        with np.errstate(invalid="ignore", divide="ignore"):  # a start may put two nodes at one point
            cp, cq, again = _lm(fit, cp, cq, pos_nodes, frame_nodes, length, budget, tolerance)
        if not again["cost"] < run["cost"]:
            break
        p, q = cp, cq
        run = {**again, "initial_cost": run["initial_cost"],
               **{k: run.get(k, 0) + again[k] for k in ("iterations", "factorizations", "cg_iterations")}}
        repaired += wave.tolist()
    return p, q, run, sorted(set(repaired))


# ------------------------------------------------------------------ report
def _labels_of(net, nodes) -> list:
    return [net.labels[int(i)] for i in np.asarray(nodes).reshape(-1)]


def _outlier_report(meas: Measurements, ids: np.ndarray, kind: np.ndarray, z: np.ndarray, dof: np.ndarray,
                    exact: np.ndarray, alpha: float) -> tuple[list, np.ndarray]:
    """Records whose ``z`` is implausible under chi2(dof) at family-wise level ``alpha`` (Bonferroni)."""
    pval = st.chi2.sf(z, dof)
    m = max(int((~exact).sum()), 1)
    bad = np.flatnonzero((pval < alpha / m) & ~exact)
    bad = bad[np.argsort(pval[bad])]
    net = meas.network
    src = meas.source_indices(ids[bad]) if bad.size else np.empty(0, np.int64)
    out = []
    kinds, rows = meas.locate(ids[bad]) if bad.size else (np.empty(0, object), np.empty(0, np.int64))
    for b, s, k, r in zip(bad.tolist(), src.tolist(), kinds.tolist(), rows.tolist()):
        t = meas.tables[k]
        out.append({"record": int(ids[b]), "source_index": int(s), "kind": str(kind[b]),
                    "at": net.labels[int(t.at[r])], "to": _labels_of(net, t.to[r]),
                    "normalized_residual": float(np.sqrt(z[b])), "dof": int(dof[b]), "p_value": float(pval[b])})
    return out, pval


# ------------------------------------------------------------------ the start
def _misfit(meas: Measurements, pos: np.ndarray, sigma: dict) -> float:
    """Median normalized residual (per degree of freedom) of the records among the nodes ``pos`` locates."""
    located = np.isfinite(pos).all(axis=1)
    sub, _ = _subset(meas, located)
    if not sub.n_records:
        return float("inf")
    p = np.where(located[:, None], pos, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        q, _ = _frames(sub, p, np.array(meas.network.frames, float))
        fit = _Fit(sub, p, q, sigma, "linear", DEFAULT_F_SCALE)
        z = fit.z(_model(sub, p, q)) / fit.dof
    z = z[np.isfinite(z)]
    return float(np.sqrt(np.median(z))) if z.size else float("inf")


def refinement_start(measurements: Measurements, linear_positions: ArrayLike) -> tuple[np.ndarray, str]:
    """The start of the refinement: the linear estimate, the stitched one or the frames-first one.

    Besides the linear estimate, :func:`~optloc.accuracy.sync.frame_start`
    is a candidate when the records include bearings or angles and
    :func:`~optloc.accuracy.stitch.stitched_start` when they include ranges
    (distances, ratios); both take the linear estimate as the reference that
    orients the parts with too few anchors.  Among the candidates that locate
    at least :data:`START_COVERAGE` of the free nodes the best-covering one
    locates, the one whose records fit best is chosen (median normalized
    residual per degree of freedom over the records among the nodes it
    locates, frames estimated from it).  Candidates are computed cheapest
    first (linear, frames, stitched) and the search stops at one that locates
    :data:`START_COVERAGE` of all free nodes with a misfit of at most
    :data:`GOOD_START_MISFIT` (no later candidate could exclude it or fit
    much better; at 10^4 mixed nodes this skips a 108 s stitching).  The
    linear estimate of range, bearing and angle networks can be tens of units
    off, the others within a few sigmas (``benchmarks/RESULTS.md``).

    Parameters
    ----------
    measurements : Measurements
    linear_positions : array_like, shape (n, 3)
        E.g. the closed form's positions, NaN where not located.

    Returns
    -------
    positions : numpy.ndarray, shape (n, 3)
    name : {"linear", "stitched", "frames"}

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> from optloc.measurements import simulate
    >>> net = random_network(40, degree=12, sensors="relative_position", seed=0, localizable=False)
    >>> refinement_start(simulate(net, {"relative_position": 0.01}, seed=1), net.positions)[1]
    'linear'
    """
    net = measurements.network
    lin = as_float_array(linear_positions, "linear_positions", (net.n, 3))
    kinds = {k for k, t in measurements.tables.items() if len(t)}
    makers = [("linear", lambda: lin)]
    if kinds & (set(DIRECTION_KINDS) - {"relative_position"}):  # relative positions: the linear one is good
        makers.append(("frames", lambda: frame_start(measurements, reference=lin)))
    if kinds & set(RANGE_KINDS):
        makers.append(("stitched", lambda: stitched_start(measurements, reference=lin)))
    if len(makers) == 1:
        return lin, "linear"
    sigma = _fill_sigmas(measurements, None, _median_edge(net, lin))
    cands = []  # (name, positions, cover, misfit), cheapest first
    for name, make in makers:
        with np.errstate(invalid="ignore", divide="ignore"):
            p = make()
        cover = int(np.isfinite(p[net.free]).all(axis=1).sum())
        cands.append((name, p, cover, _misfit(measurements, p, sigma) if cover else float("inf")))
        if cover >= START_COVERAGE * net.free.size and cands[-1][3] <= GOOD_START_MISFIT:
            break  # no later start can exclude it, and none can fit much better than the noise allows
    top = max(c[2] for c in cands)
    ok = [c for c in cands if c[2] and c[2] >= START_COVERAGE * top]
    best = min(ok, key=lambda c: c[3]) if ok else cands[0]
    return best[1], best[0]


# ------------------------------------------------------------------ the public function
def refine(measurements: Measurements, initial_positions: ArrayLike, *, frames: ArrayLike | None = None,
           sigma: Mapping[str, float] | None = None, loss: str = "huber", f_scale: float | None = None,
           engine: str = "lm", max_iterations: int = 300, tolerance: float = 1e-8,
           locate_undetermined: bool = True, outlier_alpha: float = OUTLIER_ALPHA, compute_std: bool = True,
           seed: Seed = 0, callback: Callable[[int, np.ndarray, float], None] | None = None) -> Solution:
    """Maximum-likelihood refinement of positions on the raw measurements (module docstring).

    Parameters
    ----------
    measurements : Measurements
        The records with their sigmas; anchors are the network's, at its positions.
    initial_positions : array_like, shape (n, 3)
        Start (e.g. the closed form's ``Solution.positions``); NaN rows for
        nodes not located.  Anchor rows are replaced by the anchors' positions.
    frames : array_like, shape (n, 3, 3), optional
        Initial local-to-global rotations (refined too); default
        :func:`~optloc.accuracy.frames.estimate_frames` at the start.
    sigma : mapping, optional
        Kind -> sigma for records without one (module docstring for the default).
    loss : {"huber", "linear", "cauchy"}
        Loss on each record's normalized residual (module docstring).
    f_scale : float, optional
        Robust threshold in sigmas, default :data:`DEFAULT_F_SCALE`.
    engine : {"lm", "scipy"}
        Levenberg-Marquardt on the sparse factorization, or ``scipy.optimize.least_squares``.
    max_iterations : int
        Budget of linear solves (``lm``) or function evaluations (``scipy``).
    tolerance : float
        Stopping rule (module docstring).
    locate_undetermined : bool
        Initialize and refine the unlocated nodes the measurements determine.
    outlier_alpha : float
        Family-wise level of the outlier test.
    compute_std : bool
        Per-node standard deviations from the Cramér-Rao bound at the estimate.
    seed : None, int or numpy.random.Generator
        Placement of the unlocated nodes for their verdict.
    callback : callable, optional
        ``callback(iteration, positions, step)`` after each accepted step of
        the joint fit (``step``: the largest move relative to the median edge
        length, which ``tolerance`` bounds); e.g. a progress bar.

    Returns
    -------
    Solution
        ``method="refine"``; ``residual_norm`` is ``sqrt(sum z)`` over the
        records used (whitened measurement residual); ``unlocalizable`` lists
        the free nodes left NaN; ``error_bound`` is the last accepted step
        relative to the anchors' extent (a first-order estimate of the
        distance to the minimizer, not a certified bound).  ``info`` keys:

        * ``engine``, ``loss``, ``f_scale``, ``initial_cost``, ``cost``,
          ``converged``, ``lambda``, ``sigma_defaults`` (kind -> sigma used for records without one);
        * ``record_ids`` (global ids of the records used), ``normalized_residuals``
          (``sqrt(z)`` per record of ``measurements``, NaN where not used),
          ``p_values`` (per record, likewise);
        * ``chi2``: ``{"statistic", "dof", "p_value"}`` of the whole fit
          (``dof`` = record degrees of freedom minus unknowns);
        * ``outliers``: list of ``{"record", "source_index", "kind", "at", "to",
          "normalized_residual", "dof", "p_value"}`` (labels of the nodes; most implausible first);
        * ``std`` (per free node, ``sqrt(trace cov)``; NaN if unlocated, inf if
          undetermined), ``covariance`` (``(n_free, 3, 3)``), ``rmse_bound``;
        * ``initialized`` (labels of nodes placed from their neighbours),
          ``undetermined`` (labels of unlocated nodes the measurements do not determine),
          ``frames`` (``(n, 3, 3)`` estimated frames), ``timings``.

    Raises
    ------
    InputError
        Bad shapes, an unknown loss or engine, a non-positive tolerance.
    MeasurementError
        Negative sigmas.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> from optloc.measurements import simulate
    >>> net = random_network(20, sensors="distance", seed=0)
    >>> meas = simulate(net, {"distance": 0.01}, seed=1)
    >>> start = net.positions + 0.5 * np.random.default_rng(2).standard_normal(net.positions.shape)
    >>> sol = refine(meas, start)
    >>> sol.status, bool(sol.rmse(net.positions) < 0.05), len(sol.info["outliers"])
    ('optimal', True, 0)
    """
    t0 = time.perf_counter()
    choice(loss, "loss", LOSSES)
    choice(engine, "engine", ENGINES)
    tolerance = positive(tolerance, "tolerance")
    f_scale = DEFAULT_F_SCALE if f_scale is None else positive(f_scale, "f_scale")
    if int(max_iterations) < 1:
        raise InputError(f"max_iterations: expected a positive integer, got {max_iterations!r}")
    net = measurements.network
    p = as_float_array(initial_positions, "initial_positions", (net.n, 3)).copy()
    if np.isinf(p).any():
        raise InputError("initial_positions: infinite value (use NaN for unknown positions)")
    anchors = np.flatnonzero(net.anchors)
    p[anchors] = net.positions[anchors]
    located = np.isfinite(p).all(axis=1)
    p[~located] = np.nan
    free = net.free
    length = _median_edge(net, p)
    sigma_fill = _fill_sigmas(measurements, sigma, length)
    timings: dict = {}
    rng = as_seed_rng(seed)

    # unlocated nodes: every one with a path of records to the located ones is placed and refined;
    # the Fisher information at the estimate then tells which the measurements determine
    missing = np.flatnonzero(~located)
    use = located.copy()
    if locate_undetermined:
        use[missing] = True
    # records among the nodes we estimate; dummy (never read) positions elsewhere keep the model finite
    sub, ids = _subset(measurements, use)
    q = np.array(net.frames, float) if frames is None else as_float_array(frames, "frames", (net.n, 3, 3)).copy()
    frame_nodes = np.unique(np.concatenate([sub.tables[k].at for k in FRAME_KINDS if k in sub.tables]
                                           + [np.empty(0, np.int64)]))
    # the located nodes fitted first: the waves then place the others from positions at their own
    # accuracy, not the start's (a stitched or linear start can be off by many sigmas)
    t1 = time.perf_counter()
    pending = np.flatnonzero(use & ~located)
    prefit = 0
    ranged: list = []
    if pending.size and located[free].any():
        p, q, prefit = _prefit(sub, p, q, located, free, frames is None, sigma_fill, loss, f_scale, length,
                               max_iterations, tolerance)
        if any(k in sub.tables for k in RANGE_KINDS):  # placed from ranges to the fitted nodes where possible
            p = place_by_ranges(sub, p, sigma=sigma_fill.get("distance"))
            ranged = np.flatnonzero(np.isfinite(p).all(axis=1) & ~located).tolist()
    timings["prefit"] = time.perf_counter() - t1
    # waves: place the unlocated nodes from the located ones, fit each wave alone
    t1 = time.perf_counter()
    p, q, cur, initialized, waves = _waves(sub, p, q, located, ranged, use, frame_nodes, frames is None, sigma_fill,
                                           loss, f_scale, length, tolerance, rng)
    timings["initialize"] = time.perf_counter() - t1
    lost = np.flatnonzero(use & ~cur)  # no path of records from the located nodes
    if lost.size:
        use[lost] = False
        sub, ids = _subset(measurements, use)
        frame_nodes = np.unique(np.concatenate([sub.tables[k].at for k in FRAME_KINDS if k in sub.tables]
                                               + [np.empty(0, np.int64)]))
    pfull = np.where(use[:, None], p, 0.0)
    if not use.all():  # distinct dummy positions for nodes no record used reads
        pfull[~use] = rng.random((int((~use).sum()), 3)) * length
    if frames is None:
        qk, ok = _frames(sub, pfull, q)
        # located nodes: frames from the start estimate (placed nodes keep their wave's)
        refresh = np.setdiff1d(np.flatnonzero(ok), np.asarray(initialized, np.int64))
        q[refresh] = qk[refresh]
    pos_nodes = free[use[free]]

    # the fit
    t1 = time.perf_counter()
    fit = _Fit(sub, pfull, q, sigma_fill, loss, f_scale)
    if engine == "lm":
        pfull, q, run = _lm(fit, pfull, q, pos_nodes, frame_nodes, length, int(max_iterations), tolerance,
                            callback)
    else:
        pfull, q, run = _scipy(fit, pfull, q, pos_nodes, frame_nodes, length, int(max_iterations), tolerance,
                               f_scale)
    timings["fit"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    pfull, q, run, repaired = _repair(fit, sub, pfull, q, run, use, pos_nodes, frame_nodes, frames is None,
                                      sigma_fill, loss, f_scale, length, max_iterations, tolerance, rng)
    timings["repair"] = time.perf_counter() - t1

    # residuals, chi-square, outliers
    z = fit.z(_model(sub, pfull, q))
    n_unknowns = 3 * (pos_nodes.size + frame_nodes.size)
    dof_total = int(fit.dof.sum()) - n_unknowns
    stat = float(z[~fit.exact].sum())
    chi2 = {"statistic": stat, "dof": dof_total,
            "p_value": float(st.chi2.sf(stat, dof_total)) if dof_total > 0 else float("nan")}
    outliers, pval = _outlier_report(measurements, ids, fit.kind, z, fit.dof, fit.exact, outlier_alpha)
    norm_res = np.full(measurements.n_records, np.nan)
    norm_res[ids] = np.sqrt(z)
    pv = np.full(measurements.n_records, np.nan)
    pv[ids] = pval

    # standard deviations from the inverse Fisher information at the estimate; its rank decides
    # which placed nodes the measurements determine
    nf = free.size
    cov = np.full((nf, 3, 3), np.nan)
    rmse_bound = float("nan")
    undetermined = np.zeros(net.n, bool)
    undetermined[lost] = True
    if (compute_std or initialized) and pos_nodes.size:
        t1 = time.perf_counter()
        try:
            bound = crb(sub, pfull, q, sigma=sigma_fill)
            cov = bound.covariance.copy()
            rmse_bound = bound.rmse_determined
            undetermined[bound.free[~bound.determined & use[bound.free]]] = True
        except (SolverError, RuntimeError, DegenerateNeighbourhoodError) as exc:  # reported, not fatal
            timings["std_error"] = str(exc)  # e.g. an angle at exactly 0 or pi at the estimate: no bound there
        timings["std"] = time.perf_counter() - t1
    dropped = np.intersect1d(np.flatnonzero(undetermined), np.asarray(initialized, np.int64))
    use[dropped] = False  # placed, but not determined: back to NaN
    cov[~use[free]] = np.nan
    std = np.sqrt(np.trace(cov, axis1=1, axis2=2))
    if not compute_std:
        cov[:], std[:], rmse_bound = np.nan, np.nan, float("nan")
    initialized = np.setdiff1d(np.asarray(initialized, np.int64), dropped)

    positions = np.where(use[:, None], pfull, np.nan)
    positions[anchors] = net.positions[anchors]
    unloc = _labels_of(net, free[~use[free]])
    status = (PARTIAL if unloc else OPTIMAL) if run["converged"] else MAX_ITERATIONS
    a = net.positions[anchors]
    extent = float(np.linalg.norm(a.max(0) - a.min(0))) if anchors.size else length
    timings["total"] = time.perf_counter() - t0
    info = {"engine": engine, "loss": loss, "f_scale": f_scale, "initial_cost": run["initial_cost"],
            "cost": run["cost"], "converged": run["converged"], "lambda": run["lambda"],
            "sigma_defaults": sigma_fill, "record_ids": ids, "normalized_residuals": norm_res, "p_values": pv,
            "chi2": chi2, "outliers": outliers, "std": std, "covariance": cov, "rmse_bound": rmse_bound,
            "initialized": _labels_of(net, initialized), "waves": waves,
            "prefit_iterations": prefit, "repaired": _labels_of(net, repaired),
            "factorizations": run.get("factorizations", 0), "cg_iterations": run.get("cg_iterations", 0),
            "undetermined": _labels_of(net, np.flatnonzero(undetermined & ~net.anchors)), "frames": q,
            "timings": timings}
    return Solution(positions=positions, free=free, labels=list(net.labels), method="refine", status=status,
                    residual_norm=float(np.sqrt(z.sum())), solve_time=timings["total"],
                    iterations=int(run["iterations"]), stop_reason=run["reason"], unlocalizable=unloc, info=info,
                    error_bound=float(run["last_step"] * length / extent) if np.isfinite(run["last_step"])
                    else float("nan"))

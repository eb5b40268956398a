"""Measurement noise propagated into the constraints: generalized least squares per building block.

A constraint ``r = sum_j W_j p_j`` is built from measurement records ``y``
(its provenance, ``ConstraintBatch.records_*``), so under noise its residual
at the true (or an estimated) placement is, to first order, ``dr = (dr / dy)
dy`` with ``Cov(dy)`` from each record's sigma.  The constraints of one
*building block* (one Case 1 node's null space, one Case 2.2 set's null
space) come from the same records, so their residuals are correlated: each
block is whitened as a whole, ``r_B -> L_B^{-1} r_B`` with ``L_B L_B^T =
Cov(r_B)`` (Cholesky), which makes ``||R p||^2`` the generalized
least-squares cost of the blocks (correlations *between* blocks that share
records are ignored).  Whitening is invariant to the basis a block's
constraints are written in (``r -> T r`` gives ``L -> T L``), so it also
removes any scaling or normalization choice of the builders.

Derivatives (the estimate ``p`` enters through the relative positions
``X = [p_j - p_owner]`` of the block, ``3 x (s - 1)``; ``N`` is the block's
null basis, ``E N = 0``; the part of ``dN`` inside ``span N`` multiplies the
residuals themselves and is of second order):

* Case 1 (``relative_position/...``): ``E`` is the node's measured ``3 x d``
  matrix, ``dN = -E^+ dE N`` and ``dr_k = -P sum_j N_jk de_j`` with ``P = X
  E^+`` (a rotation up to noise), so ``Cov = (N^T S N) (x) P P^T``, ``S =
  diag(sigma_j^2)``.
* Case 2.2 (``mixed/nullspace``): ``E`` is the MDS embedding ``Y`` of the
  set's estimated ratio matrix ``D``; ``dE N = -1/2 (Y^T Y)^{-1} Y^T dD (Delta
  N)`` to first order (the rotation, reflection and scale of the embedding
  drop out because ``E N = 0``), ``dD_ab = 2 D_ab dx_ab`` with ``x`` the log
  side lengths, whose covariance
  :func:`~optloc.constraints.ratios_batch.log_length_covariance` propagates
  from the records analytically.
* Every other source (Algorithm 3 and coplanar combinations, tetrahedral,
  gravity, constraints given in a file): a scale-only rule per constraint,
  ``Cov = s_c^2 I_r`` with ``s_c^2 = mean(sigma_rel^2 of its records) *
  sum_j |W_j|_F^2 / r |p_j - pbar|^2`` (a residual of relative error
  ``sigma_rel`` on a constraint of that extent); a constraint without
  records takes the median ``sigma_rel`` of all records.

Sigmas.  A record's own ``sigma``; NaN (not given) takes ``sigma[kind]``
from the argument, else :data:`DEFAULT_SIGMA`.  A sigma of 0 is exact: its
contribution to a covariance is zero and every block covariance gets the
floor ``min(block variance) / exact_weight`` (``EXACT_WEIGHT = 1e6``; the
block variance is the mean of its diagonal, the minimum over the blocks
with noise) added to its diagonal, so a block built only from exact
records weighs ``exact_weight`` times the most precise noisy block (a large
finite weight, never a division by zero); when every record is exact the system is returned
unweighted (the weights cannot change an exact solution).

``structure="full"`` whitens the ``3q x 3q`` covariance (the weighted
constraints are ``3q``-row block constraints, so the system is no longer
scalar); ``"kron"`` whitens its coordinate average ``Cov ~ C_q (x) I_3``
(scalar weights kept, the faster ``K`` solve; exact for Case 1 up to
``P P^T = I``).  Blocks with an unlocated node (NaN position) take the
median variance of their batch, isotropic.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from .._utils.checks import choice
from ..data_types import ArrayLike
from ..exceptions import InputError, MeasurementError
from ..measurements import Measurements
from ..system import ConstraintSystem
from .base import ConstraintBatch, csr_shared
from .degeneracy import relative_sigma
from .ratios_batch import LocalFacts, embed_batch, log_length_covariance, side_pairs

__all__ = ["propagated_weights", "WeightedSystem", "DEFAULT_SIGMA", "EXACT_WEIGHT", "STRUCTURES",
           "filled_sigmas"]

#: Sigma of a record that gives none (and no ``sigma[kind]`` is passed): the
#: "realistic" noise of issue 12 (lengths in the units of a cube of side 100).
DEFAULT_SIGMA = {"relative_position": 0.05, "distance": 0.05, "bearing": 0.01, "angle": 0.01, "ratio": 0.005,
                 "z_angle": 0.01, "ray_plane_angle": 0.01, "gravity": 0.01}
#: Weight of an exact block relative to the most precise noisy block (module docstring).
EXACT_WEIGHT = 1e6
STRUCTURES = ("full", "kron")
_CASE1 = ("relative_position/nullspace", "relative_position/combination4", "relative_position/combination3")
_CASE22 = ("mixed/nullspace",)
#: Sets per chunk of the Case 2.2 propagation (memory ~ chunk * n_e * 3 s^2 doubles).
_CHUNK_VALUES = 1_000_000


@dataclass
class WeightedSystem:
    """A re-weighted :class:`~optloc.system.ConstraintSystem` and how it was weighted.

    Attributes
    ----------
    system : ConstraintSystem
        The whitened constraints (same nodes and provenance, one block constraint per building block with
        ``structure="full"``).
    rule : dict
        Source -> ``"case 1"``, ``"case 2.2"`` or ``"scale"`` (module docstring).
    n_blocks : int
        Number of building blocks whitened.
    floor : float
        The variance floor added to every block (exact records).
    exact : bool
        Every record was exact: the system is the input, unweighted.
    seconds : float
        Time spent.
    """

    system: ConstraintSystem
    rule: dict = field(default_factory=dict)
    n_blocks: int = 0
    floor: float = 0.0
    exact: bool = False
    seconds: float = 0.0


def filled_sigmas(measurements: Measurements, sigma: Mapping[str, float] | None = None) -> np.ndarray:
    """Sigma of every record by global id: its own, else ``sigma[kind]``, else :data:`DEFAULT_SIGMA`.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> from optloc.measurements import simulate
    >>> meas = simulate(random_network(20, sensors="distance", seed=0), {"distance": 0.2}, seed=0)
    >>> float(filled_sigmas(meas)[0])
    0.2
    """
    sigma = {**DEFAULT_SIGMA, **dict(sigma or {})}
    out = []
    for kind, t in measurements.tables.items():
        s = np.asarray(t.sigma, float).copy()
        s[np.isnan(s)] = float(sigma.get(kind, np.nan))
        if not np.isfinite(s).all() or (s < 0).any():
            raise MeasurementError(f"{kind}: expected sigma >= 0 and finite for every record (pass sigma={{...}})")
        out.append(s)
    return np.concatenate(out) if out else np.empty(0)


def propagated_weights(system: ConstraintSystem, measurements: Measurements, positions: ArrayLike, *,
                       sigma: Mapping[str, float] | None = None, structure: str = "full",
                       exact_weight: float = EXACT_WEIGHT) -> WeightedSystem:
    """Whiten every building block of ``system`` by its propagated noise covariance at ``positions``.

    Parameters
    ----------
    system : ConstraintSystem
        Constraints built from ``measurements`` (provenance known), e.g.
        ``ConstraintSystem(displacement_constraints(meas).batches, n)``.
    measurements : Measurements
        The records (values and sigmas).
    positions : array_like, shape (n, 3)
        The placement to linearize at (an estimate; NaN rows allowed).
    sigma : mapping, optional
        Kind -> sigma of records that give none (default :data:`DEFAULT_SIGMA`).
    structure : {"full", "kron"}
        Whiten the whole ``3q x 3q`` block covariance, or its ``C_q (x) I_3`` average (scalar weights kept).
    exact_weight : float
        Weight of blocks built only from exact records relative to the most precise noisy block.

    Returns
    -------
    WeightedSystem

    Raises
    ------
    InputError
        For a wrong shape of ``positions`` or an unknown ``structure``.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> from optloc.measurements import simulate
    >>> from optloc.constraints.displacement import displacement_constraints
    >>> net = random_network(30, sensors="relative_position", seed=1)
    >>> meas = simulate(net, {"relative_position": 0.5}, seed=2)
    >>> sys = ConstraintSystem(displacement_constraints(meas).batches, net.n)
    >>> ws = propagated_weights(sys, meas, net.positions)
    >>> ws.rule, bool(np.allclose(ws.system.residuals(net.positions), 0) is False)
    ({'relative_position/nullspace': 'case 1'}, True)
    """
    t0 = time.perf_counter()
    choice(structure, "structure", STRUCTURES)
    pos = np.asarray(positions, float)
    if pos.shape != (system.n, 3):
        raise InputError(f"positions: expected shape ({system.n}, 3), got {pos.shape}")
    sig = filled_sigmas(measurements, sigma)
    if sig.size and not (sig > 0).any():
        return WeightedSystem(system, exact=True, seconds=time.perf_counter() - t0)
    facts = None
    rel = relative_sigma_filled(measurements, sig)
    med_rel = float(np.median(rel[rel > 0])) if (rel > 0).any() else 1.0
    parts, rule = [], {}
    for b in system.batches:
        if b.source in _CASE1 and b.has_records and b.is_scalar:
            rule[b.source] = "case 1"
            parts.append(_case1(b, measurements, sig, pos))
        elif b.source in _CASE22 and b.has_records and b.is_scalar:
            rule[b.source] = "case 2.2"
            facts = facts or LocalFacts(measurements)
            parts.append(_case22(b, facts, sig, pos))
        else:
            rule[b.source] = "scale"
            parts.append(_scale_rule(b, rel, med_rel, pos))
    # the most precise noisy block (mean variance of its rows) sets the scale of "exact"
    level = np.concatenate([np.einsum("bii->b", c) / c.shape[1] for _, _, cs in parts for c in cs if c.size]
                           or [np.ones(1)])
    level = level[np.isfinite(level) & (level > 0)]
    floor = float(level.min()) / exact_weight if level.size else 1.0
    batches, n_blocks = [], 0
    for (b, groups, cov) in parts:
        n_blocks += len(groups)
        batches += _whiten(b, groups, cov, floor, structure)
    out = ConstraintSystem(batches, system.n, labels=system.labels, dedupe=False, n_records=system.n_records)
    return WeightedSystem(out, rule, n_blocks, floor, False, time.perf_counter() - t0)


def relative_sigma_filled(measurements: Measurements, sig: np.ndarray) -> np.ndarray:
    """Relative sigma of every record (as :func:`~optloc.constraints.degeneracy.relative_sigma`) from ``sig``."""
    base = relative_sigma(measurements)
    parts, start = [], 0
    for kind, t in measurements.tables.items():
        s = sig[start : start + len(t)]
        if kind == "distance":
            s = s / np.abs(t.value)
        elif kind == "relative_position":
            s = s / np.linalg.norm(t.value, axis=1)
        parts.append(s)
        start += len(t)
    out = np.concatenate(parts) if parts else base
    return np.where(np.isfinite(out), out, 0.0)


# ------------------------------------------------------------------ blocks
def _blocks_of(b: ConstraintBatch) -> list[np.ndarray]:
    """Constraint indices of each building block (equal node rows and record list), grouped by size."""
    key = np.concatenate([b.nodes, b.records_row[:, None] if b.has_records else np.zeros((b.m, 1), np.int64)],
                         axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    order = np.argsort(inv, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)])
    out = []
    for q in np.unique(counts).tolist():
        blocks = np.flatnonzero(counts == q)
        out.append(order[starts[blocks][:, None] + np.arange(q)[None, :]])
    return out


def _rel(pos: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """``(B, 3, k - 1)`` relative positions ``p_j - p_owner`` of node rows (owner first)."""
    p = pos[nodes]
    return np.transpose(p[:, 1:] - p[:, :1], (0, 2, 1))


def _case1(b: ConstraintBatch, meas: Measurements, sig: np.ndarray, pos: np.ndarray) -> tuple:
    t = meas.tables["relative_position"]
    off = meas.offsets["relative_position"]
    groups = _blocks_of(b)
    covs = []
    # record row of the pair (owner, j): searchsorted on (at, to) keys of the table
    keys = t.at.astype(np.int64) * meas.network.n + t.to
    order = np.argsort(keys)
    for g in groups:
        nb, q = g.shape
        nodes = b.nodes[g[:, 0]]  # (B, k)
        rows = order[np.searchsorted(keys[order], nodes[:, :1] * meas.network.n + nodes[:, 1:])]
        e = np.transpose(t.value[rows], (0, 2, 1))  # (B, 3, d) local measured vectors
        s2 = sig[off + rows] ** 2  # (B, d)
        nmat = np.transpose(b.weights[g][:, :, 1:], (0, 2, 1))  # (B, d, q)
        x = _rel(pos, nodes)
        pmat = x @ np.linalg.pinv(e)  # (B, 3, 3)
        a = np.einsum("bjk,bj,bjl->bkl", nmat, s2, nmat)
        cov = np.einsum("bkl,bij->bkilj", a, pmat @ np.transpose(pmat, (0, 2, 1))).reshape(nb, 3 * q, 3 * q)
        covs.append(cov)
    return b, groups, _stack_nan(groups, covs)


def _case22(b: ConstraintBatch, facts: LocalFacts, sig: np.ndarray, pos: np.ndarray) -> tuple:
    groups = _blocks_of(b)
    s = b.k
    pa, pb = side_pairs(s)
    n_e = pa.size
    covs = []
    for g in groups:
        nb, q = g.shape
        chunk = max(1, _CHUNK_VALUES // max(1, 3 * q * (3 * s * s + s**3)))
        cov_all = np.full((nb, 3 * q, 3 * q), np.nan)
        for start in range(0, nb, chunk):
            gg = g[start : start + chunk]
            sets = b.nodes[gg[:, 0]]
            kmat = np.transpose(b.weights[gg], (0, 2, 1))  # (B, s, q) = Delta N
            x = _rel(pos, sets)

            def project(d2, ok, kmat=kmat, x=x, q=q):
                # dr / dx: G[(k, a), e] = dD_e (H[a, pa_e] K[pb_e, k] + H[a, pb_e] K[pa_e, k])
                y = embed_batch(d2)  # (B, s, 3), centred
                emb = np.transpose(y[:, 1:] - y[:, :1], (0, 2, 1))
                pmat = np.nan_to_num(x) @ np.linalg.pinv(emb)
                yt = np.transpose(y, (0, 2, 1))
                hs = 0.5 * pmat @ np.linalg.pinv(yt @ y) @ yt  # (B, 3, s)
                gm = (np.einsum("bae,bek->bkae", hs[:, :, pa], kmat[:, pb]) +
                      np.einsum("bae,bek->bkae", hs[:, :, pb], kmat[:, pa])) * (2.0 * d2[:, pa, pb])[:, None, None]
                return gm.reshape(len(d2), 3 * q, n_e)

            _, ok, c = log_length_covariance(facts, sets, sig, project)
            c[~ok | ~np.isfinite(x).all(axis=(1, 2))] = np.nan
            cov_all[start : start + len(gg)] = c
        covs.append(cov_all)
    return b, groups, _stack_nan(groups, covs)


def _scale_rule(b: ConstraintBatch, rel: np.ndarray, med_rel: float, pos: np.ndarray) -> tuple:
    """Per-constraint isotropic variance ``s_c^2 I_r`` (module docstring)."""
    m, r = b.m, b.r
    if b.has_records:
        ptr, idx = b.records_csr()
        cnt = np.diff(ptr)
        tot = np.add.reduceat(rel[idx] ** 2, ptr[:-1]) if idx.size else np.zeros(m)
        tot = np.where(cnt > 0, tot, 0.0)
        s2 = np.where(cnt > 0, tot / np.maximum(cnt, 1), med_rel**2)
    else:
        s2 = np.full(m, med_rel**2)
    p = pos[b.nodes]
    pbar = np.nanmean(p, axis=1, keepdims=True)
    ext = (np.linalg.norm(b.blocks, axis=(2, 3)) ** 2 / r) * np.sum((p - pbar) ** 2, axis=2)
    var = s2 * ext.sum(axis=1)
    cov = var[:, None, None] * np.eye(r)[None]
    return b, [np.arange(m)[:, None]], [cov]


def _stack_nan(groups: list, covs: list) -> list:
    """Replace the covariances of blocks with NaN (unlocated node, undetermined set) by the batch median."""
    good = [c[np.isfinite(c).all(axis=(1, 2))] for c in covs]
    tr = np.concatenate([np.einsum("bii->b", c) / c.shape[1] for c in good if c.size] or [np.ones(1)])
    med = float(np.median(tr)) if tr.size else 1.0
    out = []
    for c in covs:
        bad = ~np.isfinite(c).all(axis=(1, 2))
        if bad.any():
            c = c.copy()
            c[bad] = med * np.eye(c.shape[1])
        out.append(c)
    return out


def _whiten(b: ConstraintBatch, groups: list, covs: list, floor: float, structure: str) -> list:
    out = []
    for g, cov in zip(groups, covs):
        nb, q = g.shape
        rows = cov.shape[1]
        c = 0.5 * (cov + np.transpose(cov, (0, 2, 1)))
        lam_max = np.linalg.eigvalsh(c)[:, -1] if rows > 1 else c[:, 0, 0]
        c = c + np.maximum(floor, 1e-9 * np.maximum(lam_max, 0.0))[:, None, None] * np.eye(rows)
        recs = None if not b.has_records else csr_shared(b.records_ptr, b.records_idx, b.records_row[g[:, 0]])
        common = dict(source=b.source + "/weighted", owner=b.owner[g[:, 0]], check=False, records=recs,
                      user_index=b.user_index[g[:, 0]])
        if b.is_scalar and structure == "kron" and rows == 3 * q:
            cq = np.einsum("bkili->bkl", c.reshape(nb, q, 3, q, 3)) / 3.0
            lq = np.linalg.cholesky(cq)
            wts = _tri_solve(lq, b.weights[g])
            flat = wts.reshape(nb * q, b.k)
            rec_rows = None if recs is None else (recs[0], recs[1], np.repeat(recs[2], q))
            out.append(ConstraintBatch(np.repeat(b.nodes[g[:, 0]], q, axis=0), weights=flat,
                                       **{**common, "owner": np.repeat(common["owner"], q),
                                          "records": rec_rows, "user_index": np.repeat(common["user_index"], q)}))
            continue
        lmat = np.linalg.cholesky(c)
        blocks = b.blocks[g]  # (B, q, k, r0, 3)
        stacked = np.transpose(blocks, (0, 2, 1, 3, 4)).reshape(nb, b.k, rows, 3)  # rows (constraint, row)
        white = _tri_solve(lmat[:, None], stacked)  # L^{-1} per node block
        out.append(ConstraintBatch(b.nodes[g[:, 0]], blocks=white, **common))
    return out


def _tri_solve(lower: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``L^{-1} rhs`` for stacks of lower-triangular ``L`` (broadcast over leading axes)."""
    lo = np.broadcast_to(lower, rhs.shape[:-2] + lower.shape[-2:])
    return np.linalg.solve(lo, rhs)

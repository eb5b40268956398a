"""Fisher information of the raw measurements, with the local frames eliminated.

Noise models, as :func:`optloc.measurements.simulate` draws them, with
``s`` the record's sigma:

=====================  ==========================================  =====================
kind                   noise                                       weight of a row
=====================  ==========================================  =====================
relative_position      ``N(0, s^2)`` per component                 ``1 / s^2`` (3 rows)
distance               ``N(0, s^2)``                               ``1 / s^2``
bearing, gravity       tangent-plane Gaussian, ``s^2 / 2`` per     ``2 / s^2`` (3 rows)
                       tangent direction
angle, z_angle,        ``N(0, s^2)`` (radians)                     ``1 / s^2``
ray_plane_angle
ratio                  relative: ``r (1 + N(0, s^2))``             ``1 / (r s)^2``
=====================  ==========================================  =====================

The bearing and gravity rows of the Jacobian lie in the tangent plane of the
value (``g^T J = 0``), so ``J^T (2 / s^2) J`` over the three rows equals the
information of the two tangent components.  The clipping of angles to
``[0, pi]`` and the absolute value of distances and ratios are ignored (they
matter only within a few sigma of 0 or pi).

Sigma conventions.  A record's ``sigma`` is its table's value; NaN (not
given) takes ``sigma[kind]`` from the ``sigma=`` argument, or is an error
(:class:`~optloc.exceptions.MeasurementError` naming the kind).  A record
with sigma 0 is exact: it gets a large finite weight, :data:`EXACT_WEIGHT`
times the strongest noisy row (per unit row norm: ``w |J_row|^2`` is the
information a row adds, in 1 / length^2 for every kind), so the bound is
the one of the exact constraint to about ``1 / EXACT_WEIGHT`` relative (a
finite weight, never a division by zero).  When every record is exact
(``exact`` is True) the information is infinite; the matrices then hold
unit weights (structure only) and :func:`~optloc.accuracy.crb.crb` returns
zero bounds for the determined nodes.

Frames are nuisance parameters local to their node: the frame block of the
information is block diagonal (3 x 3 per frame node), so the Schur complement
``S = F_pp - F_pw F_ww^+ F_wp`` on the positions is sparse and exact, with a
pseudo-inverse for frames that the node's records leave partly free (a
single bearing leaves the roll about its ray): a frame direction with no
information has none on the positions either.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..data_types import ArrayLike
from ..exceptions import MeasurementError
from ..linalg.tolerances import RANK_RTOL
from ..measurements import Measurements, MeasurementTable
from .jacobian import MeasurementJacobian, measurement_jacobian

__all__ = ["DEFAULT_RELATIVE_SIGMA", "EXACT_FLOOR", "table_sigmas",
           "FisherInformation", "fisher_information", "row_weights", "record_sigmas", "eliminate_frames",
           "EXACT_WEIGHT"]

#: Weight of an exact (sigma 0) record relative to the strongest noisy row
#: (per unit row norm).  1e6 keeps the factorization of the information
#: accurate (its condition number grows by at most this factor) while the
#: bound differs from the exactly constrained one by about 1e-6 relative.
EXACT_WEIGHT = 1e6
#: Sigma of records without one when nothing else gives it, in the kind's unit (radians; relative for
#: ratios; times a typical length for distances and relative positions).
DEFAULT_RELATIVE_SIGMA = 0.01
#: Sigma, relative to a kind's unit, at which the starts test exact records (sigma 0): the arithmetic's precision.
EXACT_FLOOR = 1e-9


@dataclass
class FisherInformation:
    """Fisher information of the measurements at a placement.

    Attributes
    ----------
    positions : scipy.sparse.csc_matrix
        ``(3 n_f, 3 n_f)`` information on the free positions, frames eliminated.
    full : scipy.sparse.csr_matrix
        Information on positions and frames (``J^T W J``), columns as in the Jacobian.
    jacobian : MeasurementJacobian
    weights : numpy.ndarray
        Weight of each Jacobian row.
    frame_rank : numpy.ndarray
        Rank (0..3) of each frame node's 3 x 3 block: 3 when its records fix its frame.
    exact : bool
        Every record is exact (sigma 0): the information is infinite and the matrices are structural.
    n_exact : int
        Number of exact records.
    """

    positions: sp.csc_matrix
    full: sp.csr_matrix
    jacobian: MeasurementJacobian
    weights: np.ndarray
    frame_rank: np.ndarray
    exact: bool
    n_exact: int

    @property
    def free(self) -> np.ndarray:
        """Free node indices (unknown ``3u .. 3u+2`` is node ``free[u]``)."""
        return self.jacobian.free


def record_sigmas(measurements: Measurements, sigma: Mapping[str, float] | None = None) -> np.ndarray:
    """Sigma of every record in global id order (NaN filled from ``sigma[kind]``).

    Raises
    ------
    MeasurementError
        For a record without sigma and no ``sigma[kind]``, or a negative sigma.
    """
    sigma = dict(sigma or {})
    out = []
    for kind, t in measurements.tables.items():
        s = t.sigma.astype(float).copy()
        miss = np.isnan(s)
        if miss.any():
            if kind not in sigma:
                raise MeasurementError(
                    f"{kind}: {int(miss.sum())} record(s) have no sigma; give each record a sigma or pass "
                    f"sigma={{{kind!r}: ...}}")
            s[miss] = float(sigma[kind])
        if (s < 0).any() or not np.isfinite(s).all():
            raise MeasurementError(f"{kind}: expected sigma >= 0 and finite, got {s[(s < 0) | ~np.isfinite(s)][0]}")
        out.append(s)
    return np.concatenate(out) if out else np.empty(0)


def table_sigmas(t: MeasurementTable, unit: float, default: float | None = None) -> np.ndarray:
    """Sigmas of one :class:`~optloc.measurements.MeasurementTable` for the starts' plausibility tests.

    Missing sigmas take ``default``, else the median of the table's given
    ones, else :data:`DEFAULT_RELATIVE_SIGMA` times ``unit`` (a typical value of
    the kind: 1 for radians and ratios, a typical length for distances);
    exact records (0) are floored at :data:`EXACT_FLOOR` times ``unit``.

    Examples
    --------
    >>> from optloc.measurements import MeasurementTable
    >>> t = MeasurementTable("distance", np.array([0, 1]), np.array([1, 2]), np.ones(2), np.array([np.nan, 0.1]))
    >>> table_sigmas(t, 1.0).tolist()
    [0.1, 0.1]
    """
    s = np.where(np.isfinite(t.sigma), t.sigma, np.nan)
    if default is not None:
        fill = default
    else:
        fill = np.nanmedian(s) if np.isfinite(s).any() else DEFAULT_RELATIVE_SIGMA * unit
    return np.maximum(np.where(np.isfinite(s), s, fill), EXACT_FLOOR * unit)


def row_weights(measurements: Measurements, jac: MeasurementJacobian,
                sigma: Mapping[str, float] | None = None,
                exact_weight: float = EXACT_WEIGHT) -> tuple[np.ndarray, int, bool]:
    """Weight of each Jacobian row (module docstring): ``(weights, n_exact, all_exact)``.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> from optloc.measurements import simulate
    >>> meas = simulate(random_network(20, sensors="distance", seed=0), {"distance": 0.5}, seed=0)
    >>> w, n_exact, exact = row_weights(meas, measurement_jacobian(meas))
    >>> float(w[0]), n_exact, exact
    (4.0, 0, False)
    """
    s_rec = record_sigmas(measurements, sigma)
    kinds = np.concatenate([[k] * len(t) for k, t in measurements.tables.items()]) if measurements.tables \
        else np.empty(0, object)
    dim = np.diff(jac.record_rows)
    s_row = np.repeat(s_rec, dim)
    k_row = np.repeat(kinds, dim)
    scale = np.ones_like(s_row)
    scale[(k_row == "bearing") | (k_row == "gravity")] = np.sqrt(0.5)  # sigma^2 / 2 per tangent direction
    ratio = k_row == "ratio"
    scale[ratio] = np.abs(jac.values[ratio])  # relative noise: sd r s
    sd = s_row * scale
    exact = sd == 0
    w = np.zeros_like(sd)
    w[~exact] = 1.0 / sd[~exact] ** 2
    n_exact = int((s_rec == 0).sum())
    if exact.all():
        return np.ones_like(sd), n_exact, bool(sd.size)
    if exact.any():
        m = jac.matrix
        norm2 = np.asarray(m.multiply(m).sum(axis=1)).ravel()
        strongest = float((w[~exact] * norm2[~exact]).max())
        w[exact] = exact_weight * strongest / np.where(norm2[exact] > 0, norm2[exact], 1.0)
    return w, n_exact, False


def eliminate_frames(full: sp.spmatrix, n_position: int,
                     rank_tolerance: float = RANK_RTOL) -> tuple[sp.csc_matrix, np.ndarray]:
    """Schur complement of the (block diagonal) frame part: ``(S, frame_rank)``.

    ``full`` is a PSD matrix on positions (first ``n_position`` unknowns) and
    3 x 3 frame blocks; each block is pseudo-inverted with eigenvalues
    ``<= rank_tolerance * lambda_max(block)`` set aside.

    Examples
    --------
    >>> a = sp.csr_matrix(np.diag([2.0, 2, 2, 1, 1, 0]))   # one position node, one frame missing a direction
    >>> s, rank = eliminate_frames(a, 3)
    >>> s.toarray().diagonal().tolist(), rank.tolist()
    ([2.0, 2.0, 2.0], [2])
    """
    full = sp.csr_matrix(full)
    npos, nw = n_position, (full.shape[0] - n_position) // 3
    fpp = full[:npos, :npos]
    if nw == 0:
        return fpp.tocsc(), np.zeros(0, np.int64)
    fpw = full[:npos, npos:]
    fww = full[npos:, npos:].tocoo()
    blocks = np.zeros((nw, 3, 3))
    same = (fww.row // 3) == (fww.col // 3)
    if not same.all():
        raise ValueError("eliminate_frames: the frame part must be block diagonal (3 x 3 per frame)")
    np.add.at(blocks, (fww.row // 3, fww.row % 3, fww.col % 3), fww.data)
    lam, vec = np.linalg.eigh(0.5 * (blocks + blocks.transpose(0, 2, 1)))
    keep = lam > rank_tolerance * np.maximum(lam[:, -1:], 0.0)
    keep &= lam > 0
    inv_lam = np.where(keep, 1.0 / np.where(keep, lam, 1.0), 0.0)
    pinv = np.einsum("nij,nj,nkj->nik", vec, inv_lam, vec)
    ii = 3 * np.arange(nw)[:, None, None] + np.arange(3)[None, :, None]
    jj = 3 * np.arange(nw)[:, None, None] + np.arange(3)[None, None, :]
    binv = sp.csr_matrix((pinv.ravel(), (np.broadcast_to(ii, pinv.shape).ravel(),
                                         np.broadcast_to(jj, pinv.shape).ravel())), shape=(3 * nw, 3 * nw))
    s = (fpp - fpw @ binv @ fpw.T).tocsc()
    s = 0.5 * (s + s.T)
    return s.tocsc(), keep.sum(axis=1).astype(np.int64)


def fisher_information(measurements: Measurements, positions: ArrayLike | None = None,
                       frames: ArrayLike | None = None, *,
                       sigma: Mapping[str, float] | None = None, exact_weight: float = EXACT_WEIGHT,
                       rank_tolerance: float = RANK_RTOL) -> FisherInformation:
    """Fisher information of the measurements at a placement (module docstring), frames eliminated.

    Parameters
    ----------
    measurements : Measurements
    positions, frames : array_like, optional
        The placement (default: the network's, the truth of a simulation).
    sigma : mapping, optional
        Kind -> sigma for records without one (NaN).
    exact_weight : float
        Relative weight of exact (sigma 0) records, :data:`EXACT_WEIGHT`.
    rank_tolerance : float
        Relative eigenvalue threshold of the 3 x 3 frame blocks.

    Returns
    -------
    FisherInformation

    Examples
    --------
    >>> from optloc.network import Network
    >>> from optloc.measurements import simulate
    >>> net = Network([[0, 0, 0], [3, 0, 0], [0, 4, 0], [0, 0, 5]], [(0, 1), (0, 2), (0, 3)],
    ...               anchors=[1, 2, 3], sensors={0: "distance"}, seed=0)
    >>> info = fisher_information(simulate(net, {"distance": 0.1}))
    >>> info.positions.toarray().round(6).tolist()   # 1 / sigma^2 per axis-aligned distance
    [[100.0, 0.0, 0.0], [0.0, 100.0, 0.0], [0.0, 0.0, 100.0]]
    """
    jac = measurement_jacobian(measurements, positions, frames)
    w, n_exact, exact = row_weights(measurements, jac, sigma, exact_weight)
    jw = sp.diags(np.sqrt(w)) @ jac.matrix
    full = (jw.T @ jw).tocsr()
    s, frame_rank = eliminate_frames(full, jac.n_position, rank_tolerance)
    return FisherInformation(s, full, jac, w, frame_rank, exact, n_exact)

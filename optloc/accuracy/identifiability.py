"""Per-node verdict "determined by the measurements to first order".

A free node is determined when every first-order motion of the unknowns
(free positions and frame nuisances, anchors fixed) that leaves every
record's value unchanged leaves the node in place: the null space of the
measurement Jacobian ``J`` (:mod:`optloc.accuracy.jacobian`) vanishes on its
three coordinates.  Noise plays no part: the test is on the Jacobian at a
placement (the network's positions, or any, e.g. a random one), not on the
values.

Method.  ``J^T J`` with the frames eliminated by their (local, 3 x 3)
Schur complement (:func:`~optloc.accuracy.fisher.eliminate_frames`) is a
sparse PSD matrix on the positions whose null space is exactly the
projection of ``Null(J)`` on the positions; its null basis comes from
:func:`optloc.linalg.nullspace.psd_null` and the per-node freedom from
:meth:`optloc.linalg.nullspace.NullSpace.freedom`, with the tolerances of
:mod:`optloc.linalg.tolerances`.  Rows and columns are made unit-free before
(length rows divided and position columns multiplied by the median edge
length), so the relative rank threshold does not depend on units or scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .._utils.checks import matrix_norm1
from ..data_types import ArrayLike
from ..linalg.nullspace import NullSpace, psd_null
from ..linalg.tolerances import NODE_TOL, RANK_RTOL
from ..measurements import Measurements
from .fisher import eliminate_frames
from .jacobian import MeasurementJacobian, measurement_jacobian

__all__ = ["Identifiability", "identifiability"]

_LENGTH_KINDS = ("relative_position", "distance")
#: Entries of the frame-eliminated matrix below this many machine epsilons of
#: ``||J^T J||_1`` are cancellation rounding (they shift eigenvalues by far
#: less than the rank threshold, :data:`~optloc.linalg.tolerances.RANK_RTOL`).
_CANCELLATION = 8.0


@dataclass
class Identifiability:
    """Which free nodes the measurements determine to first order.

    Attributes
    ----------
    free : numpy.ndarray
        Free node indices.
    freedom : numpy.ndarray
        Per free node, the dimension (0..3) of the motions the measurements leave it.
    nullity : int
        ``dim Null(J)`` (positions and frames).
    rank : int
        ``rank J``.
    position_nullity : int
        Dimension of the projection of ``Null(J)`` on the free positions.
    frame_freedom : numpy.ndarray
        Per frame node (``jacobian.frame_nodes``), frame directions its own
        records leave free at fixed positions (e.g. 1 for the roll about a single bearing).
    null_space : NullSpace
        The null space on the positions (position columns scaled by the median edge length).
    jacobian : MeasurementJacobian
    """

    free: np.ndarray
    freedom: np.ndarray
    nullity: int
    rank: int
    position_nullity: int
    frame_freedom: np.ndarray
    null_space: NullSpace
    jacobian: MeasurementJacobian

    @property
    def determined(self) -> np.ndarray:
        """Per free node: True when determined to first order."""
        return self.freedom == 0

    @property
    def undetermined_nodes(self) -> np.ndarray:
        """Indices of the free nodes that are not determined."""
        return self.free[self.freedom > 0]


def _unit_free(meas: Measurements, jac: MeasurementJacobian, p: np.ndarray) -> sp.csr_matrix:
    """``J`` with length rows divided, and position columns multiplied, by the median edge length."""
    e = meas.network.edges
    length = float(np.median(np.linalg.norm(p[e[:, 1]] - p[e[:, 0]], axis=1))) if len(e) else 1.0
    kinds = np.concatenate([[k] * len(t) for k, t in meas.tables.items()]) if meas.tables else np.empty(0, object)
    row_kind = np.repeat(kinds, np.diff(jac.record_rows))
    rs = np.where(np.isin(row_kind, _LENGTH_KINDS), 1.0 / length, 1.0)
    cs = np.ones(jac.matrix.shape[1])
    cs[: jac.n_position] = length
    return (sp.diags(rs) @ jac.matrix @ sp.diags(cs)).tocsr()


def identifiability(measurements: Measurements, positions: ArrayLike | None = None, frames: ArrayLike | None = None, *,
                    rank_tolerance: float = RANK_RTOL, node_tolerance: float = NODE_TOL) -> Identifiability:
    """Per free node: is it determined by the measurements to first order? (module docstring)

    Parameters
    ----------
    measurements : Measurements
        The records (only which node measured what, and of which kind).
    positions, frames : array_like, optional
        Placement to test at (default: the network's, which must be known).
    rank_tolerance, node_tolerance : float
        As in :mod:`optloc.linalg.tolerances`.

    Returns
    -------
    Identifiability

    Examples
    --------
    >>> from optloc.network import Network
    >>> from optloc.measurements import simulate
    >>> pos = [[1, 1, 1], [0, 0, 0], [3, 0, 0], [0, 4, 0]]
    >>> net = Network(pos, [(0, 1), (0, 2)], anchors=[1, 2, 3], sensors={0: "distance"}, seed=0)
    >>> identifiability(simulate(net)).freedom.tolist()     # two distances leave a circle
    [1]
    >>> net = Network(pos, [(0, 1), (0, 2), (0, 3)], anchors=[1, 2, 3], sensors={0: "distance"}, seed=0)
    >>> identifiability(simulate(net)).freedom.tolist()     # three: determined (up to a flip)
    [0]
    """
    jac = measurement_jacobian(measurements, positions, frames)
    p = measurements.network.positions if positions is None else np.asarray(positions, float)
    js = _unit_free(measurements, jac, p)
    a = (js.T @ js).tocsr()
    s, frame_rank = eliminate_frames(a, jac.n_position, rank_tolerance)
    # the elimination cancels exactly in the directions a frame absorbs, leaving rounding of order
    # eps * ||J^T J||; drop it, or psd_null would judge the rank relative to the rounding's norm
    s = s.tocsr()
    s.data[np.abs(s.data) <= _CANCELLATION * np.finfo(float).eps * matrix_norm1(a)] = 0.0
    s.eliminate_zeros()
    v, complete = psd_null(s, rank_tolerance=rank_tolerance)
    ns = NullSpace(free=jac.free, block=3, pieces=[(np.arange(jac.n_position), v)] if v.shape[1] else [],
                   complete=complete, lambda_min=None, norm1=float(matrix_norm1(s)) if s.shape[0] else 0.0,
                   rank_tolerance=rank_tolerance, method="psd_null")
    frame_free = 3 - frame_rank
    nullity = int(v.shape[1] + frame_free.sum())
    return Identifiability(free=jac.free, freedom=ns.freedom(node_tolerance), nullity=nullity,
                           rank=int(js.shape[1] - nullity), position_nullity=int(v.shape[1]),
                           frame_freedom=frame_free, null_space=ns, jacobian=jac)

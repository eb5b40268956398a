"""Per-batch constraint data of the owner-side kernels (ADMM's prox, the partitioned gradient).

A :class:`ConstraintBlock` holds one :class:`~optloc.constraints.base.ConstraintBatch`
with its anchor members folded into a constant: for constraint ``c``,
``sum_j W_cj p_j = A_c z_c + b_c`` where ``z_c`` are the free members' values
(anchor slots zero) and ``b_c = sum_{j anchor} W_cj p_j``.  Scalar weights
act on each coordinate alike (``A_c = w_c (x) I_3``); block constraints keep
their ``r x 3`` blocks.  Every operation is vectorized over the batch.
"""

from __future__ import annotations

import numpy as np

from ..constraints.base import ConstraintBatch

__all__ = ["ConstraintBlock"]


class ConstraintBlock:
    """One batch: free slots, anchor data, and the weights with anchor columns zeroed.

    Parameters
    ----------
    batch : ConstraintBatch
    free_index : numpy.ndarray
        Length ``n``: the local index of each free node, -1 for anchors
        (and for nodes the caller does not hold).
    anchor_values : numpy.ndarray
        ``(n, 3)``: anchor positions on the anchor rows (other rows unread).

    Attributes
    ----------
    fi : numpy.ndarray
        ``(m, k)`` local free index of each member, -1 for anchors.
    b : numpy.ndarray
        ``(m, 3)`` (scalar) or ``(m, r)`` (blocks): the anchors' constant part of the residuals.

    Examples
    --------
    >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    >>> blk = ConstraintBlock(b, np.array([-1, 0, -1]), np.array([[0.0, 0, 0], [0, 0, 0], [2, 4, 6]]))
    >>> blk.b.tolist(), blk.apply(np.ones((1, 3, 3))).tolist()   # residual part of the free member
    ([[2.0, 4.0, 6.0]], [[-2.0, -2.0, -2.0]])
    """

    def __init__(self, batch: ConstraintBatch, free_index: np.ndarray, anchor_values: np.ndarray) -> None:
        self.nodes = batch.nodes
        self.fi = free_index[batch.nodes]  # (m, k), -1 for anchors
        self.free = self.fi >= 0
        self.scalar = batch.is_scalar
        if self.scalar:
            w = batch.weights
            self.b = np.einsum("mk,mkc->mc", np.where(self.free, 0.0, w), anchor_values[batch.nodes])
            self.w = np.where(self.free, w, 0.0)
            self.ww = np.sum(self.w**2, axis=1)
        else:
            blk = batch.blocks
            anc = np.where(self.free[:, :, None, None], 0.0, blk)
            self.b = np.einsum("mkrc,mkc->mr", anc, anchor_values[batch.nodes])
            self.a = np.where(self.free[:, :, None, None], blk, 0.0)
            self.aat = np.einsum("mkrc,mksc->mrs", self.a, self.a)
        self.atb = self.adjoint(self.b)  # (m, k, 3)

    def adjoint(self, y: np.ndarray) -> np.ndarray:
        """``A_c^T y_c`` for every constraint: ``(m, k, 3)`` from residuals ``y``."""
        if self.scalar:
            return self.w[:, :, None] * y[:, None, :]
        return np.einsum("mkrc,mr->mkc", self.a, y)

    def apply(self, z: np.ndarray) -> np.ndarray:
        """``A_c z_c`` for every constraint from slot values ``z`` of shape ``(m, k, 3)``."""
        if self.scalar:
            return np.einsum("mk,mkc->mc", self.w, z)
        return np.einsum("mkrc,mkc->mr", self.a, z)

    def factor(self, rho: float) -> None:
        """Factor ``S = rho/2 I + A A^T`` (Woodbury) for :meth:`prox` at penalty ``rho``."""
        if self.scalar:
            self.sinv = 1.0 / (0.5 * rho + self.ww)
        else:
            r = self.aat.shape[1]
            self.sinv = np.linalg.inv(self.aat + 0.5 * rho * np.eye(r))  # batch of r x r (r <= 6)

    def prox(self, v: np.ndarray, rho: float) -> np.ndarray:
        """``argmin_z ||A z + b||^2 + rho/2 ||z - v||^2`` per constraint (after :meth:`factor`)."""
        q = rho * v - 2.0 * self.atb
        aq = self.apply(q)
        y = aq * self.sinv[:, None] if self.scalar else np.einsum("mrs,ms->mr", self.sinv, aq)
        return (q - self.adjoint(y)) / rho

    def scale(self) -> np.ndarray:
        """Mean squared free block norm of each constraint (the scale of the default penalty)."""
        sq = self.ww if self.scalar else np.einsum("mrs->m", self.aat) / 3.0
        return sq / np.maximum(self.free.sum(axis=1), 1)

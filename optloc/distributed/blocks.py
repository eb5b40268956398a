"""Constraint data of the owner-side kernels (ADMM, the partitioned gradient), per batch and stacked.

A :class:`ConstraintBlock` holds one :class:`~optloc.constraints.base.ConstraintBatch`
with its anchor members folded into a constant: for constraint ``c``,
``sum_j W_cj p_j = A_c z_c + b_c`` where ``z_c`` are the free members' values
(anchor slots zero) and ``b_c = sum_{j anchor} W_cj p_j``.  Scalar weights
act on each coordinate alike (``A_c = w_c (x) I_3``); block constraints keep
their ``r x 3`` blocks.  Every operation is vectorized over the batch.
:class:`StackedRows` stacks all batches into sparse matrices so that a
kernel over every constraint is one sparse product (:mod:`optloc.distributed.admm`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp

from ..constraints.base import ConstraintBatch

__all__ = ["ConstraintBlock", "StackedRows", "block_diagonal"]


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


def _csr(vals: list[np.ndarray], rows: list[np.ndarray], cols: list[np.ndarray], shape: tuple[int, int]
         ) -> sp.csr_matrix:
    """A CSR matrix from lists of triplet pieces (possibly none)."""
    def cat(xs, dtype):
        return np.concatenate(xs) if xs else np.zeros(0, dtype)

    return sp.csr_matrix((cat(vals, float), (cat(rows, np.int64), cat(cols, np.int64))), shape=shape)


def block_diagonal(mats: Sequence[np.ndarray]) -> sp.csr_matrix:
    """One sparse block-diagonal matrix from batches of square blocks ``(m, r, r)`` (``r`` may differ).

    Examples
    --------
    >>> block_diagonal([np.ones((2, 1, 1)), 2 * np.ones((1, 2, 2))]).toarray().tolist()
    [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 2.0, 2.0], [0.0, 0.0, 2.0, 2.0]]
    """
    rows, cols, vals, off = [], [], [], 0
    for a in mats:
        m, r = a.shape[0], a.shape[1]
        base = off + r * np.arange(m)[:, None, None]
        rows.append(np.broadcast_to(base + np.arange(r)[None, :, None], a.shape).ravel())
        cols.append(np.broadcast_to(base + np.arange(r)[None, None, :], a.shape).ravel())
        vals.append(a.ravel())
        off += m * r
    return _csr(vals, rows, cols, (off, off))


class StackedRows:
    """The batches' free parts stacked as sparse matrices, for kernels vectorized over all constraints.

    Scalar constraints give ``C`` (``m_s x n_f``, acting on each coordinate
    of ``(n_f, 3)`` values alike), block constraints give ``G`` (``R x 3 n_f``
    on the flattened values, ``R`` the sum of their row counts), both in
    batch order; anchors are folded into the constants ``b`` as in
    :class:`ConstraintBlock`.  ``incidence_*`` is the ``n_f x m`` 0/1 matrix of
    free members (a member with a zero weight counts: it holds a copy).

    Parameters
    ----------
    blocks : sequence of ConstraintBlock
    n_free : int
        Number of free nodes (the range of the local free indices).

    Attributes
    ----------
    C, b_s, ww : sparse ``(m_s, n_f)``, ``(m_s, 3)``, ``(m_s,)``
        Scalar weights, anchor constants, squared weight norms ``|w_c|^2``.
    G, b_b, aat, r : sparse ``(R, 3 n_f)``, ``(R,)``, list of ``(m, r, r)``, ``(m_b,)``
        Block rows, anchor constants, ``A_c A_c^T`` per block batch, rows per constraint.
    incidence_s, incidence_b : sparse ``(n_f, m_s)``, ``(n_f, m_b)``

    Examples
    --------
    >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    >>> blk = ConstraintBlock(b, np.array([-1, 0, -1]), np.array([[0.0, 0, 0], [0, 0, 0], [2, 4, 6]]))
    >>> rows = StackedRows([blk], 1)
    >>> rows.C.toarray().tolist(), rows.b_s.tolist(), rows.ww.tolist()
    ([[-2.0]], [[2.0, 4.0, 6.0]], [4.0])
    """

    def __init__(self, blocks: Sequence[ConstraintBlock], n_free: int) -> None:
        sc = [bt for bt in blocks if bt.scalar]
        bl = [bt for bt in blocks if not bt.scalar]
        self.n_free = int(n_free)
        self.C, self.incidence_s = self._scalar(sc)
        self.b_s = np.concatenate([bt.b for bt in sc]) if sc else np.zeros((0, 3))
        self.ww = np.concatenate([bt.ww for bt in sc]) if sc else np.zeros(0)
        self.G, self.incidence_b = self._block(bl)
        self.b_b = np.concatenate([bt.b.ravel() for bt in bl]) if bl else np.zeros(0)
        self.aat = [bt.aat for bt in bl]
        self.r = np.concatenate([np.full(bt.fi.shape[0], bt.aat.shape[1]) for bt in bl]) if bl else np.zeros(0, int)

    @property
    def m_s(self) -> int:
        """Number of scalar constraints."""
        return int(self.C.shape[0])

    @property
    def m_b(self) -> int:
        """Number of block constraints."""
        return int(self.r.size)

    def _incidence(self, fis: list[np.ndarray]) -> sp.csr_matrix:
        rows, cols, off = [], [], 0
        for fi in fis:
            c, j = np.nonzero(fi >= 0)
            rows.append(fi[c, j])
            cols.append(off + c)
            off += fi.shape[0]
        return _csr([np.ones(r.size) for r in rows], rows, cols, (self.n_free, off))

    def _scalar(self, sc: list[ConstraintBlock]) -> tuple[sp.csr_matrix, sp.csr_matrix]:
        inc = self._incidence([bt.fi for bt in sc])
        rows, cols, vals, off = [], [], [], 0
        for bt in sc:
            c, j = np.nonzero(bt.free)
            rows.append(off + c)
            cols.append(bt.fi[c, j])
            vals.append(bt.w[c, j])
            off += bt.fi.shape[0]
        return _csr(vals, rows, cols, (off, self.n_free)), inc

    def _block(self, bl: list[ConstraintBlock]) -> tuple[sp.csr_matrix, sp.csr_matrix]:
        inc = self._incidence([bt.fi for bt in bl])
        rows, cols, vals, off = [], [], [], 0
        for bt in bl:
            m, k, r, _ = bt.a.shape
            c, j = np.nonzero(bt.free)
            rr = off + r * c[:, None, None] + np.arange(r)[None, :, None]   # (f, r, 1)
            cc = 3 * bt.fi[c, j][:, None, None] + np.arange(3)[None, None, :]  # (f, 1, 3)
            shape = (c.size, r, 3)
            rows.append(np.broadcast_to(rr, shape).ravel())
            cols.append(np.broadcast_to(cc, shape).ravel())
            vals.append(bt.a[c, j].ravel())
            off += m * r
        return _csr(vals, rows, cols, (off, 3 * self.n_free)), inc

    def row_norms(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean squared row norm of each constraint's free part: ``|w_c|^2`` (scalar), ``tr(A_c A_c^T) / r``."""
        nb = np.concatenate([np.einsum("mrr->m", a) / a.shape[1] for a in self.aat]) if self.aat else np.zeros(0)
        return self.ww.copy(), nb

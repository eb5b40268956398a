"""ConstraintSystem: stacks constraints into the sparse matrix ``R``.

Rows of ``R`` are constraint rows, columns the ``3 n`` coordinates (node ``i``
at columns ``3i .. 3i+2``), so the cost is ``J(p) = ||R p||^2`` and the
information matrix is ``M = R^T R`` (fang2020-mixed-measurements (39)).  When
every constraint has scalar weights, ``R = C (x) I_3`` and ``M = K (x) I_3``
with ``K = C^T C`` of size ``n x n``: solvers then factor ``K_ff`` once and
solve three right-hand sides.

Provenance.  Constraints are numbered over ``system.batches`` in order
(constraint ``c`` of batch ``b`` is ``batch_offsets[b] + c``, as
:class:`~optloc.distributed.base.NeighbourStructure` numbers them); rows of
``R`` are *not* in that order (the scalar constraints come first, three rows
each, then the rows of the block constraints), so :attr:`ConstraintSystem.row_constraint`
gives the constraint of every row, and :attr:`ConstraintSystem.constraint_records`
the measurement records (global ids, :mod:`optloc.measurements`) behind
every constraint.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from ._utils.checks import anchor_block, anchor_mask
from .constraints.base import ConstraintBatch, csr_concatenate, csr_shared, csr_take
from .data_types import AnchorSpec, ArrayLike, Positions
from .exceptions import InputError

__all__ = ["ConstraintSystem", "Partition", "AnchoredSystem"]

#: Decimal digits kept when recognizing two constraints as the same.
_DEDUPE_DIGITS = 10


@dataclass(frozen=True)
class Partition:
    """Free/anchor split of a system.

    Attributes
    ----------
    free, anchors : numpy.ndarray
        Node indices, increasing.
    K_ff, K_fa : scipy.sparse.csc_matrix or None
        Blocks of ``K`` (scalar systems only).
    M_ff, M_fa : scipy.sparse.csc_matrix
        Blocks of ``M`` (``3 n_f x 3 n_f`` and ``3 n_f x 3 n_a``).
    """

    free: np.ndarray
    anchors: np.ndarray
    K_ff: sp.csc_matrix | None
    K_fa: sp.csc_matrix | None
    M_ff: sp.csc_matrix
    M_fa: sp.csc_matrix


class ConstraintSystem:
    """Stacked constraints over ``n`` nodes.

    Parameters
    ----------
    batches : sequence of ConstraintBatch
        Constraints from any builders, mixed freely.
    n : int
        Number of nodes.
    labels : sequence, optional
        Node labels (for messages).
    dedupe : bool
        Drop scalar constraints equal (up to scale and sign) to an earlier
        one, so a constraint reached by two routes enters ``R`` once; the
        number dropped is ``n_duplicates``.  The kept constraint's records
        become the union of the records of all its copies (of the copies
        whose records are known), and its ``user_index`` is its own, or,
        if it has none, the largest among the copies.
    n_records : int, optional
        Number of measurement records (``Measurements.n_records``): the
        width of :attr:`constraint_records`.  Default: the largest record id
        in the batches plus one.

    Examples
    --------
    >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    >>> s = ConstraintSystem([b], 3)
    >>> s.R.shape, s.K.toarray().tolist()[0]
    ((3, 9), [1.0, -2.0, 1.0])
    """

    def __init__(self, batches: Sequence[ConstraintBatch], n: int, *, labels: Sequence | None = None,
                 dedupe: bool = True, n_records: int | None = None) -> None:
        self.n = int(n)
        self.labels = list(range(self.n)) if labels is None else list(labels)
        for b in batches:
            if not isinstance(b, ConstraintBatch):
                raise TypeError(f"batches: expected ConstraintBatch objects, got {type(b).__name__}")
            b.validate(self.n, labels=self.labels)
        self.n_duplicates = 0
        batches = ConstraintBatch.concatenate(list(batches))
        if dedupe:
            batches = self._dedupe(batches)
        self.batches = batches
        self._cache: dict = {}
        top = max((int(b.records_idx.max()) + 1 for b in batches if b.has_records and b.records_idx.size),
                  default=0)
        if n_records is not None and int(n_records) < top:
            raise InputError(f"n_records: the batches use record id {top - 1}, so at least {top} records, "
                             f"got {n_records}")
        self.n_records = top if n_records is None else int(n_records)

    # ------------------------------------------------------------ dedupe
    def _dedupe(self, batches: list[ConstraintBatch]) -> list[ConstraintBatch]:
        scalar = [b for b in batches if b.is_scalar]
        keys_by_k: dict = {}
        for bi, b in enumerate(scalar):
            order = np.argsort(b.nodes, axis=1)
            nodes = np.take_along_axis(b.nodes, order, 1)
            w = np.take_along_axis(b.weights, order, 1)
            pivot = w[np.arange(b.m), np.abs(w).argmax(axis=1)]
            wn = np.round(w / pivot[:, None], _DEDUPE_DIGITS) + 0.0
            keys_by_k.setdefault(b.k, []).append((bi, np.concatenate([nodes, wn], axis=1)))
        keep = {bi: np.ones(b.m, bool) for bi, b in enumerate(scalar)}
        merged: dict = {}  # bi -> (records, user_index) of all its rows after the union over copies
        for items in keys_by_k.values():
            allkeys = np.concatenate([k for _, k in items])
            _, first, inv = np.unique(allkeys, axis=0, return_index=True, return_inverse=True)
            mask = np.zeros(len(allkeys), bool)
            mask[first] = True
            if first.size < len(allkeys):
                merged.update(_union_provenance([scalar[bi] for bi, _ in items], [bi for bi, _ in items],
                                                inv.reshape(-1), first.size))
            start = 0
            for bi, k in items:
                keep[bi] &= mask[start : start + len(k)]
                start += len(k)
        out = [b for b in batches if not b.is_scalar]
        for bi, b in enumerate(scalar):
            self.n_duplicates += int((~keep[bi]).sum())
            if bi in merged:
                records, user = merged[bi]
                b = ConstraintBatch(b.nodes, weights=b.weights, source=b.source, owner=b.owner, check=False,
                                    records=records, user_index=user)
            out.append(b if keep[bi].all() else b.select(np.flatnonzero(keep[bi])))
        return [b for b in out if b.m]

    # ------------------------------------------------------------ provenance
    @property
    def batch_offsets(self) -> np.ndarray:
        """``(n_batches + 1,)``: constraint ``c`` of ``batches[b]`` is constraint ``batch_offsets[b] + c``.

        Examples
        --------
        >>> b = ConstraintBatch([[0, 1], [1, 2]], weights=[[1.0, -1], [1, -1]])
        >>> ConstraintSystem([b], 3).batch_offsets.tolist()
        [0, 2]
        """
        return np.cumsum([0] + [b.m for b in self.batches]).astype(np.int64)

    @property
    def row_constraint(self) -> np.ndarray:
        """``(n_rows,)``: the constraint (numbered over ``batches``) of every row of :attr:`R`.

        ``R`` stacks ``C (x) I_3`` (three rows per scalar constraint, scalar
        batches in order) above ``G`` (``r`` rows per block constraint), so
        the row order differs from the constraint order when batches mix.

        Examples
        --------
        >>> blk = ConstraintBatch([[0, 1]], blocks=[[[[1.0, 0, 0]], [[-1.0, 0, 0]]]])
        >>> sc = ConstraintBatch([[1, 2]], weights=[[1.0, -1.0]])
        >>> ConstraintSystem([blk, sc], 3).row_constraint.tolist()  # batch 0 is blk: its row comes last
        [1, 1, 1, 0]
        """
        if "row_constraint" not in self._cache:
            scalar, block = [], []
            for b, off in zip(self.batches, self.batch_offsets[:-1].tolist()):
                (scalar if b.is_scalar else block).append(np.repeat(np.arange(off, off + b.m), b.r))
            parts = scalar + block
            self._cache["row_constraint"] = np.concatenate(parts) if parts else np.empty(0, np.int64)
        return self._cache["row_constraint"]

    def rows_of_constraints(self, idx: ArrayLike) -> np.ndarray:
        """Rows of :attr:`R` of the constraints ``idx`` (increasing).

        Examples
        --------
        >>> blk = ConstraintBatch([[0, 1]], blocks=[[[[1.0, 0, 0]], [[-1.0, 0, 0]]]])
        >>> sc = ConstraintBatch([[1, 2]], weights=[[1.0, -1.0]])
        >>> ConstraintSystem([blk, sc], 3).rows_of_constraints([0]).tolist()
        [3]
        """
        want = np.zeros(self.n_constraints, bool)
        want[np.asarray(idx, dtype=np.int64)] = True
        return np.flatnonzero(want[self.row_constraint])

    @property
    def provenance_known(self) -> np.ndarray:
        """``(n_constraints,)`` bool: whether each constraint's batch carries records."""
        return np.concatenate([np.full(b.m, b.has_records) for b in self.batches] or [np.empty(0, bool)])

    @property
    def constraint_user_index(self) -> np.ndarray:
        """``(n_constraints,)`` int64: position in the problem file's ``constraints`` list, -1 if built."""
        return np.concatenate([b.user_index for b in self.batches] or [np.empty(0, np.int64)])

    @property
    def constraint_records(self) -> sp.csr_matrix:
        """``(n_constraints, n_records)`` boolean CSR: entry ``(c, q)`` when record ``q`` built constraint ``c``.

        Rows of constraints whose provenance is unknown are empty (see
        :attr:`provenance_known`).  ``constraint_records[row_constraint]``
        maps rows of ``R`` to records.

        Examples
        --------
        >>> b = ConstraintBatch([[0, 1], [1, 2]], weights=[[1.0, -1], [1, -1]], records=[[0, 2], [1]])
        >>> ConstraintSystem([b], 3).constraint_records.toarray().astype(int).tolist()
        [[1, 0, 1], [0, 1, 0]]
        """
        if "constraint_records" not in self._cache:
            gptr, gidx, cgroup = self._record_groups()
            ptr, idx = csr_take(gptr, gidx, cgroup)
            m = sp.csr_matrix((np.ones(idx.size, bool), idx, ptr), shape=(self.n_constraints, self.n_records))
            m.has_sorted_indices = True  # batches keep each row's ids increasing
            self._cache["constraint_records"] = m
        return self._cache["constraint_records"]

    def _record_groups(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The batches' shared record lists stacked, and each constraint's list (unknown: an empty one)."""
        if "record_groups" not in self._cache:
            parts, rows, shift = [], [], 0
            for b in self.batches:
                if b.has_records:
                    parts.append((b.records_ptr, b.records_idx))
                    rows.append(b.records_row + shift)
                    shift += b.records_ptr.size - 1
                else:
                    parts.append((np.zeros(b.m + 1, np.int64), np.empty(0, np.int64)))
                    rows.append(np.arange(shift, shift + b.m))
                    shift += b.m
            gptr, gidx = csr_concatenate(parts)
            cgroup = np.concatenate(rows).astype(np.int64) if rows else np.empty(0, np.int64)
            self._cache["record_groups"] = (gptr, gidx, cgroup)
        return self._cache["record_groups"]

    def records_of_constraints(self, idx: ArrayLike) -> np.ndarray:
        """Global record ids (increasing, each once) that built any of the constraints ``idx``.

        For one id list per constraint, read rows of :attr:`constraint_records`.

        Examples
        --------
        >>> b = ConstraintBatch([[0, 1], [1, 2]], weights=[[1.0, -1], [1, -1]], records=[[0, 2], [1, 2]])
        >>> ConstraintSystem([b], 3).records_of_constraints([0, 1]).tolist()
        [0, 1, 2]
        """
        gptr, gidx, cgroup = self._record_groups()
        _, ids = csr_take(gptr, gidx, np.unique(cgroup[np.asarray(idx, dtype=np.int64)]))
        return np.unique(ids)

    def records_of_rows(self, rows: ArrayLike) -> np.ndarray:
        """Global record ids (increasing, each once) behind the rows ``rows`` of :attr:`R`.

        Examples
        --------
        >>> blk = ConstraintBatch([[0, 1]], blocks=[[[[1.0, 0, 0]], [[-1.0, 0, 0]]]], records=[[5]])
        >>> sc = ConstraintBatch([[1, 2]], weights=[[1.0, -1.0]], records=[[3, 4]])
        >>> s = ConstraintSystem([blk, sc], 3)
        >>> s.records_of_rows([0]).tolist(), s.records_of_rows([3]).tolist()
        ([3, 4], [5])
        """
        return self.records_of_constraints(self.row_constraint[np.asarray(rows, dtype=np.int64)])

    # ------------------------------------------------------------ shape
    @property
    def is_scalar(self) -> bool:
        """True when every constraint has scalar weights (``M = K (x) I_3``)."""
        return all(b.is_scalar for b in self.batches)

    @property
    def n_constraints(self) -> int:
        """Number of constraints."""
        return sum(b.m for b in self.batches)

    @property
    def n_rows(self) -> int:
        """Number of rows of ``R``."""
        return sum(b.m * b.r for b in self.batches)

    def __repr__(self) -> str:
        return (f"ConstraintSystem(n={self.n}, constraints={self.n_constraints}, rows={self.n_rows}, "
                f"scalar={self.is_scalar})")

    # ------------------------------------------------------------ assembly
    @property
    def C(self) -> sp.csr_matrix:
        """Scalar part: ``(m_s, n)`` weights of the scalar constraints."""
        if "C" not in self._cache:
            rows, cols, vals, off = [], [], [], 0
            for b in self.batches:
                if b.is_scalar:
                    rows.append(np.repeat(np.arange(off, off + b.m), b.k))
                    cols.append(b.nodes.ravel())
                    vals.append(b.weights.ravel())
                    off += b.m
            self._cache["C"] = _coo(rows, cols, vals, (off, self.n))
        return self._cache["C"]

    @property
    def G(self) -> sp.csr_matrix:
        """Block part: rows of the non-scalar constraints, ``3 n`` columns."""
        if "G" not in self._cache:
            rows, cols, vals, off = [], [], [], 0
            for b in self.batches:
                if b.is_scalar:
                    continue
                m, r = b.m, b.r
                rr = off + np.arange(m)[:, None, None, None] * r + np.arange(r)[None, None, :, None]
                cc = 3 * b.nodes[:, :, None, None] + np.arange(3)[None, None, None, :]
                rows.append(np.broadcast_to(rr, b.blocks.shape).ravel())
                cols.append(np.broadcast_to(cc, b.blocks.shape).ravel())
                vals.append(b.blocks.ravel())
                off += m * r
            self._cache["G"] = _coo(rows, cols, vals, (off, 3 * self.n))
        return self._cache["G"]

    @property
    def R(self) -> sp.csr_matrix:
        """The stacked ``(rows, 3 n)`` constraint matrix ``[C (x) I_3; G]``."""
        if "R" not in self._cache:
            parts = [sp.kron(self.C, sp.identity(3, format="csr"), format="csr")]
            if self.G.shape[0]:
                parts.append(self.G)
            self._cache["R"] = sp.vstack(parts, format="csr")
        return self._cache["R"]

    @property
    def K(self) -> sp.csr_matrix:
        """``C^T C`` (``n x n``); equals the ``M`` of a scalar system up to ``(x) I_3``."""
        if "K" not in self._cache:
            c = self.C
            self._cache["K"] = (c.T @ c).tocsr()
        return self._cache["K"]

    @property
    def M(self) -> sp.csr_matrix:
        """Information matrix ``M = R^T R`` (``3 n x 3 n``)."""
        if "M" not in self._cache:
            m = sp.kron(self.K, sp.identity(3, format="csr"), format="csr")
            if self.G.shape[0]:
                m = (m + (self.G.T @ self.G)).tocsr()
            self._cache["M"] = m
        return self._cache["M"]

    def anchored(self, anchors: AnchorSpec, positions: Positions | None = None) -> AnchoredSystem:
        """This system with its anchors (and their positions): what solvers and checks take.

        Parameters
        ----------
        anchors : array_like
            Boolean mask of length ``n`` or anchor indices.
        positions : array_like, optional
            Anchor positions, ``(n_a, 3)`` in increasing anchor order or
            ``(n, 3)`` (only the anchor rows are read, so free rows may be
            NaN).  Checks of the constraints alone need none.

        Examples
        --------
        >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
        >>> a = ConstraintSystem([b], 3).anchored([2, 0], [[0, 0, 0], [1, 1, 1], [2, 2, 2]])
        >>> a.anchors.tolist(), a.free.tolist(), a.anchor_positions.tolist()
        ([0, 2], [1], [[0.0, 0.0, 0.0], [2.0, 2.0, 2.0]])
        """
        return AnchoredSystem(self, anchors, positions)

    def partition(self, anchors: AnchorSpec) -> Partition:
        """Split by an anchor set (boolean mask or indices).

        Examples
        --------
        >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
        >>> part = ConstraintSystem([b], 3).partition([0, 2])
        >>> part.free.tolist(), part.M_ff.shape
        ([1], (3, 3))
        """
        mask = anchor_mask(anchors, self.n)
        key = ("part", mask.tobytes())
        if key not in self._cache:
            free, anc = np.flatnonzero(~mask), np.flatnonzero(mask)
            k_ff = k_fa = None
            if self.is_scalar:
                kk = self.K.tocsc()
                k_ff = kk[free][:, free].tocsc()
                k_fa = kk[free][:, anc].tocsc()
            fc = _coords(free)
            ac = _coords(anc)
            mm = self.M.tocsr()
            self._cache[key] = Partition(free, anc, k_ff, k_fa, mm[fc][:, fc].tocsc(), mm[fc][:, ac].tocsc())
        return self._cache[key]

    def residuals(self, positions: np.ndarray) -> np.ndarray:
        """``R p`` for positions of shape ``(n, 3)``."""
        p = np.asarray(positions, float)
        if p.shape != (self.n, 3):
            raise InputError(f"positions: expected shape ({self.n}, 3), got {p.shape}")
        return self.R @ p.reshape(-1)

    def constrained_nodes(self) -> np.ndarray:
        """Boolean mask of the nodes that appear with a non-zero weight."""
        touched = np.zeros(self.n, bool)
        c = self.C.tocsc()
        touched |= np.diff(c.indptr) > 0
        if self.G.shape[0]:
            g = self.G.tocsc()
            touched |= (np.diff(g.indptr).reshape(self.n, 3) > 0).any(axis=1)
        return touched


@dataclass(frozen=True, eq=False)
class AnchoredSystem:
    """A :class:`ConstraintSystem` with its anchor set and anchor positions.

    The first argument of every solver, law and check.  Made once (usually
    by :meth:`ConstraintSystem.anchored`), which validates the anchors and
    their positions; the free/anchor :class:`Partition` is computed once and
    cached.

    Parameters
    ----------
    system : ConstraintSystem
    anchors : array_like
        Boolean mask of length ``n`` or anchor indices (any order; stored sorted).
    anchor_positions : array_like, optional
        ``(n_a, 3)`` in increasing anchor order, or ``(n, 3)`` (anchor rows
        read).  None when only the constraints are checked.

    Attributes
    ----------
    anchors : numpy.ndarray
        Sorted anchor indices.
    anchor_positions : numpy.ndarray or None
        Checked ``(n_a, 3)`` positions, finite.

    Examples
    --------
    >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    >>> a = AnchoredSystem(ConstraintSystem([b], 3), [0, 2], [[0, 0, 0], [2, 4, 6]])
    >>> a.n_free, a.partition.K_ff.toarray().tolist()
    (1, [[4.0]])
    """

    system: ConstraintSystem
    anchors: np.ndarray
    anchor_positions: np.ndarray | None = None
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.system, ConstraintSystem):
            raise TypeError(f"system: expected a ConstraintSystem, got {type(self.system).__name__}")
        mask = anchor_mask(self.anchors, self.system.n)
        anchors = np.flatnonzero(mask)
        object.__setattr__(self, "anchors", anchors)
        if self.anchor_positions is not None:
            pa = anchor_block(self.system.n, anchors, self.anchor_positions, self.system.labels)
            pa.setflags(write=False)
            object.__setattr__(self, "anchor_positions", pa)
        self._cache["mask"] = mask

    def __repr__(self) -> str:
        pos = "with" if self.has_positions else "without"
        return f"AnchoredSystem({self.system!r}, anchors={self.anchors.size}, {pos} positions)"

    @property
    def n(self) -> int:
        """Number of nodes."""
        return self.system.n

    @property
    def labels(self) -> list:
        """Node labels."""
        return self.system.labels

    @property
    def mask(self) -> np.ndarray:
        """Boolean anchor mask of length ``n`` (a copy)."""
        return self._cache["mask"].copy()

    @cached_property
    def free(self) -> np.ndarray:
        """Free node indices, increasing."""
        return np.flatnonzero(~self._cache["mask"])

    @property
    def n_free(self) -> int:
        """Number of free nodes."""
        return int(self.free.size)

    @property
    def has_positions(self) -> bool:
        """True when the anchor positions are known."""
        return self.anchor_positions is not None

    @cached_property
    def partition(self) -> Partition:
        """The free/anchor :class:`Partition` (``M_ff``, ``M_fa``, ``K_ff``, ``K_fa``)."""
        return self.system.partition(self._cache["mask"])

    def require_positions(self, what: str = "this method") -> np.ndarray:
        """The ``(n_a, 3)`` anchor positions, or an ``InputError`` saying ``what`` needs them."""
        if self.anchor_positions is None:
            raise InputError(f"{what}: the anchor positions are needed (give them to ConstraintSystem.anchored)")
        return self.anchor_positions

    def full_positions(self, free_positions: ArrayLike | None = None) -> np.ndarray:
        """``(n, 3)`` positions: anchors at their positions, free nodes from ``free_positions`` (or NaN)."""
        out = np.full((self.n, 3), np.nan)
        if self.anchor_positions is not None:
            out[self.anchors] = self.anchor_positions
        if free_positions is not None:
            out[self.free] = np.asarray(free_positions, float).reshape(self.n_free, 3)
        return out

    def with_positions(self, positions: Positions | None) -> AnchoredSystem:
        """The same system and anchors with other anchor positions."""
        return AnchoredSystem(self.system, self.anchors, positions)


def _union_provenance(batches: list, keys: list, inv: np.ndarray, n_groups: int) -> dict:
    """Per batch, the records and ``user_index`` of its rows after merging the copies of each constraint.

    ``inv`` maps every row of the stacked ``batches`` to its group of equal
    constraints; a row gets the union of the known records of its group and
    its own ``user_index`` or else the group's largest.
    """
    sizes = [b.m for b in batches]
    known = [b for b in batches if b.has_records]
    # (copy group x record list) incidence times (record list x record) incidence: the union per group,
    # without expanding the shared lists to one per constraint
    ptr, idx = csr_concatenate([(b.records_ptr, b.records_idx) for b in known])
    shift = np.cumsum([0] + [b.records_ptr.size - 1 for b in known])
    starts = np.cumsum([0] + sizes)
    pair_g, pair_l = [], []
    for bi, b in enumerate(batches):
        if b.has_records:
            pair_g.append(inv[starts[bi] : starts[bi + 1]])
            pair_l.append(b.records_row + shift[known.index(b)])
    n_lists = ptr.size - 1
    width = int(idx.max()) + 1 if idx.size else 0
    g_to_l = sp.csr_matrix((np.ones(sum(a.size for a in pair_g), np.int32),
                            (np.concatenate(pair_g or [np.empty(0, np.int64)]),
                             np.concatenate(pair_l or [np.empty(0, np.int64)]))), shape=(n_groups, n_lists))
    lists = sp.csr_matrix((np.ones(idx.size, np.int32), idx, ptr), shape=(n_lists, width))
    union = (g_to_l @ lists).tocsr()
    union.sort_indices()
    uptr, uidx = union.indptr.astype(np.int64), union.indices.astype(np.int64)
    user = np.concatenate([b.user_index for b in batches])
    group_user = np.full(n_groups, -1, np.int64)
    np.maximum.at(group_user, inv, user)
    out, start = {}, 0
    for key, b, m in zip(keys, batches, sizes):
        g = inv[start : start + m]
        mine = user[start : start + m]
        out[key] = (csr_shared(uptr, uidx, g) if b.has_records else None, np.where(mine >= 0, mine, group_user[g]))
        start += m
    return out


def _coords(nodes: np.ndarray) -> np.ndarray:
    return (3 * nodes[:, None] + np.arange(3)[None, :]).ravel()


def _coo(rows, cols, vals, shape) -> sp.csr_matrix:
    if not rows:
        return sp.csr_matrix(shape)
    m = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=shape)
    m = m.tocsr()
    m.eliminate_zeros()
    return m

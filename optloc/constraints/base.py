"""The one abstraction: matrix-weighted linear constraints ``sum_j W_j p_j = 0``.

A constraint touches ``k`` nodes with ``r x 3`` blocks ``W_j`` that sum to zero
(translation invariance).  Constraints of equal ``k`` and ``r`` are kept in a
:class:`ConstraintBatch` so that assembly and evaluation are vectorized.
Scalar-weight constraints (``W_j = w_j I_3``, every displacement constraint)
store only the weights, which lets the system use ``M = K (x) I_3``.

Provenance.  Each constraint of a batch may carry the global ids of the
measurement records it was built from (see
:meth:`optloc.measurements.Measurements.record_ids`) and, for a constraint
given in a problem file, its position in that file's ``constraints`` list
(``user_index``).  The records are stored as CSR rows that constraints
share: ``records_ptr`` ``(g + 1,)`` and ``records_idx`` (int64) hold ``g``
id lists (each increasing, no repeats) and ``records_row`` ``(m,)`` says
which list is each constraint's, so constraint ``c`` was built from
``records_idx[records_ptr[records_row[c]] : records_ptr[records_row[c] + 1]]``
(:meth:`ConstraintBatch.records_of`).  Shared rows because the constraints
of one null space come from the same records (a Case 1 node's ``d - 3``
constraints, a Case 2.2 set's ``s - 4``): on a mixed network of 5,000
nodes (57,000 displacement constraints) this stores 1.1 million ids (9 MB)
instead of 3.1 million (25 MB) with one list per constraint.  Flat numpy
arrays rather than a ``scipy.sparse`` matrix because a batch does not know
how many records its measurements have (a matrix needs that width),
because ``select`` and ``concatenate`` are then plain numpy gathers, and
because the ids stay exact int64 (no data array).
:meth:`ConstraintBatch.records_csr` gives one list per constraint, and
:class:`~optloc.system.ConstraintSystem` stacks them into a sparse
``(n_constraints, n_records)`` matrix once the width is known.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .._utils.fields import known_fields
from .._utils.fields import numbers as read_numbers
from ..data_types import ArrayLike
from ..exceptions import ConstraintError

__all__ = ["ConstraintBatch", "LinearConstraint", "constraints_from_dicts", "ZERO_SUM_TOL", "csr_rows",
           "csr_take", "csr_concatenate", "csr_shared"]

#: Relative tolerance on ``|sum_j W_j|`` against ``max_j |W_j|``.
ZERO_SUM_TOL = 1e-8


@dataclass(frozen=True)
class LinearConstraint:
    """One constraint ``sum_j W_j p_j = 0``.

    Parameters
    ----------
    nodes : tuple of int
        Node indices ``j``.
    blocks : numpy.ndarray
        ``(k, r, 3)`` blocks ``W_j``.
    source : str
        Which builder made it and how (provenance).
    owner : int
        The node that built it (for distributed solvers); -1 if none.
    records : tuple of int or None
        Global ids of the measurement records it was built from (None: unknown).
    user_index : int
        Position in the problem file's ``constraints`` list; -1 for built ones.
    """

    nodes: tuple
    blocks: np.ndarray
    source: str = "user"
    owner: int = -1
    records: tuple | None = None
    user_index: int = -1

    def residual(self, positions: np.ndarray) -> np.ndarray:
        """``sum_j W_j p_j`` for ``positions`` of shape (n, 3)."""
        return np.einsum("krc,kc->r", self.blocks, np.asarray(positions)[list(self.nodes)])


class ConstraintBatch:
    """``m`` constraints over ``k`` nodes each with ``r``-row blocks.

    Parameters
    ----------
    nodes : array_like of int, shape (m, k)
        Node indices; distinct within a row.
    weights : array_like, shape (m, k), optional
        Scalar weights ``w_j`` (``W_j = w_j I_3``).  Give this or ``blocks``.
    blocks : array_like, shape (m, k, r, 3), optional
        General blocks.
    source : str
        Provenance, e.g. ``"relative_position/nullspace"``.
    owner : array_like of int, shape (m,), optional
        Node that built each constraint (-1: nobody, e.g. user-given).
    records : tuple of numpy arrays, or list of m sequences of int, optional
        Provenance: the global measurement-record ids each constraint was
        built from (module docstring), as ``(ptr, idx)`` CSR arrays with one
        row per constraint (``ptr`` of shape ``(m + 1,)``, each row's ids
        increasing), as ``(ptr, idx, row)`` with rows shared (``row`` of
        shape ``(m,)``), or as a list of one id list per constraint (sorted
        and deduplicated here).  None (default): unknown, e.g. a batch built
        by hand.
    user_index : array_like of int, shape (m,), optional
        Position of each constraint in the problem file's ``constraints``
        list; -1 (default) for constraints built from measurements.

    Attributes
    ----------
    records_ptr, records_idx, records_row : numpy.ndarray or None
        The provenance (int64): shared CSR rows and each constraint's row
        (module docstring); None when unknown.
    user_index : numpy.ndarray
        ``(m,)`` int64.

    Examples
    --------
    >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]], source="demo")
    >>> b.m, b.k, b.r, b.is_scalar
    (1, 3, 3, True)
    >>> p = np.array([[0.0, 0, 0], [1, 1, 1], [2, 2, 2]])
    >>> b.residuals(p).tolist()
    [[0.0, 0.0, 0.0]]
    >>> b2 = ConstraintBatch([[0, 1], [1, 2]], weights=[[1.0, -1], [1, -1]], records=[[7, 3], [3]])
    >>> b2.records_ptr.tolist(), b2.records_idx.tolist(), b2.records_row.tolist(), b2.records_of(0).tolist()
    ([0, 2, 3], [3, 7, 3], [0, 1], [3, 7])
    >>> shared = (np.array([0, 2]), np.array([1, 4]), np.array([0, 0]))  # both built from records 1 and 4
    >>> ConstraintBatch([[0, 1], [1, 2]], weights=[[1.0, -1], [1, -1]], records=shared).records_of(1).tolist()
    [1, 4]
    """

    def __init__(self, nodes: ArrayLike, *, weights: ArrayLike | None = None, blocks: ArrayLike | None = None,
                 source: str = "user", owner: ArrayLike | None = None, check: bool = True,
                 records: tuple | Sequence | None = None, user_index: ArrayLike | None = None) -> None:
        self.nodes = np.asarray(nodes, dtype=np.int64)
        if self.nodes.ndim != 2:
            raise ConstraintError(f"{source}: nodes must have shape (m, k), got {self.nodes.shape}")
        m, k = self.nodes.shape
        if (weights is None) == (blocks is None):
            raise ConstraintError(f"{source}: give exactly one of weights or blocks")
        self.weights = None if weights is None else np.asarray(weights, dtype=float)
        if self.weights is not None:
            if self.weights.size != m * k:
                raise ConstraintError(f"{source}: weights must have shape ({m}, {k}) (one per node of each "
                                      f"constraint), got {self.weights.shape}")
            self.weights = self.weights.reshape(m, k)
        self._blocks = None if blocks is None else np.asarray(blocks, dtype=float)
        if self._blocks is not None and (self._blocks.ndim != 4 or self._blocks.shape[:2] != (m, k)
                                         or self._blocks.shape[3] != 3):
            raise ConstraintError(f"{source}: blocks must have shape ({m}, {k}, r, 3), got {self._blocks.shape}")
        self.source = source
        self.owner = np.full(m, -1, dtype=np.int64) if owner is None else np.asarray(owner, dtype=np.int64)
        self.user_index = (np.full(m, -1, dtype=np.int64) if user_index is None
                           else np.asarray(user_index, dtype=np.int64).reshape(-1))
        if self.user_index.shape != (m,):
            raise ConstraintError(f"{source}: user_index must have shape ({m},), got {self.user_index.shape}")
        self.records_ptr, self.records_idx, self.records_row = _as_csr(records, m, source)
        if check:
            self.validate()

    # ----------------------------------------------------------- shape
    @property
    def m(self) -> int:
        """Number of constraints."""
        return self.nodes.shape[0]

    @property
    def k(self) -> int:
        """Nodes per constraint."""
        return self.nodes.shape[1]

    @property
    def r(self) -> int:
        """Rows per constraint."""
        return 3 if self.weights is not None else self._blocks.shape[2]

    @property
    def is_scalar(self) -> bool:
        """True when every block is a multiple of ``I_3``."""
        return self.weights is not None

    @property
    def blocks(self) -> np.ndarray:
        """``(m, k, r, 3)`` blocks (built from the weights for scalar batches)."""
        if self._blocks is not None:
            return self._blocks
        return self.weights[:, :, None, None] * np.eye(3)[None, None]

    def __len__(self) -> int:
        return self.m

    @property
    def has_records(self) -> bool:
        """True when the provenance (record ids) of the constraints is known."""
        return self.records_ptr is not None

    def records_of(self, c: int) -> np.ndarray:
        """Global record ids constraint ``c`` was built from (empty when unknown).

        Examples
        --------
        >>> b = ConstraintBatch([[0, 1]], weights=[[1.0, -1.0]], records=[[4, 2]])
        >>> b.records_of(0).tolist()
        [2, 4]
        """
        if self.records_ptr is None:
            return np.empty(0, np.int64)
        g = self.records_row[c]
        return self.records_idx[self.records_ptr[g] : self.records_ptr[g + 1]]

    def records_csr(self) -> tuple[np.ndarray, np.ndarray] | None:
        """One id list per constraint, ``(ptr, idx)`` with ``ptr`` of shape ``(m + 1,)`` (None when unknown).

        Examples
        --------
        >>> shared = (np.array([0, 2]), np.array([1, 4]), np.array([0, 0]))
        >>> b = ConstraintBatch([[0, 1], [1, 2]], weights=[[1.0, -1], [1, -1]], records=shared)
        >>> [a.tolist() for a in b.records_csr()]
        [[0, 2, 4], [1, 4, 1, 4]]
        """
        if self.records_ptr is None:
            return None
        return csr_take(self.records_ptr, self.records_idx, self.records_row)

    def __iter__(self):
        blocks = self.blocks
        for c in range(self.m):
            rec = None if self.records_ptr is None else tuple(self.records_of(c).tolist())
            yield LinearConstraint(tuple(self.nodes[c].tolist()), blocks[c], self.source, int(self.owner[c]),
                                   rec, int(self.user_index[c]))

    def __repr__(self) -> str:
        kind = "scalar" if self.is_scalar else f"r={self.r}"
        return f"ConstraintBatch({self.source!r}, m={self.m}, k={self.k}, {kind})"

    # ----------------------------------------------------------- checks
    def validate(self, n: int | None = None, labels: Sequence | Mapping | None = None) -> None:
        """Check finiteness, distinct nodes, zero-sum blocks and node range.

        ``labels`` (node index -> label, a sequence or a mapping) makes the
        messages name the file's node ids instead of internal indices.

        Examples
        --------
        >>> b = ConstraintBatch([[0, 1]], weights=[[1.0, -0.5]], check=False)
        >>> try:
        ...     b.validate(labels=["a", "b"])
        ... except ConstraintError as exc:
        ...     print(str(exc)[:42])
        constraint 0 of 'user' on nodes ['a', 'b']
        """
        self._labels = labels
        vals = self.weights if self.is_scalar else self._blocks
        if self.m == 0:  # nothing to check (reshape(0, -1) is undefined)
            return
        flat = vals.reshape(self.m, -1)
        bad = np.flatnonzero(~np.isfinite(flat).all(axis=1))
        if bad.size:
            raise ConstraintError(f"{self._where(bad[0])}: weights contain NaN or inf")
        srt = np.sort(self.nodes, axis=1)
        bad = np.flatnonzero((srt[:, 1:] == srt[:, :-1]).any(axis=1))
        if bad.size:
            raise ConstraintError(f"{self._where(bad[0])}: a node appears twice")
        if n is not None:
            bad = np.flatnonzero(((self.nodes < 0) | (self.nodes >= n)).any(axis=1))
            if bad.size:
                raise ConstraintError(f"{self._where(bad[0])}: node index out of range 0..{n - 1}")
        total = vals.sum(axis=1).reshape(self.m, -1)
        scale = np.abs(vals).reshape(self.m, -1).max(axis=1)
        bad = np.flatnonzero(scale == 0)
        if bad.size:
            raise ConstraintError(f"{self._where(bad[0])}: all weights are zero")
        bad = np.flatnonzero(np.abs(total).max(axis=1) > ZERO_SUM_TOL * scale)
        if bad.size:
            raise ConstraintError(
                f"{self._where(bad[0])}: weights must sum to zero (translation invariance), "
                f"got a sum of {np.abs(total[bad[0]]).max():.3g}"
            )

        if self.records_ptr is not None:
            self._validate_records()

    def _validate_records(self) -> None:
        ptr, idx, row = self.records_ptr, self.records_idx, self.records_row
        if ptr[0] != 0 or ptr[-1] != idx.size or (np.diff(ptr) < 0).any():
            raise ConstraintError(f"{self.source}: records_ptr must start at 0, not decrease and end at "
                                  f"len(records_idx) = {idx.size}")
        bad = np.flatnonzero((row < 0) | (row >= ptr.size - 1))
        if bad.size:
            raise ConstraintError(f"{self._where(bad[0])}: records_row {int(row[bad[0]])} out of range "
                                  f"0..{ptr.size - 2}")
        who = np.zeros(ptr.size - 1, np.int64)  # a constraint of each row, for messages
        who[row[::-1]] = np.arange(row.size - 1, -1, -1)
        if idx.size and idx.min() < 0:
            raise ConstraintError(f"{self._where(who[_row_of(ptr, np.argmax(idx < 0))])}: negative record id")
        same_row = np.ones(idx.size, bool)
        starts = ptr[1:-1]
        same_row[starts[starts < idx.size]] = False  # a row's first entry may be below the previous row's last
        bad = np.flatnonzero(same_row[1:] & (np.diff(idx) <= 0))
        if bad.size:
            raise ConstraintError(f"{self._where(who[_row_of(ptr, bad[0] + 1)])}: record ids must increase "
                                  f"within a constraint")

    def _where(self, c: int) -> str:
        lab = getattr(self, "_labels", None)
        nodes = self.nodes[c].tolist()
        if lab is not None:
            nodes = [lab[v] if _has(lab, v) else v for v in nodes]
        return f"constraint {int(c)} of {self.source!r} on nodes {nodes}"

    # ----------------------------------------------------------- algebra
    def residuals(self, positions: np.ndarray) -> np.ndarray:
        """``(m, r)`` residuals ``sum_j W_j p_j``."""
        p = np.asarray(positions, dtype=float)[self.nodes]  # (m, k, 3)
        if self.is_scalar:
            return np.einsum("mk,mkc->mc", self.weights, p)
        return np.einsum("mkrc,mkc->mr", self._blocks, p)

    def select(self, rows: ArrayLike) -> ConstraintBatch:
        """Sub-batch of the given constraint rows (indices or a boolean mask), provenance included.

        Examples
        --------
        >>> b = ConstraintBatch([[0, 1], [1, 2]], weights=[[1.0, -1], [2, -2]], records=[[5], [6, 8]])
        >>> s = b.select([1])
        >>> s.weights.tolist(), s.records_of(0).tolist()
        ([[2.0, -2.0]], [6, 8])
        """
        rows = np.asarray(rows)
        if rows.dtype == bool:
            rows = np.flatnonzero(rows)
        rows = rows.astype(np.int64, copy=False).reshape(-1)
        records = None if self.records_ptr is None else csr_shared(self.records_ptr, self.records_idx,
                                                                   self.records_row[rows])
        common = dict(source=self.source, owner=self.owner[rows], check=False, records=records,
                      user_index=self.user_index[rows])
        if self.is_scalar:
            return ConstraintBatch(self.nodes[rows], weights=self.weights[rows], **common)
        return ConstraintBatch(self.nodes[rows], blocks=self._blocks[rows], **common)

    @classmethod
    def concatenate(cls, batches: Sequence[ConstraintBatch]) -> list[ConstraintBatch]:
        """Merge batches of equal shape and kind; returns the merged list.

        Batches with known provenance are not merged with batches without
        (their records stay known); the records and ``user_index`` follow
        their constraints.

        Examples
        --------
        >>> a = ConstraintBatch([[0, 1]], weights=[[1.0, -1]], records=[[0]])
        >>> b = ConstraintBatch([[1, 2]], weights=[[1.0, -1]], records=[[1, 2]])
        >>> (m,) = ConstraintBatch.concatenate([a, b])
        >>> m.m, m.records_ptr.tolist(), m.records_idx.tolist(), m.records_row.tolist()
        (2, [0, 1, 3], [0, 1, 2], [0, 1])
        """
        groups: dict = {}
        for b in batches:
            if b.m:
                groups.setdefault((b.source, b.k, b.r, b.is_scalar, b.has_records), []).append(b)
        out = []
        for (source, _, _, scalar, known), bs in groups.items():
            nodes = np.concatenate([b.nodes for b in bs])
            common = dict(source=source, owner=np.concatenate([b.owner for b in bs]), check=False,
                          user_index=np.concatenate([b.user_index for b in bs]),
                          records=_stack_shared(bs) if known else None)
            if scalar:
                out.append(cls(nodes, weights=np.concatenate([b.weights for b in bs]), **common))
            else:
                out.append(cls(nodes, blocks=np.concatenate([b._blocks for b in bs]), **common))
        return out


def constraints_from_dicts(items: Sequence[Mapping], index: Callable[[object], int], *,
                          where: str = "constraints") -> list[ConstraintBatch]:
    """Batches from file-style ``{"nodes": [...], "weights": [...]}`` entries.

    ``weights`` holds either one scalar per node (``sum_j w_j p_j = 0``) or one
    ``r x 3`` block per node.  ``index`` maps a label to a node index.  Each
    constraint's ``user_index`` is its position in ``items`` and its
    provenance is known and empty (no measurement record built it).

    Examples
    --------
    >>> bs = constraints_from_dicts([{"nodes": [0, 1], "weights": [1, -1]},
    ...                              {"nodes": [1, 2], "weights": [2, -2]}], int)
    >>> bs[0].user_index.tolist(), bs[0].records_ptr.tolist()
    ([0, 1], [0, 0, 0])
    """
    batches = []
    for c, item in enumerate(items):
        at = f"{where}[{c}]"
        known_fields(item, ("nodes", "weights", "owner", "source"), at, required=("nodes", "weights"),
                     error=ConstraintError)
        labels = item["nodes"]
        if not isinstance(labels, (list, tuple)) or len(labels) < 2:
            raise ConstraintError(f"{at}.nodes: expected a list of at least two node ids, got {labels!r:.60}")
        nodes = [_index_of(index, v, f"{at}.nodes[{j}]") for j, v in enumerate(labels)]
        w = _weights(item["weights"], len(nodes), f"{at}.weights")
        owner = item.get("owner")
        own = [_index_of(index, owner, f"{at}.owner")] if owner is not None else None
        src = item.get("source", "user")
        if not isinstance(src, str):
            raise ConstraintError(f"{at}.source: expected a string, got {src!r:.60}")
        prov = dict(source=src, owner=own, records=(_EMPTY_PTR1, _EMPTY_IDX), user_index=[c])
        try:
            if w.ndim == 1:
                b = ConstraintBatch([nodes], weights=[w], check=False, **prov)
            else:
                b = ConstraintBatch([nodes], blocks=[w], check=False, **prov)
            b.validate(labels=dict(zip(nodes, labels)))  # messages name the file's ids
            batches.append(b)
        except ConstraintError as exc:
            raise ConstraintError(f"{at}: {exc}") from None
    return ConstraintBatch.concatenate(batches)


def _index_of(index: Callable[[object], int], label, where: str) -> int:
    """``index(label)`` for a node id that is an integer or a string (never a boolean or a float)."""
    if isinstance(label, (bool, np.bool_)) or not isinstance(label, (numbers.Integral, str)):
        raise ConstraintError(f"{where}: expected a node id (an integer or a string), got {label!r:.60}")
    try:
        return index(label)
    except Exception as exc:  # the index function raises InputError with the label
        raise ConstraintError(f"{where}: {exc}") from None


def _weights(value, k: int, where: str) -> np.ndarray:
    """``k`` scalar weights or ``k`` blocks of shape ``(r, 3)``, scaled to a largest entry in [0.5, 1).

    ``sum_j w_j p_j = 0`` means the same at any scale, so a constraint's scale
    must not change a rank decision (a row 10^5 times the others makes them
    negligible at the relative rank tolerance) nor weigh it against the
    others.  The scale is a power of two, so rescaling is exact and a file
    scaled by a power of two gives bit-identical results.
    """
    nested = isinstance(value, (list, tuple, np.ndarray)) and len(value) and \
        isinstance(value[0], (list, tuple, np.ndarray))
    w = read_numbers(value, where, (k, -1, 3) if nested else (k,), error=ConstraintError)
    top = float(np.abs(w).max(initial=0.0))
    if top == 0.0:
        raise ConstraintError(f"{where}: every weight is zero (the constraint says nothing)")
    return w / 2.0 ** (math.frexp(top)[1])


def _has(labels, v: int) -> bool:
    return v in labels if isinstance(labels, Mapping) else 0 <= v < len(labels)


_EMPTY_PTR1 = np.zeros(2, np.int64)
_EMPTY_IDX = np.empty(0, np.int64)


def _row_of(ptr: np.ndarray, pos: int) -> int:
    """Row of the CSR entry at ``pos``."""
    return int(np.searchsorted(ptr, pos, side="right") - 1)


def _as_csr(records, m: int, source: str) -> tuple:
    """``(ptr, idx, row)`` int64 arrays from the ``records`` argument of :class:`ConstraintBatch`."""
    if records is None:
        return None, None, None
    if isinstance(records, tuple) and len(records) == 3 and isinstance(records[0], np.ndarray):
        ptr = np.asarray(records[0], dtype=np.int64)
        idx = np.asarray(records[1], dtype=np.int64).reshape(-1)
        row = np.asarray(records[2], dtype=np.int64).reshape(-1)
        if row.shape != (m,) or ptr.ndim != 1 or ptr.size < 1 or ptr[0] != 0 or ptr[-1] != idx.size:
            raise ConstraintError(f"{source}: records (ptr, idx, row) need row of shape ({m},) and ptr starting "
                                  f"at 0 and ending at len(idx) = {idx.size}")
        return ptr, idx, row
    if isinstance(records, tuple) and len(records) == 2 and isinstance(records[0], np.ndarray):
        ptr = np.asarray(records[0], dtype=np.int64)
        idx = np.asarray(records[1], dtype=np.int64).reshape(-1)
    else:
        rows = list(records)
        if len(rows) != m:
            raise ConstraintError(f"{source}: records must give one list of record ids per constraint ({m}), "
                                  f"got {len(rows)}")
        ids = [np.unique(np.asarray(r, dtype=np.int64).reshape(-1)) for r in rows]
        ptr = np.concatenate([[0], np.cumsum([a.size for a in ids])]).astype(np.int64)
        idx = np.concatenate(ids).astype(np.int64) if ids else np.empty(0, np.int64)
    if ptr.shape != (m + 1,) or ptr[0] != 0 or ptr[-1] != idx.size:
        raise ConstraintError(f"{source}: records_ptr must have shape ({m + 1},), start at 0 and end at "
                              f"len(records_idx) = {idx.size}")
    return ptr, idx, np.arange(m, dtype=np.int64)


def _stack_shared(batches: Sequence[ConstraintBatch]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The shared-row provenance of ``batches`` one after the other."""
    ptr, idx = csr_concatenate([(b.records_ptr, b.records_idx) for b in batches])
    shift = np.cumsum([0] + [b.records_ptr.size - 1 for b in batches[:-1]])
    row = np.concatenate([b.records_row + s for b, s in zip(batches, shift)]) if batches else np.empty(0, np.int64)
    return ptr, idx, row.astype(np.int64)


def csr_shared(ptr: np.ndarray, idx: np.ndarray, row: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shared-row provenance ``(ptr, idx, row)`` that keeps only the CSR rows ``row`` uses.

    Parameters
    ----------
    ptr, idx : numpy.ndarray
        CSR id lists.
    row : array_like of int
        The list of each constraint.

    Returns
    -------
    tuple
        ``(ptr, idx, row)`` for :class:`ConstraintBatch` (``records=``): the
        used lists, in increasing order of their old index, and ``row``
        renumbered.

    Examples
    --------
    >>> p, i, r = csr_shared(np.array([0, 1, 3, 4]), np.array([5, 6, 7, 8]), [2, 2, 0])
    >>> p.tolist(), i.tolist(), r.tolist()
    ([0, 1, 2], [5, 8], [1, 1, 0])
    """
    used, inv = np.unique(np.asarray(row, dtype=np.int64).reshape(-1), return_inverse=True)
    p, i = csr_take(ptr, idx, used)
    return p, i, inv.reshape(-1).astype(np.int64)


def csr_rows(ids: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """CSR ``(ptr, idx)`` of the distinct non-negative entries of each row of ``ids`` (-1 pads).

    Parameters
    ----------
    ids : array_like of int, shape (m, w)
        Record ids per row, in any order, repeats allowed; negative entries
        are ignored.

    Returns
    -------
    ptr : numpy.ndarray
        ``(m + 1,)`` int64.
    idx : numpy.ndarray
        Each row's distinct ids, increasing.

    Examples
    --------
    >>> ptr, idx = csr_rows(np.array([[3, -1, 1, 3], [-1, -1, -1, -1]]))
    >>> ptr.tolist(), idx.tolist()
    ([0, 2, 2], [1, 3])
    """
    x = np.asarray(ids)
    if x.dtype.kind not in "iu":
        x = x.astype(np.int64)
    x = np.sort(x.reshape(len(x), -1), axis=1)
    keep = x >= 0
    keep[:, 1:] &= x[:, 1:] != x[:, :-1]
    ptr = np.zeros(len(x) + 1, np.int64)
    np.cumsum(keep.sum(axis=1), out=ptr[1:])
    return ptr, x[keep].astype(np.int64)


def csr_take(ptr: np.ndarray, idx: np.ndarray, rows: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """The CSR rows ``rows`` (in that order, repeats allowed) of ``(ptr, idx)``.

    Examples
    --------
    >>> p, i = csr_take(np.array([0, 2, 3]), np.array([5, 7, 9]), [1, 0, 1])
    >>> p.tolist(), i.tolist()
    ([0, 1, 3, 4], [9, 5, 7, 9])
    """
    rows = np.asarray(rows, dtype=np.int64).reshape(-1)
    start = ptr[rows]
    length = ptr[rows + 1] - start
    new_ptr = np.zeros(rows.size + 1, np.int64)
    np.cumsum(length, out=new_ptr[1:])
    pos = np.repeat(start - new_ptr[:-1], length) + np.arange(new_ptr[-1], dtype=np.int64)
    return new_ptr, idx[pos]


def csr_concatenate(parts: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Stack CSR ``(ptr, idx)`` pairs row-wise.

    Examples
    --------
    >>> p, i = csr_concatenate([(np.array([0, 1]), np.array([4])), (np.array([0, 0, 2]), np.array([1, 2]))])
    >>> p.tolist(), i.tolist()
    ([0, 1, 1, 3], [4, 1, 2])
    """
    if not parts:
        return np.zeros(1, np.int64), np.empty(0, np.int64)
    shifts = np.cumsum([0] + [int(p[-1]) for p, _ in parts[:-1]])
    ptr = np.concatenate([[0]] + [p[1:] + s for (p, _), s in zip(parts, shifts)]).astype(np.int64)
    return ptr, np.concatenate([i for _, i in parts]).astype(np.int64)

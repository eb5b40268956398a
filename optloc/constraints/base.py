"""The one abstraction: matrix-weighted linear constraints ``sum_j W_j p_j = 0``.

A constraint touches ``k`` nodes with ``r x 3`` blocks ``W_j`` that sum to zero
(translation invariance).  Constraints of equal ``k`` and ``r`` are kept in a
:class:`ConstraintBatch` so that assembly and evaluation are vectorized.
Scalar-weight constraints (``W_j = w_j I_3``, every displacement constraint)
store only the weights, which lets the system use ``M = K (x) I_3``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ..exceptions import ConstraintError

__all__ = ["ConstraintBatch", "LinearConstraint", "constraints_from_dicts", "ZERO_SUM_TOL"]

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
    """

    nodes: tuple
    blocks: np.ndarray
    source: str = "user"
    owner: int = -1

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

    Examples
    --------
    >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]], source="demo")
    >>> b.m, b.k, b.r, b.is_scalar
    (1, 3, 3, True)
    >>> p = np.array([[0.0, 0, 0], [1, 1, 1], [2, 2, 2]])
    >>> b.residuals(p).tolist()
    [[0.0, 0.0, 0.0]]
    """

    def __init__(self, nodes, *, weights=None, blocks=None, source: str = "user", owner=None, check: bool = True):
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

    def __iter__(self):
        blocks = self.blocks
        for c in range(self.m):
            yield LinearConstraint(tuple(self.nodes[c].tolist()), blocks[c], self.source, int(self.owner[c]))

    def __repr__(self) -> str:
        kind = "scalar" if self.is_scalar else f"r={self.r}"
        return f"ConstraintBatch({self.source!r}, m={self.m}, k={self.k}, {kind})"

    # ----------------------------------------------------------- checks
    def validate(self, n: int | None = None) -> None:
        """Check finiteness, distinct nodes, zero-sum blocks and node range."""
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

    def _where(self, c: int) -> str:
        return f"constraint {int(c)} of {self.source!r} on nodes {self.nodes[c].tolist()}"

    # ----------------------------------------------------------- algebra
    def residuals(self, positions: np.ndarray) -> np.ndarray:
        """``(m, r)`` residuals ``sum_j W_j p_j``."""
        p = np.asarray(positions, dtype=float)[self.nodes]  # (m, k, 3)
        if self.is_scalar:
            return np.einsum("mk,mkc->mc", self.weights, p)
        return np.einsum("mkrc,mkc->mr", self._blocks, p)

    def select(self, rows) -> ConstraintBatch:
        """Sub-batch of the given constraint rows."""
        rows = np.asarray(rows)
        if self.is_scalar:
            return ConstraintBatch(self.nodes[rows], weights=self.weights[rows], source=self.source,
                                   owner=self.owner[rows], check=False)
        return ConstraintBatch(self.nodes[rows], blocks=self._blocks[rows], source=self.source,
                               owner=self.owner[rows], check=False)

    @classmethod
    def concatenate(cls, batches: Sequence[ConstraintBatch]) -> list[ConstraintBatch]:
        """Merge batches of equal shape and kind; returns the merged list."""
        groups: dict = {}
        for b in batches:
            if b.m:
                groups.setdefault((b.source, b.k, b.r, b.is_scalar), []).append(b)
        out = []
        for (source, _, _, scalar), bs in groups.items():
            nodes = np.concatenate([b.nodes for b in bs])
            owner = np.concatenate([b.owner for b in bs])
            if scalar:
                out.append(cls(nodes, weights=np.concatenate([b.weights for b in bs]), source=source,
                               owner=owner, check=False))
            else:
                out.append(cls(nodes, blocks=np.concatenate([b._blocks for b in bs]), source=source,
                               owner=owner, check=False))
        return out


def constraints_from_dicts(items: Sequence[Mapping], index, *, where: str = "constraints") -> list[ConstraintBatch]:
    """Batches from file-style ``{"nodes": [...], "weights": [...]}`` entries.

    ``weights`` holds either one scalar per node (``sum_j w_j p_j = 0``) or one
    ``r x 3`` block per node.  ``index`` maps a label to a node index.
    """
    batches = []
    for c, item in enumerate(items):
        at = f"{where}[{c}]"
        if not isinstance(item, Mapping) or "nodes" not in item or "weights" not in item:
            raise ConstraintError(f"{at}: expected an object with 'nodes' and 'weights'")
        try:
            nodes = [index(v) for v in item["nodes"]]
        except Exception as exc:  # the index function raises InputError with the label
            raise ConstraintError(f"{at}.nodes: {exc}") from None
        try:
            w = np.asarray(item["weights"], dtype=float)
        except (TypeError, ValueError):
            raise ConstraintError(f"{at}.weights: expected numbers or r x 3 blocks") from None
        if w.shape[:1] != (len(nodes),) or w.ndim not in (1, 3) or (w.ndim == 3 and w.shape[2] != 3):
            raise ConstraintError(
                f"{at}.weights: expected {len(nodes)} scalars or {len(nodes)} blocks of shape (r, 3), got {w.shape}"
            )
        owner = item.get("owner")
        own = [index(owner)] if owner is not None else None
        src = str(item.get("source", "user"))
        try:
            if w.ndim == 1:
                batches.append(ConstraintBatch([nodes], weights=[w], source=src, owner=own))
            else:
                batches.append(ConstraintBatch([nodes], blocks=[w], source=src, owner=own))
        except ConstraintError as exc:
            raise ConstraintError(f"{at}: {exc}") from None
    return ConstraintBatch.concatenate(batches)

"""Input checks and vectorized cvxpy constraints for :func:`~optloc.solvers.convex.formulate`.

Every linear option becomes one sparse matrix ``L`` acting on ``vec(P)``, the
column-major (coordinate-major) vector of the ``(n, 3)`` positions: entry
``c * n + i`` is coordinate ``c`` of node ``i``.  ``lin(L)`` (given by the
formulation) turns it into ``L vec(P)`` as an affine expression of the
variable, so no option adds a Python loop over nodes or constraints to the
cvxpy expression tree.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import scipy.sparse as sp

from .._utils.checks import as_float_array
from ..exceptions import InputError
from ..system import ConstraintSystem
from ._cvxpy import cp

__all__ = ["row_constraint_index", "check_weights", "check_soft_anchors", "bounds_constraints",
           "known_constraints", "plane_constraints", "range_constraints", "vec"]


def vec(x: cp.Expression) -> cp.Expression:
    """Column-major ``vec`` of an ``(n, 3)`` expression (index ``c * n + i``)."""
    return cp.vec(x, order="F")


def _selector(n_rows: int, cols: np.ndarray, size: int, vals=None) -> sp.csr_matrix:
    """Sparse ``(n_rows, size)`` matrix with one entry per row at ``cols``."""
    vals = np.ones(len(cols)) if vals is None else vals
    return sp.csr_matrix((vals, (np.arange(n_rows), cols)), shape=(n_rows, size))


def row_constraint_index(system: ConstraintSystem) -> np.ndarray:
    """For every row of ``system.R``, the index of its constraint.

    Constraints are counted over ``system.batches`` in order; ``R`` stacks the
    scalar batches first (three rows per constraint) and the block batches
    after them (``r`` rows per constraint), so the two orders differ.
    """
    first = np.cumsum([0] + [b.m for b in system.batches])[:-1]
    scalar = [np.repeat(first[k] + np.arange(b.m), 3) for k, b in enumerate(system.batches) if b.is_scalar]
    block = [np.repeat(first[k] + np.arange(b.m), b.r) for k, b in enumerate(system.batches) if not b.is_scalar]
    parts = scalar + block
    return np.concatenate(parts) if parts else np.zeros(0, np.int64)


def check_weights(weights, system: ConstraintSystem) -> np.ndarray | None:
    """Per-constraint weights as a float array, or None for unit weights."""
    if weights is None:
        return None
    w = as_float_array(weights, "weights", (-1,))
    if w.shape != (system.n_constraints,):
        raise InputError(f"weights: expected one weight per constraint ({system.n_constraints}), got shape {w.shape}")
    bad = np.flatnonzero(~np.isfinite(w) | (w <= 0))
    if bad.size:
        raise InputError(f"weights: expected finite positive values, got {float(w[bad[0]])!r} for constraint "
                         f"{int(bad[0])} "
                         "(drop a constraint instead of giving it weight 0)")
    return w


def check_soft_anchors(soft, anchors: np.ndarray, labels) -> np.ndarray:
    """Standard deviation per anchor (0 = hard anchor), in increasing anchor order."""
    if soft is None:
        return np.zeros(anchors.size)
    if isinstance(soft, Mapping):
        sig = np.zeros(anchors.size)
        where = {int(a): k for k, a in enumerate(anchors)}
        for node, s in soft.items():
            if node not in where:
                raise InputError(f"soft_anchors: node {node!r} is not an anchor (keys are anchor indices)")
            sig[where[node]] = float(s)
    else:
        sig = np.broadcast_to(as_float_array(soft, "soft_anchors"), anchors.shape).astype(float) \
            if np.ndim(soft) == 0 else as_float_array(soft, "soft_anchors", (anchors.size,))
    bad = np.flatnonzero(~np.isfinite(sig) | (sig < 0))
    if bad.size:
        raise InputError(f"soft_anchors: expected finite standard deviations >= 0, got {float(sig[bad[0]])!r} "
                         f"for anchor {labels[anchors[bad[0]]]!r}")
    return sig


def _broadcast_nodes(value, name: str, n: int) -> np.ndarray:
    arr = as_float_array(value, name)
    try:
        return np.broadcast_to(arr, (n, 3)).astype(float)
    except ValueError:
        raise InputError(f"{name}: expected a scalar, shape (3,) or ({n}, 3), got {arr.shape}") from None


def bounds_constraints(bounds, lin, movable: np.ndarray) -> list:
    """``lower <= P[i] <= upper`` for the movable nodes; ``+-inf`` means no bound."""
    if bounds is None:
        return []
    n = movable.size
    if not (isinstance(bounds, (tuple, list)) and len(bounds) == 2):
        raise InputError(f"bounds: expected a pair (lower, upper), got {bounds!r:.80}")
    lo = _broadcast_nodes(bounds[0], "bounds lower", n)
    hi = _broadcast_nodes(bounds[1], "bounds upper", n)
    for name, arr in (("lower", lo), ("upper", hi)):
        if np.isnan(arr).any():
            raise InputError(f"bounds {name}: NaN at node {int(np.argwhere(np.isnan(arr))[0][0])} "
                             "(use +-inf for no bound)")
    crossed = np.argwhere(lo > hi)
    if crossed.size:
        i, c = crossed[0]
        raise InputError(f"bounds: lower > upper at node {int(i)}, coordinate {'xyz'[c]}")
    out = []
    for arr, sign in ((lo, 1.0), (hi, -1.0)):
        mask = np.isfinite(arr) & movable[:, None]
        i, c = np.nonzero(mask)
        if i.size:
            s = _selector(i.size, c * n + i, 3 * n, np.full(i.size, sign))
            out.append(lin(s) >= sign * arr[i, c])
    return out


def known_constraints(known, lin, movable: np.ndarray) -> list:
    """``P[i, c] == value`` for every finite entry of ``known`` on a movable node."""
    if known is None:
        return []
    n = movable.size
    if isinstance(known, Mapping):
        arr = np.full((n, 3), np.nan)
        for node, row in known.items():
            if not (isinstance(node, (int, np.integer)) and 0 <= node < n):
                raise InputError(f"known: expected node indices 0..{n - 1} as keys, got {node!r}")
            arr[node] = [np.nan if v is None else v for v in row]
    else:
        arr = as_float_array(known, "known", (n, 3))
    if np.isinf(arr).any():
        raise InputError(f"known: infinite value at node {int(np.argwhere(np.isinf(arr))[0][0])} (NaN = unknown)")
    i, c = np.nonzero(np.isfinite(arr) & movable[:, None])
    if not i.size:
        return []
    return [lin(_selector(i.size, c * n + i, 3 * n)) == arr[i, c]]


def plane_constraints(planes, lin, movable: np.ndarray) -> list:
    """``normal . P[i] == offset`` for every movable node of every ``(nodes, normal, offset)``."""
    if not planes:
        return []
    n = movable.size
    rows, cols, vals, rhs = [], [], [], []
    for k, item in enumerate(planes):
        try:
            nodes, normal, offset = item
        except (TypeError, ValueError):
            raise InputError(f"planes[{k}]: expected (nodes, normal, offset), got {item!r:.80}") from None
        nodes = np.atleast_1d(np.asarray(nodes, dtype=np.int64))
        if nodes.size and (nodes.min() < 0 or nodes.max() >= n):
            raise InputError(f"planes[{k}]: node index out of range 0..{n - 1}")
        normal = as_float_array(normal, f"planes[{k}] normal", (3,))
        if not np.isfinite(normal).all() or not np.any(normal) or not np.isfinite(offset):
            raise InputError(f"planes[{k}]: expected a finite non-zero normal and a finite offset")
        nodes = nodes[movable[nodes]]
        r0 = sum(len(r) for r in rhs)
        rows.append(np.repeat(r0 + np.arange(nodes.size), 3))
        cols.append((np.arange(3)[None, :] * n + nodes[:, None]).ravel())
        vals.append(np.tile(normal, nodes.size))
        rhs.append(np.full(nodes.size, float(offset)))
    b = np.concatenate(rhs)
    if not b.size:
        return []
    a = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(b.size, 3 * n))
    return [lin(a) == b]


def range_constraints(range_limits, positions: cp.Expression) -> list:
    """Second-order cones ``||P[i] - P[j]|| <= r`` for rows ``(i, j, r)``."""
    if range_limits is None or len(range_limits) == 0:
        return []
    n = positions.shape[0]
    arr = as_float_array(range_limits, "range_limits", (-1, 3))
    ij = arr[:, :2]
    if not np.isfinite(arr).all() or (ij != np.round(ij)).any() or (ij < 0).any() or (ij >= n).any():
        raise InputError(f"range_limits: expected rows (i, j, r) with node indices 0..{n - 1} and finite r")
    i, j = ij[:, 0].astype(np.int64), ij[:, 1].astype(np.int64)
    bad = np.flatnonzero((i == j) | (arr[:, 2] <= 0))
    if bad.size:
        raise InputError(f"range_limits[{int(bad[0])}]: expected two distinct nodes and r > 0, "
                         f"got {arr[bad[0]].tolist()}")
    k = i.size
    d = sp.csr_matrix((np.r_[np.ones(k), -np.ones(k)], (np.r_[np.arange(k), np.arange(k)], np.r_[i, j])), shape=(k, n))
    return [cp.norm(d @ positions, 2, axis=1) <= arr[:, 2]]

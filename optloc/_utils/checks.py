"""Input checks shared by every public function ("expected ..., got ...")."""

from __future__ import annotations

import numbers

import numpy as np

from ..exceptions import InputError

__all__ = ["as_float_array", "check_finite", "anchor_mask", "anchor_block", "check_rotations", "as_seed_rng",
           "choice", "positive", "matrix_norm1"]


def as_float_array(value, name: str, shape: tuple | None = None) -> np.ndarray:
    """Convert ``value`` to a float array, checking the shape (``-1`` = any)."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: expected an array of numbers, got {value!r:.80}") from exc
    if shape is not None:
        ok = arr.ndim == len(shape) and all(s == -1 or s == a for s, a in zip(shape, arr.shape))
        if not ok:
            want = "(" + ", ".join("*" if s == -1 else str(s) for s in shape) + ")"
            raise InputError(f"{name}: expected shape {want}, got {arr.shape}")
    return arr


def check_finite(arr: np.ndarray, name: str, labels=None, allow_nan_rows: bool = False) -> None:
    """Raise if ``arr`` holds NaN or inf, naming the first offending row."""
    bad = ~np.isfinite(arr)
    if allow_nan_rows and arr.ndim == 2:
        nan_rows = np.isnan(arr).all(axis=1)
        bad = bad & ~nan_rows[:, None]
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        who = labels[row] if labels is not None and arr.ndim >= 1 else row
        raise InputError(f"{name}: non-finite value (NaN or inf) at node {who!r}")


def anchor_mask(anchors, n: int) -> np.ndarray:
    """Boolean mask of length ``n`` from a mask or anchor indices (checked)."""
    a = np.asarray(anchors)
    if a.dtype == bool:
        if a.shape != (n,):
            raise InputError(f"anchors: expected a mask of length {n}, got shape {a.shape}")
        return a.copy()
    if a.size and not np.issubdtype(a.dtype, np.integer):
        if not np.all(np.isfinite(a)) or not np.all(a == np.round(a)):
            raise InputError(f"anchors: expected a boolean mask or integer indices, got {a.dtype} values")
    m = np.zeros(n, bool)
    idx = a.astype(np.int64).ravel()
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise InputError(f"anchors: index out of range 0..{n - 1}")
    m[idx] = True
    return m


def anchor_block(n: int, anchors: np.ndarray, anchor_positions, labels) -> np.ndarray:
    """Checked ``(n_a, 3)`` anchor positions, in the order of ``anchors``.

    ``anchors`` are the sorted indices of the anchors among ``n`` nodes and
    ``labels`` the node labels (for messages); ``anchor_positions`` is
    ``(n_a, 3)`` in anchor order or ``(n, 3)`` (only the anchor rows are read,
    so free rows may hold NaN).
    """
    pa = as_float_array(anchor_positions, "anchor_positions", (-1, 3))
    if pa.shape[0] == n and anchors.size != n:
        pa = pa[anchors]
    if pa.shape[0] != anchors.size:
        raise InputError(f"anchor_positions: expected {anchors.size} rows (one per anchor), got {pa.shape[0]}")
    check_finite(pa, "anchor_positions", [labels[a] for a in anchors])
    return pa


def check_rotations(frames: np.ndarray, labels, atol: float = 1e-6) -> None:
    """Raise unless every ``frames[i]`` is a proper rotation (orthogonal, det +1)."""
    eye = np.eye(3)
    ortho_err = np.abs(np.einsum("nij,nkj->nik", frames, frames) - eye).max(axis=(1, 2))
    det = np.linalg.det(frames)
    bad = np.flatnonzero((ortho_err > atol) | (np.abs(det - 1.0) > atol))
    if bad.size:
        i = int(bad[0])
        raise InputError(
            f"frame of node {labels[i]!r}: expected a rotation matrix (Q^T Q = I, det Q = +1), "
            f"got orthogonality error {ortho_err[i]:.2e} and det {det[i]:.4f}"
        )


def as_seed_rng(seed) -> np.random.Generator:
    """Normalize ``seed`` (None, int or Generator) to a ``numpy.random.Generator``."""
    if isinstance(seed, np.random.Generator):
        return seed
    if seed is None or isinstance(seed, numbers.Integral):
        return np.random.default_rng(seed)
    raise TypeError(f"seed: expected None, an int or a numpy.random.Generator, got {type(seed).__name__}")


def choice(value: str, name: str, allowed) -> str:
    """Check that a ``method=`` style string is one of ``allowed``."""
    if value not in allowed:
        raise InputError(f"{name}: expected one of {sorted(allowed)}, got {value!r}")
    return value


def positive(value, name: str) -> float:
    """``value`` as a float, checked finite and positive."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a positive number, got {value!r:.80}") from None
    if not np.isfinite(v) or v <= 0:
        raise InputError(f"{name}: expected a positive number, got {value!r}")
    return v


def matrix_norm1(a) -> float:
    """``||a||_1`` (largest absolute column sum) of a sparse or dense matrix; 0 for an empty one."""
    if a.shape[0] == 0 or a.shape[1] == 0:
        return 0.0
    return float(abs(a).sum(axis=0).max())

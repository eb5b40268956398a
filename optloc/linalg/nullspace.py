"""The verdict test: is ``R_f`` of full column rank (``M_ff`` nonsingular)?

fang2020-mixed-measurements Theorem 1 and chen2022-angle-tetrahedra
Theorem 1: the free nodes are localizable by the constraints iff ``M_ff =
R_f^T R_f`` is nonsingular; chen2022 Lemma 4: a single free node is
localizable iff ``Null(R_f)`` vanishes on its three coordinates.

Tolerances (relative; values in :mod:`optloc.linalg.tolerances`):

* ``M_ff`` has a null direction when an eigenvalue is ``<= rank_tolerance * ||M_ff||_1``
  (default :data:`~optloc.linalg.tolerances.RANK_RTOL`, the closed form's,
  so both give the same verdict).  Scalar systems test ``K_ff``
  (``M_ff = K_ff (x) I_3``: three null directions of ``R_f`` per null vector).
* A free node is unlocalizable when the orthonormal null basis has norm
  ``> node_tolerance`` on its coordinates (default
  :data:`~optloc.linalg.tolerances.NODE_TOL`); its freedom is the rank of
  that ``3 x k`` block (singular values above ``node_tolerance``).

Method.  Up to ``dense_limit`` unknowns: the SVD of the dense ``R_f``
(:func:`~optloc.linalg.dense.gram_nullspace`; the eigendecomposition of
``M_ff`` when ``R_f`` is too large to hold).  Above, nothing dense of
size n x n: unknowns no constraint ties to an anchor are set aside exactly
(:func:`~optloc.linalg.factor.unanchored`, null spaces per component);
the rest ``A`` goes first to the one-factorization search of
:mod:`optloc.linalg._pivots` (pivot candidates, exact local groups,
a tail probe, refinement through the pins, a Rayleigh-Ritz step).  When that
cannot decide, the fallback: ``A`` is factored (SuperLU, no pivoting) and every unknown whose
pivot is tiny relative to its diagonal is *pinned* (removed) and the rest
refactored, until the factorization of ``A[S, S]`` passes both singularity
indicators.  Then ``Null(A)`` is exactly ``{(-Y c, c) : Sc c = 0}`` with
``Y = A_SS^{-1} A_SP`` and the small Schur complement ``Sc = A_PP - A_PS Y``
(pinning too many unknowns only makes ``Sc`` larger).  The same
factorization solves for the localizable nodes (partial localization).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla

from .._utils.checks import matrix_norm1
from ..system import AnchoredSystem, ConstraintSystem
from ._pivots import pivot_nullspace, refine_and_orthonormalize
from .dense import gram_nullspace, psd_nullspace
from .factor import Factorization, factor_spd, unanchored
from .tolerances import BORDERLINE, DENSE_RF_ENTRIES, DENSE_UNKNOWNS, NODE_TOL, NULL_ACCURACY, PIN_TOL, RANK_RTOL

__all__ = ["NullSpace", "rf_nullspace", "psd_null", "qr_pins"]

#: Refactorizations before giving up (the null space is then flagged incomplete).
MAX_ROUNDS = 8


@dataclass
class NullSpace:
    """Null space of ``R_f``, in pieces of disjoint support, with the factorization behind it.

    Attributes
    ----------
    free : numpy.ndarray
        Free node indices.  Unknown ``u`` of the tested matrix belongs to free
        node ``free[u]`` (``block == 1``) or ``free[u // 3]`` (``block == 3``).
    block : int
        1 when ``K_ff`` was tested (scalar system), 3 for ``M_ff``.
    pieces : list of (numpy.ndarray, numpy.ndarray)
        ``(unknowns, vectors)``: orthonormal null vectors supported on ``unknowns``.
    complete : bool
        False when the search gave up (the null space may be larger).
    lambda_min : float or None
        Smallest eigenvalue of ``A[S, S]`` (the matrix with its null
        directions pinned), an estimate of the smallest non-null eigenvalue.
    norm1 : float
        ``||A||_1``.
    rank_tolerance : float
        The relative eigenvalue tolerance used.
    method : str
        ``"dense"`` or ``"pinned"``.
    stats : dict
        Sizes and timings.
    schur : dict or None
        ``alive, S, P, factorization, Y, Sc`` for the partial solve.
    """

    free: np.ndarray
    block: int
    pieces: list
    complete: bool
    lambda_min: float | None
    norm1: float
    rank_tolerance: float
    method: str
    stats: dict = field(default_factory=dict)
    schur: dict | None = None

    @property
    def borderline(self) -> bool:
        """An eigenvalue within a factor :data:`BORDERLINE` of the threshold, on either side."""
        thr = self.rank_tolerance * self.norm1
        lo = self.stats.get("null_eigenvalue_max", 0.0) > thr / BORDERLINE
        hi = self.lambda_min is not None and 0 < self.lambda_min <= BORDERLINE * thr
        return bool(lo or hi)

    @property
    def nullity(self) -> int:
        """Dimension of ``Null(R_f)``."""
        return sum(v.shape[1] for _, v in self.pieces) * (3 // self.block)

    @property
    def expected_rank(self) -> int:
        """``3 n_f``: full column rank of ``R_f``."""
        return 3 * self.free.size

    @property
    def rank(self) -> int:
        """``rank R_f = 3 n_f - nullity``."""
        return self.expected_rank - self.nullity

    def freedom(self, node_tolerance: float = NODE_TOL) -> np.ndarray:
        """Per free node, the dimension of the null space's projection on its coordinates.

        The rank of the node's ``3 x nullity`` block of the orthonormal basis,
        counting singular values above ``node_tolerance`` (accumulated over pieces).
        """
        nf = self.free.size
        if self.block == 1:  # M = K (x) I_3: a moved node moves in all three coordinates
            w2 = np.zeros(nf)
            for idx, v in self.pieces:
                np.add.at(w2, idx, (v**2).sum(axis=1))
            return np.where(w2 > node_tolerance**2, 3, 0).astype(np.int64)
        gram = np.zeros((nf, 3, 3))
        for idx, v in self.pieces:
            nodes, inv = np.unique(idx // 3, return_inverse=True)
            w = np.zeros((nodes.size, 3, v.shape[1]))
            w[inv, idx % 3] = v
            gram[nodes] += w @ w.transpose(0, 2, 1)
        out = np.zeros(nf, np.int64)
        moved = np.flatnonzero(np.trace(gram, axis1=1, axis2=2) > node_tolerance**2)
        if moved.size:
            out[moved] = (np.linalg.eigvalsh(gram[moved]) > node_tolerance**2).sum(axis=1)
        return out


def rf_nullspace(anchored: AnchoredSystem, *, rank_tolerance: float = RANK_RTOL,
                 dense_limit: int = DENSE_UNKNOWNS, pin_tol: float = PIN_TOL) -> NullSpace:
    """Null space of ``R_f`` (the localizability verdict of Theorem 1).

    Parameters
    ----------
    anchored : AnchoredSystem
        The system and its anchors (positions are not needed).
    rank_tolerance : float
        Relative eigenvalue tolerance (see the module docstring).
    dense_limit : int
        Largest order of the tested matrix handled densely.
    pin_tol : float
        Relative pivot below which an unknown is pinned (sparse path).

    Returns
    -------
    NullSpace

    References
    ----------
    fang2020-mixed-measurements Theorem 1, eq. (42); chen2022-angle-tetrahedra
    Theorem 1 and Lemma 4.

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    >>> ns = rf_nullspace(ConstraintSystem([b], 4).anchored([0, 2]))
    >>> ns.rank, ns.expected_rank, ns.freedom().tolist()
    (3, 6, [0, 3])
    """
    t0 = time.perf_counter()
    system, part, rtol = anchored.system, anchored.partition, float(rank_tolerance)
    scalar = system.is_scalar
    a = (part.K_ff if scalar else part.M_ff).tocsc()
    fa = part.K_fa if scalar else part.M_fa
    n_unk = a.shape[0]
    norm1 = matrix_norm1(a)
    stats: dict = {"unknowns": n_unk}
    if n_unk <= dense_limit:
        rf = _rf_dense(system, part, scalar)
        if rf is not None:  # the SVD of R_f: null vectors accurate to the gap of its singular values
            w, v = gram_nullspace(rf, rtol * norm1)
            complete = True
        else:
            w, v, complete = psd_nullspace(a, rtol)
        stats["null_eigenvalue_max"] = float(w.max()) if w.size else 0.0
        pieces = [(np.arange(n_unk), v)] if v.shape[1] else []
        alive = np.arange(n_unk)
        schur, ok = _schur(a, qr_pins(v), rtol, norm1), True
        method = "dense"
    else:
        dead = unanchored(a, fa)
        pieces = _dead_pieces(a, np.flatnonzero(dead), rtol, norm1)
        alive = np.flatnonzero(~dead)
        schur, ok, rounds = _regularize(a, alive, rtol, norm1, pin_tol)
        stats.update(dead_unknowns=int(dead.sum()), rounds=rounds, pinned=int(schur["P"].size),
                     null_method=schur.get("method", "pinned"))
        pieces += schur["pieces"]
        stats["null_eigenvalue_max"] = schur["null_eigenvalue_max"]
        complete = ok
        method = "pinned"
    f = schur["factorization"]
    stats["time_s"] = time.perf_counter() - t0
    return NullSpace(part.free, 1 if scalar else 3, pieces, bool(complete and ok),
                     None if f is None else f.lambda_min, norm1, rtol, method, stats, schur)




def _rf_dense(system: ConstraintSystem, part, scalar: bool) -> np.ndarray | None:
    """Dense ``R_f`` (``C_f`` of a scalar system), without empty rows; None when too large."""
    if scalar:
        rf = system.C.tocsc()[:, part.free]
    else:
        rf = system.R.tocsc()[:, (3 * part.free[:, None] + np.arange(3)).ravel()]
    rf = rf.tocsr()
    rf = rf[np.diff(rf.indptr) > 0]
    if rf.shape[0] * rf.shape[1] > DENSE_RF_ENTRIES:
        return None
    return rf.toarray()  # rows x unknowns, at most DENSE_RF_ENTRIES (the dense path: <= dense_limit unknowns)


def psd_null(a: sp.spmatrix, *, rank_tolerance: float = RANK_RTOL, dense_limit: int = DENSE_UNKNOWNS,
             pin_tol: float = PIN_TOL) -> tuple[np.ndarray, bool]:
    """Orthonormal null basis of a PSD sparse matrix: ``(vectors, complete)``.

    Dense up to ``dense_limit``, else by pinning and the Schur complement as
    in :func:`rf_nullspace`; eigenvalues ``<= rank_tolerance * ||a||_1`` count
    as zero.  Any sparse positive semidefinite matrix (a Gauss-Newton matrix,
    a Fisher information), not only ``M_ff``.

    Examples
    --------
    >>> v, ok = psd_null(sp.csr_matrix(np.array([[1.0, -1], [-1, 1]])))
    >>> v.shape, ok
    ((2, 1), True)
    """
    a, rtol = a.tocsc(), float(rank_tolerance)
    n = a.shape[0]
    norm1 = matrix_norm1(a)
    if n <= dense_limit or norm1 == 0:
        _, v, ok = psd_nullspace(a, rtol)
        return v, ok
    empty = np.flatnonzero(a.diagonal() <= 0)  # untouched unknowns: exact null vectors
    alive = np.setdiff1d(np.arange(n), empty)
    schur, ok, _ = _regularize(a, alive, rtol, norm1, pin_tol)
    k = sum(q.shape[1] for _, q in schur["pieces"])
    v = np.zeros((n, empty.size + k))
    v[empty, np.arange(empty.size)] = 1.0
    col = empty.size
    for idx, q in schur["pieces"]:
        v[idx, col:col + q.shape[1]] = q
        col += q.shape[1]
    return v, ok


def qr_pins(v: np.ndarray) -> np.ndarray:
    """Rows of ``v`` (one per column) forming a well-conditioned square block."""
    if not v.shape[1]:
        return np.zeros(0, np.int64)
    _, _, piv = la.qr(v.T, pivoting=True, mode="economic")
    return np.sort(piv[: v.shape[1]])


def _dead_pieces(a, dead: np.ndarray, rtol: float, norm1: float) -> list:
    """Null spaces of the components no constraint ties to an anchor."""
    if not dead.size:
        return []
    sub = a[dead][:, dead]
    ncomp, comp = csgraph.connected_components(sub != 0, directed=False)
    order = np.argsort(comp, kind="stable")
    bounds = np.searchsorted(comp[order], np.arange(ncomp + 1))
    pieces = []
    for c in range(ncomp):
        members = order[bounds[c]:bounds[c + 1]]
        blk = sub[members][:, members]
        scale = matrix_norm1(blk)
        if scale == 0:  # unknowns no constraint touches
            pieces.append((dead[members], np.eye(members.size)))
            continue
        _, v, _ = psd_nullspace(blk, rtol * norm1 / scale)  # threshold relative to the whole matrix
        if v.shape[1]:
            pieces.append((dead[members], v))
    return pieces


def _regularize(a, alive, rtol, norm1, pin_tol):
    """Null vectors and pins from shifted factorizations; iterative pinning if that fails.

    :func:`~optloc.localizability._pivots.pivot_nullspace` gives null vectors
    directly.  A null direction whose pivot is not small (its last
    eliminated entry is small) can be missed; removing the pins found so far
    then leaves a matrix that fails a singularity indicator, and the search
    repeats on it (a null vector of a principal submatrix of a PSD matrix,
    extended by zeros, is a null vector of the whole).  After
    :data:`MAX_ROUNDS` rounds :func:`_pin_until_regular` takes over.
    """
    sub = a[alive][:, alive].tocsc()
    if not alive.size:
        return _pin_until_regular(a, alive, rtol, norm1, pin_tol)
    keep = np.arange(alive.size)
    pins, vectors = [], []
    for rounds in range(1, MAX_ROUNDS + 1):  # noqa: B007 - the count is returned
        piv = pivot_nullspace(sub[keep][:, keep], rtol, norm1)
        pins.append(keep[piv["pins"]])
        vectors += [(keep[r], v) for r, v in piv["vectors"]]
        keep = np.setdiff1d(keep, pins[-1])
        f = _factor(sub[keep][:, keep], rtol, norm1) if keep.size else None
        if f is not None and not f.suspect(rtol, norm1):
            break
        if not piv["pins"].size and f is not None and f.lambda_min <= rtol * norm1:
            # no small pivot left, but Lanczos sees a null direction: take its vectors, pinned
            # where a pivoted QR finds a well-conditioned block
            v = _small_eigvecs(f, keep.size, rtol * norm1)
            if not v.shape[1]:
                return _pin_until_regular(a, alive, rtol, norm1, pin_tol)
            rows = qr_pins(v)
            pins.append(keep[rows])
            vectors += [(keep, v[:, c] / np.linalg.norm(v[:, c])) for c in range(v.shape[1])]
            keep = np.setdiff1d(keep, pins[-1])
            f = _factor(sub[keep][:, keep], rtol, norm1) if keep.size else None
            if f is not None and not f.suspect(rtol, norm1):
                break
        elif not piv["pins"].size:
            return _pin_until_regular(a, alive, rtol, norm1, pin_tol)
    else:
        return _pin_until_regular(a, alive, rtol, norm1, pin_tol)
    found = {"pins": np.concatenate(pins), "vectors": vectors, "dropped_pins": np.zeros(0, np.int64)}
    for _ in range(MAX_ROUNDS):
        pieces = (refine_and_orthonormalize(sub, found, f.lu.solve, keep, f.lambda_min, NULL_ACCURACY,
                                            rtol * norm1) if found["vectors"] else [])
        if found.get("ritz_failed"):  # no well-conditioned pins for the null part: decide by pinning
            return _pin_until_regular(a, alive, rtol, norm1, pin_tol)
        if not found["dropped_pins"].size:
            break
        # not null after all: back into the factored part, which must still pass both
        # singularity indicators (else a borderline direction: iterative pinning decides)
        keep = np.union1d(keep, found["dropped_pins"])
        f = _factor(sub[keep][:, keep], rtol, norm1)
        if f.suspect(rtol, norm1):
            return _pin_until_regular(a, alive, rtol, norm1, pin_tol)
        # the refinement and the tail probe held the dropped pins fixed, which can suppress
        # the far tail of a null vector along the direction a dropped pin belonged to: redo
        # them with the remaining pins
        stay = ~np.isin(found["pins"], found["dropped_pins"])
        found = {"pins": found["pins"][stay], "vectors": [v for v, ok in zip(found["vectors"], stay) if ok],
                 "dropped_pins": np.zeros(0, np.int64)}
    else:
        return _pin_until_regular(a, alive, rtol, norm1, pin_tol)
    schur = {"alive": alive, "S": keep, "P": np.sort(found["pins"]), "factorization": f, "Sc": None,
             "pieces": [(alive[idx], q) for idx, q in pieces], "refined": found.get("refined", 0),
             "null_eigenvalue_max": found.get("ritz_max", 0.0), "method": "pivots"}
    return schur, True, rounds


def _pin_until_regular(a, alive, rtol, norm1, pin_tol):
    sub = a[alive][:, alive].tocsc()
    p = np.zeros(0, np.int64)
    ok = False
    for rounds in range(1, MAX_ROUNDS + 1):
        keep = np.setdiff1d(np.arange(alive.size), p)
        f = _factor(sub[keep][:, keep], rtol, norm1) if keep.size else None
        if f is None or not f.suspect(rtol, norm1):
            ok = True
            break
        if rounds == MAX_ROUNDS:
            break
        where = np.argsort(f.lu.perm_c)  # elimination position -> unknown
        tiny = keep[where[f.pivots <= pin_tol]]
        if not tiny.size and f.lambda_min <= rtol * norm1:
            # near-null directions the pivots do not show (spread-out soft modes): find them by
            # Lanczos on the inverse with this factorization and pin where they are largest
            v = _small_eigvecs(f, keep.size, rtol * norm1)
            tiny = np.union1d(tiny, keep[qr_pins(v)])
        if not tiny.size:
            tiny = keep[where[np.argsort(f.pivots)[:8]]]
        p = np.union1d(p, tiny)
    schur = _schur(sub, p, rtol, norm1, f, alive)
    return schur, ok, rounds


def _small_eigvecs(f: Factorization, n: int, thr: float, max_k: int = 256) -> np.ndarray:
    """Eigenvectors with eigenvalue ``<= thr`` of the factored matrix (shift-invert Lanczos, k doubling)."""
    if n <= 8:
        return np.zeros((n, 0))
    op = spla.LinearOperator((n, n), matvec=f.lu.solve, dtype=float)
    k = 8
    while True:
        k = min(k, n - 2)
        mu, v = spla.eigsh(op, k=k, which="LA", tol=1e-4, v0=np.random.default_rng(0).standard_normal(n))
        small = 1.0 / np.maximum(mu, 1e-300) <= thr
        if small.sum() < k or k >= min(max_k, n - 2):
            return v[:, small]
        k *= 2


def _factor(m, rtol, norm1) -> Factorization:
    f = factor_spd(m)
    if f.lu is None:  # an exactly zero pivot: a shift far below the tolerance keeps it visible
        f = factor_spd(m + (1e-3 * rtol * norm1) * sp.identity(m.shape[0], format="csc"))
    return f


#: Entries of unit null vectors below this are dropped (exact null vectors of
#: local defects are zero off their support up to rounding).
SUPPORT_TOL = 1e-14
#: Right-hand sides per block solve (bounds the dense work arrays to |S| x CHUNK).
CHUNK = 128


def _schur(sub, p, rtol, norm1, f=None, index=None):
    """Null space of ``sub`` (PSD) from pins ``p``: ``{(-A_SS^{-1} A_SP c, c) : Sc c = 0}``.

    ``Sc = A_PP - A_PS A_SS^{-1} A_SP`` and ``G = I + Y^T Y`` (``Y = A_SS^{-1}
    A_SP``) are accumulated a block of columns at a time, so only
    ``|S| x CHUNK`` dense arrays are ever formed; the generalized problem
    ``Sc c = lambda G c`` gives the exact Rayleigh quotients of the candidate
    null vectors, which are orthonormal (``c^T G c = 1``).
    """
    n = sub.shape[0]
    index = np.arange(n) if index is None else index
    s = np.setdiff1d(np.arange(n), p)
    if f is None and s.size:
        f = _factor(sub[s][:, s], rtol, norm1)  # shifted if a pivot is exactly zero
    out = {"alive": index, "S": s, "P": p, "factorization": f, "Sc": None, "pieces": [],
           "null_eigenvalue_max": 0.0}
    if not p.size:
        return out
    a_sp = sub[s][:, p].tocsc()
    sc = sub[p][:, p].toarray()  # pins x pins: one per null direction, not n x n
    gram = np.eye(p.size)
    for lo in range(0, p.size, CHUNK):
        ch = slice(lo, min(lo + CHUNK, p.size))
        if not s.size:
            break
        y = f.lu.solve(a_sp[:, ch].toarray())  # |S| x CHUNK block of right-hand sides
        sc[:, ch] -= (a_sp.T @ y)
        gram[:, ch] += a_sp.T @ f.lu.solve(y)  # Y^T y = A_PS A_SS^{-1} y
    sc, gram = (sc + sc.T) / 2, (gram + gram.T) / 2
    w, c = la.eigh(sc, gram)
    c = c[:, w <= rtol * norm1]
    out["null_eigenvalue_max"] = float(w[w <= rtol * norm1].max()) if c.shape[1] else 0.0
    pieces = []
    for lo in range(0, c.shape[1], CHUNK):  # null vectors a block at a time, stored on their support
        ch = slice(lo, min(lo + CHUNK, c.shape[1]))
        v = np.zeros((n, ch.stop - lo))
        v[p] = c[:, ch]
        if s.size:
            v[s] = -f.lu.solve(a_sp @ c[:, ch])
        rows = np.flatnonzero(np.abs(v).max(axis=1) > SUPPORT_TOL)
        pieces.append((index[rows], v[rows]))
    out.update(Sc=sc, pieces=pieces)
    return out

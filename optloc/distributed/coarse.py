"""A spectral coarse space per METIS part: the second level of :func:`~optloc.distributed.cg.solve_cg`.

One-level neighbour-only methods need rounds growing with the graph
diameter squared: the error components that converge slowly are smooth
(nearly satisfy every constraint) and a neighbour-only update moves them one
hop per round.  A coarse space ``Z`` that contains them removes that growth;
the coarse problem ``E = Z^T M_ff Z`` is then solved once per step by one
reduction (gather to the root of a spanning tree, solve there, broadcast).

Which vectors?  The smooth components of a part are those its own
constraints barely see.  Part ``p`` keeps the rows whose free members all
lie in ``p`` (its *Neumann* matrix ``N_p = R_p^T R_p``: cut constraints can
be satisfied by the outside values, so they do not count) and solves the
generalized eigenproblem ``N_p v = lambda D_p v``, ``D_p`` the part's block
of the block-Jacobi diagonal; the vectors with ``lambda < threshold`` form
its block of ``Z``.  This is the GenEO idea (Spillane et al. 2014) with the
block-Jacobi smoother in place of subdomain solves.  It needs no positions:
for relative-position constraints the null space of ``N_p`` holds the affine
maps of the part's true configuration (``1, x, y, z``), which
``tests/test_two_level.py`` checks, and weakly held boundary nodes add the
modes an affine space misses.  On a 900-node relative-position network (to
1e-8) CG with only the affine modes (positions given, a cheat) needed 81-126
steps over part sizes 30-120; the spectral space with the default threshold
27-39.  The price is the coarse dimension: about 0.4-0.5 per free node at
the defaults (``benchmarks/RESULTS.md`` has the trade-off).

The basis is block diagonal over parts (node ``i``'s row is nonzero only in
its own part's columns) and D-orthonormal within a part, so ``E`` is sparse
(coupled parts only) and positive definite when ``M_ff`` is.

References: Spillane, Dolean, Hauret, Nataf, Pechstein, Scheichl (2014),
Numer. Math. 126, "Abstract robust coarse spaces for systems of PDEs via
generalized eigenproblems in the overlaps"; Tang, Nabben, Vuik, Erlangga
(2009), J. Sci. Comput. 39, "Comparison of two-level preconditioners derived
from deflation, domain decomposition and multigrid methods" (A-DEF2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp

from ..exceptions import InputError, NotLocalizableError
from ..linalg.factor import splu_spd
from ..system import AnchoredSystem

__all__ = ["CoarseSpace", "coarse_space", "DEFAULT_PART_SIZE", "DEFAULT_THRESHOLD"]

#: Free nodes per part (the METIS partition has ``ceil(n_f / part_size)`` parts).
DEFAULT_PART_SIZE = 100
#: Generalized eigenvalues of ``(N_p, D_p)`` below this are kept.
DEFAULT_THRESHOLD = 0.1
#: Largest part (unknowns) whose eigenproblem is solved densely.
MAX_PART_UNKNOWNS = 3000


@dataclass(frozen=True)
class CoarseSpace:
    """The coarse basis ``Z``, its operator ``E = Z^T M_ff Z`` factored, and the parts.

    Unknowns are ordered as ``M_ff`` (``K_ff`` for scalar systems): node-major, ``b`` per node.
    """

    basis: sp.csr_matrix      #: ``Z``, ``(n_unknowns, dim)``, block diagonal over parts
    product: sp.csr_matrix    #: ``M_ff Z`` (node ``i``'s row needs only its neighbours' rows of ``Z``)
    labels: np.ndarray        #: part of each free node (free order)
    modes: np.ndarray         #: coarse vectors per part
    threshold: float
    _factor: object

    @property
    def dim(self) -> int:
        """Dimension of the coarse space."""
        return int(self.basis.shape[1])

    @property
    def n_parts(self) -> int:
        """Number of parts."""
        return int(self.modes.size)

    def solve(self, g: np.ndarray) -> np.ndarray:
        """``E^{-1} g`` for a coarse vector ``g`` (what the root of the reduction computes)."""
        if self.dim == 0:
            return np.zeros(0)
        return self._factor.solve(np.asarray(g, float))


def _part_labels(graph: sp.csr_matrix, n_parts: int) -> np.ndarray:
    if n_parts <= 1:
        return np.zeros(graph.shape[0], np.int64)
    import pymetis

    res = pymetis.part_graph(n_parts, adjacency=pymetis.CSRAdjacency(graph.indptr, graph.indices))
    return np.asarray(res[1], np.int64)


def coarse_space(anchored: AnchoredSystem, *, part_size: int = DEFAULT_PART_SIZE,
                 threshold: float = DEFAULT_THRESHOLD, labels: np.ndarray | None = None) -> CoarseSpace:
    """Build the spectral coarse space of ``M_ff`` (``K_ff`` for scalar systems) over METIS parts.

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints and anchors (positions are not read).
    part_size : int
        Target free nodes per part (ignored when ``labels`` is given).
    threshold : float
        Keep the eigenvectors of ``N_p v = lambda D_p v`` with ``lambda < threshold``
        (larger: bigger coarse space, fewer steps).
    labels : ndarray of int, optional
        A part per free node (free order), e.g. the engine's partition.

    Returns
    -------
    CoarseSpace

    Raises
    ------
    NotLocalizableError
        When ``E`` is singular (``M_ff`` is).

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> from optloc.system import ConstraintSystem
    >>> b = ConstraintBatch([[i, i + 1, i + 2] for i in range(8)], weights=[[1., -2, 1]] * 8)
    >>> cs = coarse_space(ConstraintSystem([b], 10).anchored([0, 9]), part_size=4)
    >>> cs.n_parts, cs.dim >= cs.n_parts        # each part keeps at least its affine modes
    (2, True)
    """
    if labels is None and not (isinstance(part_size, (int, np.integer)) and 1 <= part_size <= MAX_PART_UNKNOWNS // 3):
        raise InputError(f"part_size: expected an int in 1..{MAX_PART_UNKNOWNS // 3}, got {part_size!r}")
    if not (np.isfinite(threshold) and threshold > 0):
        raise InputError(f"threshold: expected a positive number, got {threshold!r}")
    part, system = anchored.partition, anchored.system
    free = anchored.free
    nf = free.size
    b = 1 if system.is_scalar else 3
    if b == 1:
        a = part.K_ff.tocsr()
        rows = system.C.tocsc()[:, free].tocsr()
    else:
        a = part.M_ff.tocsr()
        rows = system.R.tocsc()[:, (3 * free[:, None] + np.arange(3)).ravel()].tocsr()
    node_of = np.arange(a.shape[0]) // b
    coo = a.tocoo()
    graph = sp.csr_matrix((np.ones(coo.nnz), (node_of[coo.row], node_of[coo.col])), shape=(nf, nf))
    graph.setdiag(0)
    graph.eliminate_zeros()
    if labels is None:
        labels = _part_labels(graph.tocsr(), -(-nf // int(part_size)))
    labels = np.asarray(labels, np.int64)
    if labels.shape != (nf,) or (nf and labels.min() < 0):
        raise InputError(f"labels: expected {nf} non-negative part labels (free order), got shape {labels.shape}")
    n_parts = int(labels.max()) + 1 if nf else 0

    # rows whose free members all lie in one part (rows touching no free node are dropped)
    rc = rows.tocoo()
    lab = labels[node_of[rc.col]]
    lo = np.full(rows.shape[0], n_parts)
    hi = np.full(rows.shape[0], -1)
    np.minimum.at(lo, rc.row, lab)
    np.maximum.at(hi, rc.row, lab)
    inside = (lo == hi)
    # order the unknowns by part so every part's Neumann block is a contiguous slice
    order = np.argsort(labels, kind="stable")
    unk = (b * order[:, None] + np.arange(b)).ravel()
    internal = rows[np.flatnonzero(inside)][:, unk]
    neumann = (internal.T @ internal).tocsr()
    diag = a[unk][:, unk].tocsr()
    starts = np.searchsorted(labels[order], np.arange(n_parts + 1)) * b
    cols, vals, modes, rr = [], [], np.zeros(n_parts, np.int64), []
    k0 = 0
    for p in range(n_parts):
        s, e = starts[p], starts[p + 1]
        if e - s > MAX_PART_UNKNOWNS:
            raise InputError(f"labels: part {p} has {(e - s) // b} free nodes; a part's eigenproblem is solved "
                             f"densely, so at most {MAX_PART_UNKNOWNS // b} (use smaller parts)")
        n_p = neumann[s:e, s:e].toarray()  # part-sized: at most MAX_PART_UNKNOWNS square
        d_p = _block_diagonal(diag[s:e, s:e].toarray(), b)
        try:
            w, v = la.eigh(n_p, d_p)  # dense: a part has ~part_size nodes
        except la.LinAlgError:
            raise InputError(f"two-level: part {p} has a free node with no constraint (singular diagonal block "
                             "of M_ff)") from None
        keep = w < threshold
        k = int(keep.sum())
        modes[p] = k
        rr.append(np.repeat(np.arange(s, e), k))
        cols.append(np.tile(np.arange(k0, k0 + k), e - s))
        vals.append(v[:, keep].ravel())
        k0 += k
    r = unk[np.concatenate(rr)] if rr else np.zeros(0, np.int64)
    z = sp.csr_matrix((np.concatenate(vals) if vals else np.zeros(0), (r, np.concatenate(cols) if cols else r)),
                      shape=(a.shape[0], k0))
    az = (a @ z).tocsr()
    e_mat = (z.T @ az).tocsc()
    factor = None
    if k0:
        try:
            factor = splu_spd(e_mat)
        except RuntimeError:
            raise NotLocalizableError("two-level: the coarse matrix Z^T M_ff Z is singular, so M_ff is: "
                                      "check=True names the nodes") from None
    return CoarseSpace(z, az, labels, modes, float(threshold), factor)


def _block_diagonal(a: np.ndarray, b: int) -> np.ndarray:
    """Zero all but the ``b x b`` diagonal blocks of ``a`` (the block-Jacobi part)."""
    n = a.shape[0] // b
    mask = np.kron(np.eye(n, dtype=bool), np.ones((b, b), bool))
    return np.where(mask, a, 0.0)

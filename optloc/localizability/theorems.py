"""The papers' rank conditions, which explain the verdict of ``R_f``.

* fang2020 Theorem 2: infinitesimal angle-displacement rigidity
  (``rank R(p) = 3n - 7``, Lemma 2) plus three non-colinear anchors is
  sufficient (not necessary: Fig. 4 with an extra anchor a5).
* chen2022 Theorem 2 / Proposition 1: ``rank R_A = 3n - 6`` with
  ``span K_A`` (26) in the null space.  **Slip**: the theorem claims
  ``L_ff`` nonsingular for any ``n_a >= 2``, but ``span K_A`` contains the
  vertical scaling about a height ``h`` (columns 6 - 4 - h * translation z)
  and the horizontal similarity about a vertical line (columns 4, 5 and the
  xy translations); so anchors all at one height, or all on one vertical
  line, leave ``L_ff`` singular although the rank is ``3n - 6``.  The
  corrected prediction adds "anchors at two heights and two xy positions".
* wu NS-1, NS-2 and ``H`` nonsingular: see :mod:`~optloc.localizability.reachability`.
"""

from __future__ import annotations

import numpy as np

from ..data_types import Positions
from ..linalg.nullspace import psd_null
from ..linalg.tolerances import RANK_RTOL
from ..system import AnchoredSystem, ConstraintSystem
from .report import TestResult
from .rigidity import anchor_triangles, rigidity_matrix

__all__ = ["rigidity_test", "tetrahedral_test", "anchor_span_test", "K_A", "TETRAHEDRAL", "SPAN_TOL"]

TETRAHEDRAL = "tetrahedral"
#: Relative tolerance of geometric rank decisions on anchor positions
#: (affine span, heights, xy positions), relative to the anchors' extent.
SPAN_TOL = 1e-9


def _affine_dim(p: np.ndarray, tol: float = SPAN_TOL) -> int:
    if len(p) < 2:
        return 0
    d = p[1:] - p[0]
    s = np.linalg.svd(d, compute_uv=False)
    return int((s > tol * max(s[0], 1e-300)).sum()) if s.size and s[0] > 0 else 0


def anchor_span_test(anchored: AnchoredSystem) -> TestResult:
    """Affine span of the anchors (scalar displacement rows are affine-invariant).

    A displacement constraint ``sum_j mu_j p_j = 0`` with ``sum_j mu_j = 0``
    holds for ``A p + t`` whatever the matrix ``A``: its trivial motions are
    the 12 affine ones, not only the 7 similarities of fang2020 Lemma 2.  So
    anchors spanning less than 3-D (three anchors, coplanar or colinear
    anchors) leave every free node off their affine span unlocalizable.

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> s = ConstraintSystem([ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2, 1]])], 3)
    >>> anchor_span_test(s.anchored([0, 2], np.eye(3))).figures["affine_dimension"]
    1
    """
    system, mask = anchored.system, anchored.mask
    pa = anchored.require_positions("anchor_span_test")
    dim = _affine_dim(pa)
    return TestResult(
        "anchor_span", dim == 3 if system.is_scalar else None,
        {"anchors": int(mask.sum()), "affine_dimension": dim},
        "fang2020-mixed-measurements Lemma 2 (displacement rows: 12 affine trivial motions)",
        "" if dim == 3 else ("anchors span less than 3-D: free nodes off their affine span cannot be "
                             "located by displacement constraints" if system.is_scalar else
                             "informational for non-scalar constraints"))


def rigidity_test(anchored: AnchoredSystem, positions: np.ndarray, *, triangles: np.ndarray | None = None,
                  edges: np.ndarray | None = None, rank_tolerance: float = RANK_RTOL) -> TestResult:
    """Infinitesimal angle-displacement rigidity ``rank R(p) = 3n - 7`` and Theorem 2.

    Parameters
    ----------
    anchored : AnchoredSystem
        Scalar (displacement) constraints and the anchors.
    positions : array_like, shape (n, 3)
        The configuration ``p`` (all nodes).
    triangles : array_like, optional
        Anchor triangles for the angle rows; by default the mutually adjacent
        anchor triples of ``edges``, or every anchor triple if no edges are given.
    edges : array_like, optional
        Measurement graph.
    rank_tolerance : float
        Relative eigenvalue tolerance of the rank (the verdict's by default).

    References
    ----------
    fang2020-mixed-measurements (9)-(12), Lemma 2, Definition 3, Theorem 2.

    Examples
    --------
    >>> from pathlib import Path
    >>> from optloc import load_problem, build_system
    >>> prob = load_problem(Path(__file__).parents[2] / "problems" / "fang2020_fig4.json")
    >>> net = prob.network
    >>> anchored = build_system(prob).system.anchored(net.anchors)
    >>> rigidity_test(anchored, net.positions).figures["rank"]  # every anchor triple
    14
    """
    name, ref = "angle_displacement_rigidity", "fang2020-mixed-measurements Lemma 2, Theorem 2"
    system = anchored.system
    if not system.is_scalar:
        return TestResult(name, None, {}, ref, "applies to displacement (scalar) constraints only")
    p = np.asarray(positions, float)
    if p.shape != (system.n, 3) or not np.isfinite(p).all():
        return TestResult(name, None, {}, ref, "needs the positions of every node")
    mask = anchored.mask
    if triangles is None:
        triangles = anchor_triangles(edges if edges is not None else [], mask, complete=edges is None)
    r = rigidity_matrix(system, p, triangles)
    v, complete = psd_null((r.T @ r).tocsc(), rank_tolerance=rank_tolerance)
    n = system.n
    nullity = v.shape[1]
    rigid = nullity == 7
    noncol = _affine_dim(p[mask]) >= 2
    figs = {"rank": 3 * n - nullity, "expected_rank": 3 * n - 7, "nullity": nullity, "n": n,
            "anchor_triangles": int(len(np.asarray(triangles).reshape(-1, 3))),
            "non_colinear_anchors": noncol, "complete": complete}
    if rigid and noncol:
        note = "infinitesimally rigid with three non-colinear anchors: Theorem 2 predicts localizable"
    elif rigid:
        note = "infinitesimally rigid, but the anchors are colinear: Theorem 2 does not apply"
    else:
        note = (f"{nullity - 7} non-trivial infinitesimal motion(s): Theorem 2 does not apply "
                "(it is sufficient, not necessary)")
    return TestResult(name, rigid, figs, ref, note)


def K_A(positions: Positions) -> np.ndarray:
    """The ``3n x 6`` matrix (26) of chen2022: translations, xy scaling, z rotation, scaling.

    Examples
    --------
    >>> K_A(np.array([[1.0, 2, 3]])).shape
    (3, 6)
    """
    p = np.asarray(positions, float)
    n = p.shape[0]
    k = np.zeros((n, 3, 6))
    k[:, :, :3] = np.eye(3)
    k[:, 0, 3], k[:, 1, 3] = p[:, 0], p[:, 1]
    k[:, 0, 4], k[:, 1, 4] = -p[:, 1], p[:, 0]
    k[:, :, 5] = p
    return k.reshape(3 * n, 6)


def tetrahedral_test(anchored: AnchoredSystem, *, positions: np.ndarray | None = None,
                     rank_tolerance: float = RANK_RTOL) -> TestResult:
    """chen2022 Theorem 2 / Proposition 1: ``rank R_A = 3n - 6``, ``span K_A`` in ``Null(R_A)``.

    ``R_A`` stacks the constraints whose source starts with ``"tetrahedral"``;
    ``positions`` (a configuration, all nodes) adds the ``K_A`` residual and
    the corrected prediction.

    Examples
    --------
    >>> from pathlib import Path
    >>> from optloc import load_problem, build_system
    >>> prob = load_problem(Path(__file__).parents[2] / "problems" / "chen2022_fig2.json")
    >>> anchored = build_system(prob).system.anchored(prob.network.anchors)
    >>> tetrahedral_test(anchored).passed
    True

    References
    ----------
    chen2022-angle-tetrahedra Lemma 2, eq. (26), Theorem 2, Proposition 1.
    """
    name, ref = "tetrahedral_rank", "chen2022-angle-tetrahedra Lemma 2, Theorem 2, Proposition 1"
    system = anchored.system
    tet = [b for b in system.batches if b.source.startswith(TETRAHEDRAL)]
    if not tet:
        return TestResult(name, None, {}, ref, "no tetrahedral constraints")
    n = system.n
    ra = ConstraintSystem(tet, n, dedupe=False).R
    v, complete = psd_null((ra.T @ ra).tocsc(), rank_tolerance=rank_tolerance)
    nullity = v.shape[1]
    mask = anchored.mask
    figs = {"rank": 3 * n - nullity, "expected_rank": 3 * n - 6, "nullity": nullity,
            "tetrahedra": int(sum(b.m for b in tet)), "anchors": int(mask.sum()), "complete": complete}
    full = nullity == 6
    paper = full and mask.sum() >= 2
    note = ""
    if positions is not None and np.isfinite(np.asarray(positions, float)).all():
        p = np.asarray(positions, float)
        k = K_A(p)
        figs["K_A_residual"] = float(np.linalg.norm(ra @ k) / max(np.linalg.norm(k) * _norm2(ra), 1e-300))
        pa = p[mask]
        ext = max(float(np.ptp(p, axis=0).max()), 1e-300)
        heights = pa.shape[0] >= 2 and float(np.ptp(pa[:, 2])) > SPAN_TOL * ext
        xy = pa.shape[0] >= 2 and float(np.ptp(pa[:, :2], axis=0).max()) > SPAN_TOL * ext
        figs.update(anchors_at_two_heights=bool(heights), anchors_at_two_xy=bool(xy))
        corrected = paper and heights and xy
        figs.update(paper_predicts_localizable=bool(paper), corrected_predicts_localizable=bool(corrected))
        if paper and not corrected:
            note = ("rank is 3n - 6 but the anchors are all at one height or on one vertical line: "
                    "span K_A then moves free nodes with the anchors fixed (Theorem 2 as printed "
                    "overlooks this)")
        elif corrected:
            note = "rank 3n - 6 and anchors at two heights and two xy positions: localizable"
    else:
        figs["paper_predicts_localizable"] = bool(paper)
    if not full:
        note = "rank below 3n - 6: Theorem 2 does not apply (Proposition 1: with two anchors, not localizable)"
    return TestResult(name, full, figs, ref, note)


def _norm2(a) -> float:
    return float(np.sqrt(abs(a.multiply(a)).sum()))  # Frobenius norm of a sparse matrix

"""Per-node verdicts and the full check.

The verdict always follows ``R_f`` (:func:`~optloc.linalg.nullspace.rf_nullspace`);
the other tests explain it.  A free node is localizable iff ``Null(R_f)``
vanishes on its coordinates (chen2022 Lemma 4), so the nodes it does not
move are located exactly (:func:`~optloc.solvers.partial.localize_partial`)
even when others cannot be.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from .._utils.checks import as_float_array
from ..exceptions import IllConditionedWarning, InputError
from ..linalg.nullspace import NullSpace, rf_nullspace
from ..linalg.tolerances import BORDERLINE, DENSE_UNKNOWNS, NODE_TOL, RANK_RTOL
from ..solvers.partial import solve_with_nullspace
from ..system import AnchoredSystem
from . import reachability, theorems
from .report import VERDICT_NO, LocalizabilityReport, TestResult

if TYPE_CHECKING:
    from ..network import Network

__all__ = ["check_localizability", "TESTS", "DEFAULT_TESTS"]

#: Every test name :func:`check_localizability` knows ("rank" always runs).
TESTS = ("rank", "anchor_span", "rigidity", "tetrahedral", "gravity", "assumptions")
DEFAULT_TESTS = ("rank", "anchor_span", "rigidity", "tetrahedral", "gravity", "assumptions")


def check_localizability(
    anchored: AnchoredSystem,
    *,
    positions: np.ndarray | None = None,
    rank_tolerance: float = RANK_RTOL,
    node_tolerance: float = NODE_TOL,
    tests: Sequence[str] = DEFAULT_TESTS,
    network: Network | None = None,
    triangles: np.ndarray | None = None,
    solve: bool = False,
    dense_limit: int = DENSE_UNKNOWNS,
) -> LocalizabilityReport:
    """Can the free nodes be located by these constraints, and if not, which cannot?

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints (any kinds, mixed) and the anchors; the anchor
        positions, when known, serve the anchor-span test and ``solve``.
    positions : array_like, shape (n, 3), optional
        A configuration for the geometric tests (rigidity matrix, ``K_A``,
        anchor span), and the anchor positions when ``anchored`` has none;
        NaN rows allowed for free nodes.  Defaults to ``network.positions``.
    rank_tolerance : float
        Relative eigenvalue tolerance of the rank decisions
        (:data:`~optloc.linalg.tolerances.RANK_RTOL`): ``M_ff`` is singular
        when an eigenvalue is ``<= rank_tolerance * ||M_ff||_1``.
    node_tolerance : float
        A node is unlocalizable when the orthonormal null basis of ``R_f`` has
        norm above this on its coordinates
        (:data:`~optloc.linalg.tolerances.NODE_TOL`).
    tests : sequence of str
        Among :data:`TESTS`; tests that do not apply are reported as n/a.
    network : Network, optional
        Gives the graph (anchor triangles, NS-2, assumptions) and labels.
    triangles : array_like, optional
        Anchor triangles for the rigidity matrix (default: mutually adjacent
        anchors of ``network``, or every anchor triple without a network).
    solve : bool
        Also locate the localizable free nodes (``report.solution``).
    dense_limit : int
        Largest order of ``K_ff`` / ``M_ff`` handled densely.

    Returns
    -------
    LocalizabilityReport

    Raises
    ------
    InputError
        Unknown test name, positions of the wrong shape, anchor positions
        missing when ``solve`` is set.

    References
    ----------
    fang2020-mixed-measurements Theorems 1, 2; chen2022-angle-tetrahedra
    Theorems 1, 2, Lemma 4, Proposition 1; wu-gravity-relative-position Theorem 1.

    Examples
    --------
    >>> from optloc import ConstraintBatch, ConstraintSystem
    >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    >>> rep = check_localizability(ConstraintSystem([b], 4).anchored([0, 2]), tests=["rank"])
    >>> rep.localizable, rep.unlocalizable_nodes, rep.rank, rep.expected_rank
    (False, [3], 3, 6)
    >>> print(rep.verdict)
    not localizable by these constraints
    """
    for t in tests:
        if t not in TESTS:
            raise InputError(f"tests: expected names among {list(TESTS)}, got {t!r}")
    if not isinstance(anchored, AnchoredSystem):
        raise TypeError(f"anchored: expected an AnchoredSystem (ConstraintSystem.anchored(...)), "
                        f"got {type(anchored).__name__}")
    rtol, ntol = _tolerance(rank_tolerance, "rank_tolerance"), _tolerance(node_tolerance, "node_tolerance")
    system, mask, labels = anchored.system, anchored.mask, anchored.labels
    if positions is None and network is not None:
        positions = network.positions
    pos = None if positions is None else as_float_array(positions, "positions", (system.n, 3))
    if anchored.has_positions:  # the anchor positions of the system win over the configuration's
        pos = anchored.full_positions() if pos is None else pos.copy()
        pos[anchored.anchors] = anchored.anchor_positions
    t0 = time.perf_counter()
    ns = rf_nullspace(anchored, rank_tolerance=rtol, dense_limit=dense_limit)
    rank_time = time.perf_counter() - t0
    if ns.borderline:
        warnings.warn(f"rank decision of M_ff is borderline: an eigenvalue lies within a factor "
                      f"{BORDERLINE:g} of the threshold {rtol:g} * ||M_ff||_1 (lambda_min/||M_ff||_1 = "
                      f"{(ns.lambda_min or 0.0) / max(ns.norm1, 1e-300):.2e}); the verdict may change with "
                      f"the tolerance", IllConditionedWarning, stacklevel=2)
    freedom = ns.freedom(ntol)
    bad = np.flatnonzero(freedom > 0)
    lab_bad = [labels[ns.free[b]] for b in bad]
    report = LocalizabilityReport(
        localizable=ns.nullity == 0 and ns.complete, unlocalizable_nodes=lab_bad,
        freedom={labels[ns.free[b]]: int(freedom[b]) for b in bad}, rank=ns.rank,
        expected_rank=ns.expected_rank, nullity=ns.nullity, n_free=int(ns.free.size),
        tolerance={"rank_tolerance": rtol, "node_tolerance": ntol}, complete=ns.complete)
    report.tests["rank"] = _rank_result(ns, lab_bad, rank_time)
    edges = None if network is None else network.edges
    if "anchor_span" in tests and pos is not None and np.isfinite(pos[mask]).all():
        report.tests["anchor_span"] = theorems.anchor_span_test(anchored.with_positions(pos))
    if "rigidity" in tests:
        report.tests["rigidity"] = (theorems.rigidity_test(anchored, pos, triangles=triangles, edges=edges,
                                                           rank_tolerance=rtol) if pos is not None else
                                    TestResult("angle_displacement_rigidity", None, {}, "fang2020 Theorem 2",
                                               "needs the positions of every node"))
    if "tetrahedral" in tests:
        report.tests["tetrahedral"] = theorems.tetrahedral_test(anchored, positions=pos, rank_tolerance=rtol)
    if "gravity" in tests and any(b.source.startswith("gravity") for b in system.batches):
        graph = network.graph if network is not None and network.directed else reachability.gravity_graph(system)
        report.tests["wu_ns1"] = reachability.ns1_test(mask)
        report.tests["wu_ns2"] = reachability.ns2_test(graph, mask, labels)
        report.tests["wu_H"] = reachability.h_test(anchored, rank_tolerance=rtol)
    if "assumptions" in tests and network is not None:
        from .assumptions import all_assumptions

        report.assumptions = all_assumptions(network, system)
    if solve:
        if pos is None or not np.isfinite(pos[mask]).all():
            raise InputError("solve: the anchor positions are needed (positions or network)")
        report.solution = solve_with_nullspace(system, ns, pos[mask], freedom)
    return report


def _rank_result(ns: NullSpace, bad_labels: list, seconds: float) -> TestResult:
    figs = {"rank": ns.rank, "expected_rank": ns.expected_rank, "nullity": ns.nullity,
            "lambda_min": ns.lambda_min, "lambda_min_relative": None if not ns.lambda_min or not ns.norm1
            else ns.lambda_min / ns.norm1, "method": ns.method, "complete": ns.complete, "seconds": seconds}
    note = "" if ns.nullity == 0 else f"{VERDICT_NO}: {len(bad_labels)} free node(s) move with the null space"
    return TestResult("rank_Rf", ns.nullity == 0 and ns.complete, figs,
                      "fang2020 Theorem 1; chen2022 Theorem 1, Lemma 4", note, bad_labels)


def _tolerance(value: float, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a number in (0, 1), got {value!r:.80}") from None
    if not 0 < v < 1:
        raise InputError(f"{name}: expected a value in (0, 1), got {value!r}")
    return v

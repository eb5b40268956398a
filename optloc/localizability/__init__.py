"""Localizability: can the free nodes be located by these constraints, which cannot, and why?

The verdict always follows ``R_f`` (``M_ff`` nonsingular, fang2020 Theorem 1,
chen2022 Theorem 1), node by node (chen2022 Lemma 4); the papers' rank and
graph conditions and their assumptions are reported beside it to explain it.

Every check takes an :class:`~optloc.system.AnchoredSystem` first
(``system.anchored(anchors, positions)``).

Main entry points
-----------------
check_localizability(anchored, *, positions=None, ...)
    The full check, a :class:`LocalizabilityReport`.
placement_verdict(measurements, rebuild, positions, anchors, ...)
    The verdict noise cannot flip: exact rank tests of the same records and
    construction at random placements (what noisy data are judged by).
generic_localizability(network_or_graph, sensors, anchors, *, realizations=5, seed=None)
    Graph-only verdict from random realizations.
distributed_check(anchored, *, ...)
    Each node decides its own localizability by neighbour-only orthogonal iteration.

:func:`optloc.check_problem` runs the check from a problem file, and
:func:`optloc.solvers.localize_partial` locates the localizable free nodes.
"""

from .assumptions import (
    all_assumptions,
    chen2022_problem1,
    degree_conditions,
    fang2020_assumption1,
    fang2020_assumption2,
    fang2020_assumption3,
)
from .generic import GenericReport, generic_localizability
from .neighbour_check import DistributedCheck, distributed_check
from .reachability import gravity_graph, h_test, ns1_test, ns2_test, two_reachable
from .report import VERDICT_NO, VERDICT_YES, LocalizabilityReport, TestResult
from .structural import PlacementVerdict, apply_placement_verdict, is_exact, placement_verdict, random_placement
from .theorems import anchor_span_test, rigidity_test, tetrahedral_test
from .verdicts import DEFAULT_TESTS, TESTS, check_localizability

__all__ = [
    "check_localizability",
    "placement_verdict",
    "PlacementVerdict",
    "apply_placement_verdict",
    "random_placement",
    "is_exact",
    "generic_localizability",
    "GenericReport",
    "distributed_check",
    "DistributedCheck",
    "LocalizabilityReport",
    "TestResult",
    "VERDICT_YES",
    "VERDICT_NO",
    "TESTS",
    "DEFAULT_TESTS",
    "rigidity_test",
    "tetrahedral_test",
    "anchor_span_test",
    "two_reachable",
    "gravity_graph",
    "ns1_test",
    "ns2_test",
    "h_test",
    "fang2020_assumption1",
    "fang2020_assumption2",
    "fang2020_assumption3",
    "chen2022_problem1",
    "degree_conditions",
    "all_assumptions",
]

"""Per-node verdicts, the full check, and partial localization.

The verdict always follows ``R_f`` (:func:`~optloc.localizability.algebraic.rf_nullspace`);
the other tests explain it.  A free node is localizable iff ``Null(R_f)``
vanishes on its coordinates (chen2022 Lemma 4), so the nodes it does not
move are located exactly even when others cannot be.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence

import numpy as np
import scipy.linalg as la

from .._utils.checks import anchor_block, as_float_array
from ..exceptions import IllConditionedWarning, InputError, SolverError
from ..solvers.closed_form import NODE_TOL, RANK_RTOL
from ..solvers.result import OPTIMAL, PARTIAL, Solution
from ..system import ConstraintSystem
from . import reachability, theorems
from .algebraic import BORDERLINE, DENSE_UNKNOWNS, NullSpace, rf_nullspace
from .report import VERDICT_NO, LocalizabilityReport, TestResult

__all__ = ["check_localizability", "localize_partial", "TESTS", "DEFAULT_TESTS"]

#: Every test name :func:`check_localizability` knows ("rank" always runs).
TESTS = ("rank", "anchor_span", "rigidity", "tetrahedral", "gravity", "assumptions")
DEFAULT_TESTS = ("rank", "anchor_span", "rigidity", "tetrahedral", "gravity", "assumptions")


def check_localizability(
    system: ConstraintSystem,
    anchors,
    positions=None,
    *,
    tolerance: float | None = None,
    node_tolerance: float | None = None,
    tests: Sequence[str] = DEFAULT_TESTS,
    network=None,
    triangles=None,
    solve: bool = False,
    dense_limit: int = DENSE_UNKNOWNS,
) -> LocalizabilityReport:
    """Can the free nodes be located by these constraints, and if not, which cannot?

    Parameters
    ----------
    system : ConstraintSystem
        The constraints (any kinds, mixed).
    anchors : array_like
        Boolean mask of length ``n`` or anchor indices.
    positions : array_like, shape (n, 3), optional
        A configuration for the geometric tests (rigidity matrix, ``K_A``,
        anchor span) and the anchor positions for ``solve``; NaN rows allowed
        for free nodes.  Defaults to ``network.positions``.
    tolerance : float, optional
        Relative eigenvalue tolerance of the rank decisions (default
        :data:`~optloc.solvers.closed_form.RANK_RTOL`): ``M_ff`` is singular
        when an eigenvalue is ``<= tolerance * ||M_ff||_1``.
    node_tolerance : float, optional
        A node is unlocalizable when the orthonormal null basis of ``R_f`` has
        norm above this on its coordinates (default
        :data:`~optloc.solvers.closed_form.NODE_TOL`).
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
    >>> from optloc.constraints import ConstraintBatch
    >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    >>> rep = check_localizability(ConstraintSystem([b], 4), [0, 2], tests=["rank"])
    >>> rep.localizable, rep.unlocalizable_nodes, rep.rank, rep.expected_rank
    (False, [3], 3, 6)
    >>> print(rep.verdict)
    not localizable by these constraints
    """
    for t in tests:
        if t not in TESTS:
            raise InputError(f"tests: expected names among {list(TESTS)}, got {t!r}")
    rtol = RANK_RTOL if tolerance is None else float(tolerance)
    ntol = NODE_TOL if node_tolerance is None else float(node_tolerance)
    if not (0 < rtol < 1) or not (0 < ntol < 1):
        raise InputError(f"tolerance, node_tolerance: expected values in (0, 1), got {rtol!r}, {ntol!r}")
    mask = _mask(anchors, system.n)
    labels = system.labels
    if positions is None and network is not None:
        positions = network.positions
    pos = None if positions is None else as_float_array(positions, "positions", (system.n, 3))
    t0 = time.perf_counter()
    ns = rf_nullspace(system, mask, rtol=rtol, dense_limit=dense_limit)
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
        tolerance={"rank_rtol": rtol, "node_tol": ntol}, complete=ns.complete)
    report.tests["rank"] = _rank_result(ns, lab_bad, rank_time)
    edges = None if network is None else network.edges
    if "anchor_span" in tests and pos is not None and np.isfinite(pos[mask]).all():
        report.tests["anchor_span"] = theorems.anchor_span_test(system, mask, pos)
    if "rigidity" in tests:
        report.tests["rigidity"] = (theorems.rigidity_test(system, mask, pos, triangles=triangles, edges=edges,
                                                           rtol=rtol) if pos is not None else
                                    TestResult("angle_displacement_rigidity", None, {}, "fang2020 Theorem 2",
                                               "needs the positions of every node"))
    if "tetrahedral" in tests:
        report.tests["tetrahedral"] = theorems.tetrahedral_test(system, mask, pos, rtol=rtol)
    if "gravity" in tests and any(b.source.startswith("gravity") for b in system.batches):
        graph = network.graph if network is not None and network.directed else reachability.gravity_graph(system)
        report.tests["wu_ns1"] = reachability.ns1_test(mask)
        report.tests["wu_ns2"] = reachability.ns2_test(graph, mask, labels)
        report.tests["wu_H"] = reachability.h_test(system, mask, rtol=rtol)
    if "assumptions" in tests and network is not None:
        from .assumptions import all_assumptions

        report.assumptions = all_assumptions(network, system)
    if solve:
        if pos is None or not np.isfinite(pos[mask]).all():
            raise InputError("solve: the anchor positions are needed (positions or network)")
        report.solution = _solve(system, ns, pos[mask], freedom)
    return report


def localize_partial(system: ConstraintSystem, anchors, anchor_positions, *, tolerance: float | None = None,
                     node_tolerance: float | None = None, nullspace: NullSpace | None = None) -> Solution:
    """Locate every localizable free node; the others are NaN and listed in ``unlocalizable``.

    Unlike ``solve_closed_form(..., partial=True)``, which sets aside only the
    components no constraint ties to an anchor, this also handles numerically
    singular remainders (coplanar anchors, nodes with too few constraints):
    one unknown per null direction is pinned, the rest is solved with the
    factorization of the verdict, and the nodes the null space does not move
    come out exact.

    Parameters
    ----------
    system : ConstraintSystem
    anchors : array_like
        Mask or indices.
    anchor_positions : array_like
        ``(n_a, 3)`` in increasing anchor order, or ``(n, 3)``.
    tolerance, node_tolerance : float, optional
        As in :func:`check_localizability`.
    nullspace : NullSpace, optional
        A result of :func:`~optloc.localizability.algebraic.rf_nullspace` to reuse.

    Returns
    -------
    Solution
        Status ``"partial"`` when some free nodes could not be located.

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    >>> sol = localize_partial(ConstraintSystem([b], 4), [0, 2], [[0, 0, 0], [2, 4, 6]])
    >>> sol.positions[1].tolist(), sol.unlocalizable, sol.status
    ([1.0, 2.0, 3.0], [3], 'partial')
    """
    mask = _mask(anchors, system.n)
    pa = anchor_block(system.n, np.flatnonzero(mask), anchor_positions, system.labels)
    ns = nullspace or rf_nullspace(system, mask, rtol=RANK_RTOL if tolerance is None else tolerance)
    return _solve(system, ns, pa, ns.freedom(NODE_TOL if node_tolerance is None else node_tolerance))


def _solve(system, ns: NullSpace, pa: np.ndarray, freedom: np.ndarray) -> Solution:
    t0 = time.perf_counter()
    part = system.partition(np.flatnonzero(_mask_from(ns, system.n)))
    scalar = ns.block == 1
    b = -(part.K_fa @ pa) if scalar else -(part.M_fa @ pa.reshape(-1))
    sch = ns.schur
    x = np.full(b.shape, np.nan)
    if ns.free.size:
        if sch is None or (sch["S"].size and sch["factorization"] is None):
            raise SolverError("no factorization available for the partial solve")
        alive, s, p, f = sch["alive"], sch["S"], sch["P"], sch["factorization"]
        a = (part.K_ff if scalar else part.M_ff).tocsc()[alive][:, alive]
        bl = b[alive]
        xa = np.zeros_like(bl)
        if p.size and sch["Sc"] is not None:  # Schur complement on the pins, minimum-norm along the null directions
            a_sp = a[s][:, p]
            rhs = bl[p] - a_sp.T @ f.lu.solve(bl[s]) if s.size else bl[p]
            xa[p] = la.pinvh((sch["Sc"] + sch["Sc"].T) / 2, atol=ns.rtol * max(ns.norm1, 1e-300)) @ rhs
        if s.size:
            r = bl[s] - a[s][:, p] @ xa[p]
            xs = f.lu.solve(r)
            xa[s] = xs + f.lu.solve(r - a[s][:, s] @ xs)  # one step of iterative refinement
        x[alive] = xa
        # the minimum-norm solution (orthogonal to the null space): a located node whose null
        # components are below node_tol then moves by at most node_tol times the null coordinates
        # of the truth, however the pins were chosen
        x = np.nan_to_num(x)
        for idx, q in ns.pieces:
            x[idx] -= q @ (q.T @ x[idx])
    positions = np.full((system.n, 3), np.nan)
    positions[part.anchors] = pa
    if ns.free.size:
        positions[ns.free] = x.reshape(ns.free.size, 3)
        positions[ns.free[freedom > 0]] = np.nan
    res = float(np.linalg.norm(system.residuals(np.nan_to_num(positions)))) if system.n_rows else 0.0
    unloc = [system.labels[i] for i in ns.free[freedom > 0]]
    return Solution(positions=positions, free=ns.free, labels=system.labels, method="partial_closed_form",
                    status=PARTIAL if unloc else OPTIMAL, residual_norm=res, solve_time=time.perf_counter() - t0,
                    stop_reason="direct solve, null directions pinned", unlocalizable=unloc,
                    info={"pinned": int(0 if sch is None else sch["P"].size), "lambda_min": ns.lambda_min})


def _mask_from(ns: NullSpace, n: int) -> np.ndarray:
    m = np.ones(n, bool)
    m[ns.free] = False
    return m


def _rank_result(ns: NullSpace, bad_labels: list, seconds: float) -> TestResult:
    figs = {"rank": ns.rank, "expected_rank": ns.expected_rank, "nullity": ns.nullity,
            "lambda_min": ns.lambda_min, "lambda_min_relative": None if not ns.lambda_min or not ns.norm1
            else ns.lambda_min / ns.norm1, "method": ns.method, "complete": ns.complete, "seconds": seconds}
    note = "" if ns.nullity == 0 else f"{VERDICT_NO}: {len(bad_labels)} free node(s) move with the null space"
    return TestResult("rank_Rf", ns.nullity == 0 and ns.complete, figs,
                      "fang2020 Theorem 1; chen2022 Theorem 1, Lemma 4", note, bad_labels)


def _mask(anchors, n: int) -> np.ndarray:
    a = np.asarray(anchors)
    if a.dtype == bool:
        if a.shape != (n,):
            raise InputError(f"anchors: expected a mask of length {n}, got shape {a.shape}")
        return a.copy()
    m = np.zeros(n, bool)
    if a.size and (a.min() < 0 or a.max() >= n):
        raise InputError(f"anchors: index out of range 0..{n - 1}")
    m[a.astype(np.int64)] = True
    return m

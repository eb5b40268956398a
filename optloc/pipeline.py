"""From a problem to a solution: measurements -> constraints -> system -> solve.

How the builders are chosen.  Every builder runs wherever its measurements
exist, and all their constraints enter one :class:`ConstraintSystem`
(``kinds`` restricts the set):

``"displacement"``
    every node with sensor measurements (Cases 1, 2.1, 2.2 of
    fang2020-mixed-measurements); a node whose neighbourhood gives no
    constraint (e.g. three relative-position neighbours, or angle-only nodes
    without a 5-clique) simply contributes none.
``"tetrahedral"``
    one 6-row constraint per tetrahedron of the network (chen2022 Algorithm
    1), from the interior, Z and ray-plane angles.
``"gravity"``
    every node with a ``gravity`` record and relative-position records
    (wu-gravity-relative-position): 2-row x-y and 1-row z constraints, so a
    free node with only two or three in-neighbours is located through them.

Each measurement is used once per kind: a node with gravity and four or more
relative-position neighbours contributes both its (rotation-free)
displacement constraints and its gravity constraints.  With noise these two
share the same measurement errors, so pass ``kinds=("gravity",)`` (or
without ``"gravity"``) to keep one.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._utils.checks import choice
from .constraints.assemble import BUILDER_KINDS, run_builders
from .constraints.displacement import DisplacementResult
from .data_types import Seed
from .exceptions import DegenerateGeometryWarning, IllConditionedWarning, InputError
from .io import Problem, load_problem
from .linalg.nullspace import rf_nullspace
from .linalg.tolerances import NODE_TOL, RANK_RTOL
from .localizability.report import LocalizabilityReport
from .localizability.structural import (
    DRAWS,
    PlacementVerdict,
    apply_placement_verdict,
    is_exact,
    placement_verdict,
)
from .localizability.verdicts import DEFAULT_TESTS, check_localizability
from .measurements import Measurements, simulate
from .network import Network
from .solvers.closed_form import solve_closed_form
from .solvers.result import Solution
from .system import AnchoredSystem, ConstraintSystem

__all__ = ["build_system", "localize", "check_problem", "placement_check", "simulates", "problem_is_exact",
           "Assembly", "Localization", "BUILDER_KINDS"]

#: ``sqrt(||M_ff||_1 / lambda_min)`` above which :func:`check_problem` warns that a localizable noisy
#: system amplifies the errors of its rows (by about that factor, in the worst direction).
AMPLIFICATION_WARN = 1e3



@dataclass(frozen=True, eq=False)
class Assembly:
    """What :func:`build_system` made from a problem.

    Attributes
    ----------
    network : Network
    measurements : Measurements or None
        Given in the problem or simulated from it; None when the problem has
        only explicit constraints.
    displacement : DisplacementResult or None
        The displacement builder's result (constraints per case, skipped nodes).
    system : ConstraintSystem
        Every constraint, from every builder and the problem itself.
    user_constraints : tuple of ConstraintBatch
        The constraints given directly in the problem.
    kinds : tuple of str
        The builders that ran.
    options : dict
        Builder name -> the keyword options it got.
    results : dict
        Builder name -> its result (``batches``, ``skipped``, ``weighted``,
        ``degenerate``), for :meth:`rebuild` and the report.
    """

    network: Network
    measurements: Measurements | None
    displacement: DisplacementResult | None
    system: ConstraintSystem
    user_constraints: tuple = ()
    kinds: tuple = BUILDER_KINDS
    options: dict = field(default_factory=dict)
    results: dict = field(default_factory=dict)

    @property
    def anchored(self) -> AnchoredSystem:
        """The system with the network's anchors and their positions."""
        net = self.network
        return self.system.anchored(net.anchors, net.positions[net.anchors])

    @property
    def exact(self) -> bool:
        """Are the measurements exact (every sigma 0; see :func:`~optloc.localizability.is_exact`)?"""
        return is_exact(self.measurements)

    @property
    def skipped(self) -> dict:
        """Builder name -> the element keys it left out (replayed by :meth:`rebuild`)."""
        return {k: list(getattr(r, "skipped", [])) for k, r in self.results.items()}

    @property
    def degenerate(self) -> list:
        """Element keys built through an exact degenerate branch (they hold only if the degeneracy is exact)."""
        return [key for r in self.results.values() for key in getattr(r, "degenerate", [])]

    def rebuild(self, measurements: Measurements | None) -> ConstraintSystem:
        """The same construction from other values of the same records.

        Same builders, options and skipped elements, and the same user
        constraints; near-degenerate elements of the new values are
        down-weighted, never skipped (``degenerate="weight"``), so only the
        original skips remove elements; used to replay the construction at random placements
        (:func:`~optloc.localizability.placement_verdict`).

        Examples
        --------
        >>> from optloc.generators import random_network
        >>> asm = build_system(Problem(random_network(30, seed=0), noise={"distance": 0.01}))
        >>> again = asm.rebuild(asm.measurements)
        >>> again.n_constraints == asm.system.n_constraints
        True
        """
        skip = self.skipped
        # the skips are replayed as they were; no new degeneracy decision (a random placement has its own
        # near-flat elements): "weight" only scales rows, so the structure stays that of the original build
        opts = {k: dict(self.options.get(k, {}), skip=skip.get(k, []), degenerate="weight") for k in BUILDER_KINDS}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DegenerateGeometryWarning)
            _, batches, _ = _assemble(self.network, measurements, self.user_constraints, self.kinds, opts)
        return ConstraintSystem(batches, self.network.n, labels=self.network.labels,
                                n_records=None if measurements is None else measurements.n_records)


@dataclass(frozen=True, eq=False)
class Localization:
    """What :func:`localize` did: the assembly and the closed-form solution."""

    assembly: Assembly
    solution: Solution

    @property
    def system(self) -> ConstraintSystem:
        """The constraint system that was solved."""
        return self.assembly.system

    @property
    def measurements(self) -> Measurements | None:
        """The measurements the constraints were built from."""
        return self.assembly.measurements

    @property
    def displacement(self) -> DisplacementResult | None:
        """The displacement builder's result."""
        return self.assembly.displacement


def build_system(problem: Problem, *, kinds: Sequence[str] | None = None, displacement: Mapping | None = None,
                 tetrahedral: Mapping | None = None, gravity: Mapping | None = None) -> Assembly:
    """Measurements (given or simulated) and the constraint system of a problem.

    Parameters
    ----------
    problem : Problem
        Network, measurements or noise to simulate them with, explicit constraints.
    kinds : sequence of str, optional
        Builders to run, among :data:`BUILDER_KINDS` (default: all; see the
        module docstring).
    displacement, tetrahedral, gravity : mapping, optional
        Keyword options of :func:`~optloc.constraints.displacement.displacement_constraints`
        (e.g. ``{"mode": "combinations"}``),
        :func:`~optloc.constraints.tetrahedral.tetrahedral_constraints` and
        :func:`~optloc.constraints.gravity.gravity_constraints`.

    Returns
    -------
    Assembly
        Constraints given directly in the problem are added to those built
        from measurements.

    Raises
    ------
    InputError
        An unknown builder kind or options that are not a mapping; the
        builders raise their own errors for bad measurements.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> asm = build_system(Problem(random_network(30, seed=0)), displacement={"mode": "nullspace"})
    >>> asm.system.is_scalar, asm.anchored.n_free
    (True, 30)
    """
    kinds = BUILDER_KINDS if kinds is None else tuple(kinds)
    for k in kinds:
        choice(k, "kinds", BUILDER_KINDS)
    opts = {name: _options(value, name) for name, value in
            (("displacement", displacement), ("tetrahedral", tetrahedral), ("gravity", gravity))}
    net = problem.network
    meas = problem.measurements
    if meas is None and simulates(problem):
        meas = simulate(net, problem.noise, seed=problem.seed)
    user = tuple(problem.constraints)
    results, batches, disp = _assemble(net, meas, user, kinds, opts)
    n_records = meas.n_records if meas is not None else None
    return Assembly(net, meas, disp, ConstraintSystem(batches, net.n, labels=net.labels, n_records=n_records),
                    user_constraints=user, kinds=kinds, options=opts, results=results)


def simulates(problem: Problem) -> bool:
    """Will :func:`build_system` simulate measurements (none given, but sensors, Z or gravity knowledge)?

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> simulates(Problem(random_network(10, seed=0))), simulates(load_problem(
    ...     Path(__file__).parent.parent / "problems" / "fang2020_fig4.json"))
    (True, False)
    """
    net = problem.network
    return problem.measurements is None and (any(s is not None for s in net.sensors) or bool(net.knows_z.any())
                                             or bool(net.knows_gravity.any()))


def problem_is_exact(problem: Problem) -> bool:
    """Are the problem's measurements, given or to be simulated, exact (:func:`~optloc.localizability.is_exact`)?

    Decided without building anything: simulated records carry the file's
    per-kind ``noise`` as their sigma.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> net = random_network(10, seed=0)
    >>> problem_is_exact(Problem(net)), problem_is_exact(Problem(net, noise={"angle": 0.01}))
    (True, False)
    """
    if problem.measurements is not None:
        return is_exact(problem.measurements)
    return not (simulates(problem) and any(float(v) > 0 for v in (problem.noise or {}).values()))


def _assemble(net: Network, meas: Measurements | None, user: tuple, kinds: tuple, opts: dict):
    """Run the builders: (results by builder, every non-empty batch, the displacement result)."""
    results = run_builders(meas, kinds=kinds, options=opts)
    batches = list(user)
    for r in results.values():
        batches += list(r.batches)
    batches = [b for b in batches if b.m]  # an empty batch does not pass ConstraintSystem's validation
    return results, batches, results.get("displacement")


def localize(problem: Problem, *, kinds: Sequence[str] | None = None, displacement: Mapping | None = None,
             tetrahedral: Mapping | None = None, gravity: Mapping | None = None) -> Localization:
    """Build the constraints of ``problem`` and solve them in closed form.

    Parameters
    ----------
    problem : Problem
    kinds, displacement, tetrahedral, gravity
        As in :func:`build_system`.

    Returns
    -------
    Localization

    Raises
    ------
    NotLocalizableError
        When some free nodes cannot be located by these constraints.

    Examples
    --------
    >>> p = load_problem(Path(__file__).parent.parent / "problems" / "fang2020_fig4.json")
    >>> loc = localize(p)
    >>> bool(loc.solution.rmse(p.network.positions) < 1e-9)
    True
    """
    asm = build_system(problem, kinds=kinds, displacement=displacement, tetrahedral=tetrahedral, gravity=gravity)
    return Localization(asm, solve_closed_form(asm.anchored))


def check_problem(problem: Problem | str | Path | Assembly, *, tests: Sequence[str] = DEFAULT_TESTS,
                  solve: bool = False, displacement: Mapping | None = None, rank_tolerance: float = RANK_RTOL,
                  node_tolerance: float = NODE_TOL, draws: int = DRAWS, seed: Seed = 0,
                  determined: bool = True) -> LocalizabilityReport:
    """Build the constraints of a problem (file) and check them (what ``optloc check FILE`` runs).

    Exact measurements (every sigma 0) are judged at the data, so networks
    localizable through exact coplanar or colinear arrangements keep their
    answer.  Noisy measurements are judged by the exact rank test of the same
    records and construction at ``draws`` random placements
    (:func:`~optloc.localizability.placement_verdict`): noise cannot flip
    that verdict.  With noise and known true positions, the nodes localizable
    at the true geometry only (exact degeneracies) are listed apart, with a warning.

    Parameters
    ----------
    problem : Problem, path or Assembly
        A problem, the path of a problem file, or a built assembly.
    tests : sequence of str
        As in :func:`~optloc.localizability.check_localizability`.
    solve : bool
        Also locate the localizable free nodes (``report.solution``; exact data only).
    displacement : mapping, optional
        Options of the displacement builder, e.g. ``{"mode": "combinations"}``.
    rank_tolerance, node_tolerance : float
        Relative tolerances (see :func:`~optloc.localizability.check_localizability`).
    draws : int
        Random placements for noisy data.
    seed : None, int or numpy.random.Generator
        Source of the placements (default 0: reproducible).
    determined : bool
        Also the second verdict, "determined by the measurements to first
        order" (:func:`~optloc.accuracy.identifiability.identifiability`:
        rank of the measurement Jacobian, frames as nuisance), at the data
        for exact measurements with known positions and at the first random
        placement for noisy ones (``report.undetermined_nodes``).

    Returns
    -------
    LocalizabilityReport

    Raises
    ------
    ProblemFileError
        If the file is unreadable or malformed (an :class:`~optloc.exceptions.InputError`).

    Examples
    --------
    >>> p = Path(__file__).parent.parent / "problems" / "fang2020_fig4.json"
    >>> rep = check_problem(p, tests=["rank"])
    >>> rep.localizable, rep.rank, rep.expected_rank, rep.basis
    (True, 9, 9, 'data')
    """
    if isinstance(problem, Assembly):
        asm = problem
    else:
        prob = problem if isinstance(problem, Problem) else load_problem(problem)
        asm = build_system(prob, displacement=displacement)
    net = asm.network
    exact = asm.exact
    with warnings.catch_warnings():
        if not exact:  # the rank at noisy data is only a figure: its borderline warnings would mislead
            warnings.simplefilter("ignore", IllConditionedWarning)
        report = check_localizability(asm.system.anchored(net.anchors), positions=net.positions, tests=tests,
                                      network=net, solve=solve and exact, rank_tolerance=rank_tolerance,
                                      node_tolerance=node_tolerance)
    if exact:
        if determined and asm.measurements is not None and net.has_positions():
            report.undetermined_nodes = _undetermined(asm.measurements, rank_tolerance, node_tolerance)
        return report
    verdict = placement_check(asm, draws=draws, seed=seed, rank_tolerance=rank_tolerance,
                              node_tolerance=node_tolerance)
    exact_only = _exact_only(asm, verdict, rank_tolerance, node_tolerance)
    apply_placement_verdict(report, verdict, exact_only=exact_only)
    if determined and asm.measurements is not None:  # generic rank: one placement suffices
        p, q = verdict.placements[0]
        report.undetermined_nodes = _undetermined(asm.measurements.replay(p, q), rank_tolerance, node_tolerance)
    if exact_only:
        warnings.warn(f"{len(exact_only)} free node(s) are localizable at the true geometry only through its exact "
                      f"coplanar or colinear arrangements, which noisy data do not keep; they are counted "
                      f"unlocalizable", DegenerateGeometryWarning, stacklevel=2)
    lmr = report.tests["rank_at_data"].figures.get("lambda_min_relative") if "rank_at_data" in report.tests else None
    if report.localizable and lmr:
        amp = 1.0 / np.sqrt(lmr)
        report.tests["rank"].figures["noise_amplification"] = float(amp)
        if amp > AMPLIFICATION_WARN:
            warnings.warn(f"localizable but badly conditioned: the smallest eigenvalue of M_ff is {lmr:.2g} of its "
                          f"norm, so errors in the constraint rows can be amplified up to about {amp:.2g}x in "
                          f"the estimates", IllConditionedWarning, stacklevel=2)
    degenerate = asm.degenerate
    if degenerate:
        report.notes.append(f"{len(degenerate)} element(s) were built through exact degenerate (coplanar/colinear) "
                            f"branches; random placements do not reproduce them")
    return report


def placement_check(assembly: Assembly, *, draws: int = DRAWS, seed: Seed = 0, rank_tolerance: float = RANK_RTOL,
                    node_tolerance: float = NODE_TOL) -> PlacementVerdict:
    """The placement verdict of an assembly: its records and construction at random placements.

    Parameters
    ----------
    assembly : Assembly
    draws, seed, rank_tolerance, node_tolerance
        As in :func:`~optloc.localizability.placement_verdict`.

    Returns
    -------
    PlacementVerdict

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> asm = build_system(Problem(random_network(30, seed=0), noise={"distance": 0.05}))
    >>> placement_check(asm).all_localizable
    True
    """
    net = assembly.network
    user = (ConstraintSystem(list(assembly.user_constraints), net.n, labels=net.labels)
            if assembly.user_constraints else None)
    return placement_verdict(assembly.measurements, assembly.rebuild, net.positions, net.anchors, user_rows=user,
                             draws=draws, seed=seed, rank_tolerance=rank_tolerance, node_tolerance=node_tolerance)


def _undetermined(meas: Measurements, rank_tolerance: float, node_tolerance: float) -> list:
    """Free nodes the measurements do not determine to first order."""
    from .accuracy.identifiability import identifiability

    return list(identifiability(meas, rank_tolerance=rank_tolerance, node_tolerance=node_tolerance).undetermined_nodes)


def _exact_only(asm: Assembly, verdict: PlacementVerdict, rank_tolerance: float, node_tolerance: float) -> list:
    """Free nodes unlocalizable at random placements but localizable at the true geometry (known positions)."""
    net, meas = asm.network, asm.measurements
    if meas is None or not verdict.unlocalizable_nodes or not net.has_positions():
        return []
    truth = asm.rebuild(meas.replay(net.positions, net.frames))
    ns = rf_nullspace(truth.anchored(net.anchors, net.positions[net.anchors]), rank_tolerance=rank_tolerance)
    moved = {net.labels[i] for i in ns.free[ns.freedom(node_tolerance) > 0]}
    return [lab for lab in verdict.unlocalizable_nodes if lab not in moved]


def _options(value: Mapping | None, name: str) -> dict:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise InputError(f"{name}: expected a mapping of builder options, got {type(value).__name__}")
    return dict(value)

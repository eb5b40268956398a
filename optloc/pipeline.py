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

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from ._utils.checks import choice
from .constraints.displacement import DisplacementResult, displacement_constraints
from .constraints.gravity import gravity_constraints
from .constraints.tetrahedral import tetrahedral_constraints
from .exceptions import InputError
from .io import Problem, load_problem
from .linalg.tolerances import NODE_TOL, RANK_RTOL
from .localizability.report import LocalizabilityReport
from .localizability.verdicts import DEFAULT_TESTS, check_localizability
from .measurements import Measurements, simulate
from .network import Network
from .solvers.closed_form import solve_closed_form
from .solvers.result import Solution
from .system import AnchoredSystem, ConstraintSystem

__all__ = ["build_system", "localize", "check_problem", "Assembly", "Localization", "BUILDER_KINDS"]

#: The constraint builders :func:`build_system` can run.
BUILDER_KINDS = ("displacement", "tetrahedral", "gravity")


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
    """

    network: Network
    measurements: Measurements | None
    displacement: DisplacementResult | None
    system: ConstraintSystem

    @property
    def anchored(self) -> AnchoredSystem:
        """The system with the network's anchors and their positions."""
        net = self.network
        return self.system.anchored(net.anchors, net.positions[net.anchors])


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
    if meas is None and (any(s is not None for s in net.sensors) or net.knows_z.any() or net.knows_gravity.any()):
        meas = simulate(net, problem.noise, seed=problem.seed)
    have = meas is not None and len(meas)
    disp = displacement_constraints(meas, **opts["displacement"]) if have and "displacement" in kinds else None
    batches = list(problem.constraints) + (disp.batches if disp is not None else [])
    if have and "tetrahedral" in kinds and len(net.tetrahedra):
        batches.append(tetrahedral_constraints(meas, **opts["tetrahedral"]))
    if have and "gravity" in kinds and "gravity" in meas.tables:
        batches += gravity_constraints(meas, **opts["gravity"])
    batches = [b for b in batches if b.m]  # an empty batch does not pass ConstraintSystem's validation
    n_records = meas.n_records if meas is not None else None
    return Assembly(net, meas, disp, ConstraintSystem(batches, net.n, labels=net.labels, n_records=n_records))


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


def check_problem(problem: Problem | str | Path, *, tests: Sequence[str] = DEFAULT_TESTS, solve: bool = False,
                  displacement: Mapping | None = None, rank_tolerance: float = RANK_RTOL,
                  node_tolerance: float = NODE_TOL) -> LocalizabilityReport:
    """Build the constraints of a problem (file) and check them (what ``optloc check FILE`` runs).

    Parameters
    ----------
    problem : Problem or path
        A problem or the path of a problem file.
    tests : sequence of str
        As in :func:`~optloc.localizability.check_localizability`.
    solve : bool
        Also locate the localizable free nodes (``report.solution``).
    displacement : mapping, optional
        Options of the displacement builder, e.g. ``{"mode": "combinations"}``.
    rank_tolerance, node_tolerance : float
        Relative tolerances (see :func:`~optloc.localizability.check_localizability`).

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
    >>> rep.localizable, rep.rank, rep.expected_rank
    (True, 9, 9)
    """
    prob = problem if isinstance(problem, Problem) else load_problem(problem)
    asm = build_system(prob, displacement=displacement)
    net = prob.network
    return check_localizability(asm.system.anchored(net.anchors), positions=net.positions, tests=tests,
                                network=net, solve=solve, rank_tolerance=rank_tolerance,
                                node_tolerance=node_tolerance)


def _options(value: Mapping | None, name: str) -> dict:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise InputError(f"{name}: expected a mapping of builder options, got {type(value).__name__}")
    return dict(value)

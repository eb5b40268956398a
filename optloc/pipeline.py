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

from dataclasses import dataclass

from ._utils.checks import choice
from .constraints.displacement import DisplacementResult, displacement_constraints
from .constraints.gravity import gravity_constraints
from .constraints.tetrahedral import tetrahedral_constraints
from .io import Problem
from .measurements import Measurements, simulate
from .solvers.closed_form import solve_closed_form
from .solvers.result import Solution
from .system import ConstraintSystem

__all__ = ["build_system", "localize", "Localization", "BUILDER_KINDS"]

#: The constraint builders :func:`build_system` can run.
BUILDER_KINDS = ("displacement", "tetrahedral", "gravity")


@dataclass
class Localization:
    """What :func:`localize` did: the measurements, constraints and solution."""

    measurements: Measurements | None
    displacement: DisplacementResult | None
    system: ConstraintSystem
    solution: Solution


def build_system(problem: Problem, *, mode: str = "nullspace", kinds=None, gravity: dict | None = None,
                 **options) -> tuple:
    """Measurements (given or simulated) and the constraint system of a problem.

    Returns ``(measurements, displacement_result, system)``.  Constraints given
    directly in the problem are added to those built from measurements.
    ``kinds`` (default: all of :data:`BUILDER_KINDS`) selects the builders,
    see the module docstring; ``mode`` and ``options`` go to the displacement
    builder, ``gravity`` (a dict of keyword arguments) to
    :func:`~optloc.constraints.gravity.gravity_constraints`.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> _, _, system = build_system(Problem(random_network(30, seed=0)))
    >>> system.is_scalar
    True
    """
    kinds = BUILDER_KINDS if kinds is None else tuple(kinds)
    for k in kinds:
        choice(k, "kinds", BUILDER_KINDS)
    net = problem.network
    meas = problem.measurements
    if meas is None and (any(s is not None for s in net.sensors) or net.knows_z.any() or net.knows_gravity.any()):
        meas = simulate(net, problem.noise, seed=problem.seed)
    have = meas is not None and len(meas)
    disp = displacement_constraints(meas, mode=mode, **options) if have and "displacement" in kinds else None
    batches = list(problem.constraints) + (disp.batches if disp is not None else [])
    if have and "tetrahedral" in kinds and len(net.tetrahedra):
        batches.append(tetrahedral_constraints(meas))
    if have and "gravity" in kinds and "gravity" in meas.tables:
        batches += gravity_constraints(meas, **(gravity or {}))
    batches = [b for b in batches if b.m]  # an empty batch does not pass ConstraintSystem's validation
    return meas, disp, ConstraintSystem(batches, net.n, labels=net.labels)


def localize(problem: Problem, *, mode: str = "nullspace", kinds=None, gravity: dict | None = None,
             **options) -> Localization:
    """Build the constraints of ``problem`` and solve them in closed form.

    Raises
    ------
    NotLocalizableError
        When some free nodes cannot be located by these constraints.
    """
    meas, disp, system = build_system(problem, mode=mode, kinds=kinds, gravity=gravity, **options)
    net = problem.network
    sol = solve_closed_form(system, net.anchors, net.positions[net.anchors])
    return Localization(meas, disp, system, sol)

"""From a problem to a solution: measurements -> constraints -> system -> solve."""

from __future__ import annotations

from dataclasses import dataclass

from .constraints.displacement import DisplacementResult, displacement_constraints
from .io import Problem
from .measurements import Measurements, simulate
from .solvers.closed_form import solve_closed_form
from .solvers.result import Solution
from .system import ConstraintSystem

__all__ = ["build_system", "localize", "Localization"]


@dataclass
class Localization:
    """What :func:`localize` did: the measurements, constraints and solution."""

    measurements: Measurements | None
    displacement: DisplacementResult | None
    system: ConstraintSystem
    solution: Solution


def build_system(problem: Problem, *, mode: str = "nullspace", **options) -> tuple:
    """Measurements (given or simulated) and the constraint system of a problem.

    Returns ``(measurements, displacement_result, system)``.  Constraints given
    directly in the problem are added to those built from measurements.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> _, _, system = build_system(Problem(random_network(30, seed=0)))
    >>> system.is_scalar
    True
    """
    net = problem.network
    meas = problem.measurements
    if meas is None and any(s is not None for s in net.sensors):
        meas = simulate(net, problem.noise, seed=problem.seed)
    disp = displacement_constraints(meas, mode=mode, **options) if meas is not None and len(meas) else None
    batches = list(problem.constraints) + (disp.batches if disp is not None else [])
    return meas, disp, ConstraintSystem(batches, net.n, labels=net.labels)


def localize(problem: Problem, *, mode: str = "nullspace", **options) -> Localization:
    """Build the constraints of ``problem`` and solve them in closed form.

    Raises
    ------
    NotLocalizableError
        When some free nodes cannot be located by these constraints.
    """
    meas, disp, system = build_system(problem, mode=mode, **options)
    net = problem.network
    sol = solve_closed_form(system, net.anchors, net.positions[net.anchors])
    return Localization(meas, disp, system, sol)

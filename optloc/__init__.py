"""optloc: 3-D network localization as convex optimization.

Every measurement type becomes matrix-weighted linear constraints
``sum_j W_j p_j = 0``; localization is then sparse least squares and
localizability a rank test.
"""

from .constraints import ConstraintBatch, LinearConstraint, displacement_constraints
from .exceptions import (
    CollocatedNodesError,
    ConstraintError,
    DegenerateNeighbourhoodError,
    InputError,
    MeasurementError,
    NotLocalizableError,
    OptlocError,
    ProblemFileError,
    SolverError,
)
from .generators import random_network
from .io import Problem, load_problem, save_problem, from_networkx, to_networkx
from .measurements import Measurements, simulate
from .network import SENSOR_KINDS, Network
from .pipeline import build_system, localize
from .solvers import Solution, solve_closed_form
from .system import ConstraintSystem

__version__ = "0.1.0"

__all__ = [
    "Network",
    "SENSOR_KINDS",
    "Measurements",
    "simulate",
    "LinearConstraint",
    "ConstraintBatch",
    "ConstraintSystem",
    "displacement_constraints",
    "solve_closed_form",
    "Solution",
    "Problem",
    "load_problem",
    "save_problem",
    "to_networkx",
    "from_networkx",
    "build_system",
    "localize",
    "random_network",
    "OptlocError",
    "InputError",
    "ProblemFileError",
    "CollocatedNodesError",
    "DegenerateNeighbourhoodError",
    "MeasurementError",
    "ConstraintError",
    "NotLocalizableError",
    "SolverError",
]

"""optloc: 3-D network localization as convex optimization.

Every measurement type becomes matrix-weighted linear constraints
``sum_j W_j p_j = 0``; localization is then sparse least squares and
localizability a rank test.
"""

from .constraints import (
    ConstraintBatch,
    LinearConstraint,
    displacement_constraints,
    gravity_alignment,
    gravity_constraints,
    tetrahedral_constraints,
)
from .exceptions import (
    CollocatedNodesError,
    ConstraintError,
    ConvergenceError,
    DegenerateNeighbourhoodError,
    DivergenceWarning,
    IllConditionedWarning,
    InputError,
    MeasurementError,
    NotLocalizableError,
    OptlocError,
    OptlocWarning,
    ProblemFileError,
    SolverError,
)
from .generators import random_network
from .io import Problem, load_problem, save_problem, from_networkx, to_networkx
from .localizability import (
    LocalizabilityReport,
    check_localizability,
    check_problem,
    generic_localizability,
    localize_partial,
)
from .measurements import Measurements, simulate
from .network import SENSOR_KINDS, Network
from .pipeline import BUILDER_KINDS, build_system, localize
from .solvers import Formulation, Solution, formulate, solve_closed_form, solve_cvxpy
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
    "tetrahedral_constraints",
    "gravity_constraints",
    "gravity_alignment",
    "solve_closed_form",
    "formulate",
    "Formulation",
    "solve_cvxpy",
    "Solution",
    "Problem",
    "load_problem",
    "save_problem",
    "to_networkx",
    "from_networkx",
    "build_system",
    "localize",
    "BUILDER_KINDS",
    "check_localizability",
    "check_problem",
    "localize_partial",
    "generic_localizability",
    "LocalizabilityReport",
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
    "ConvergenceError",
    "OptlocWarning",
    "IllConditionedWarning",
    "DivergenceWarning",
]

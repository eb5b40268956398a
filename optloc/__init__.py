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
    RankFailure,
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
from .localizability import LocalizabilityReport, check_localizability, generic_localizability
from .measurements import Measurements, simulate
from .methods import METHODS, Method
from .network import SENSOR_KINDS, Network
from .pipeline import BUILDER_KINDS, Assembly, Localization, build_system, check_problem, localize
from .solvers import Solution, localize_partial, solve_closed_form
from .system import AnchoredSystem, ConstraintSystem

__version__ = "0.1.0"

#: The CVXPY layer, imported on first use (``import optloc`` does not import cvxpy).
_LAZY = {"formulate": "optloc.solvers.convex", "solve_cvxpy": "optloc.solvers.convex",
         "Formulation": "optloc.solvers.formulation"}


def __getattr__(name: str):
    if name in _LAZY:
        from importlib import import_module

        value = getattr(import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'optloc' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "Network",
    "SENSOR_KINDS",
    "Measurements",
    "simulate",
    "LinearConstraint",
    "ConstraintBatch",
    "ConstraintSystem",
    "AnchoredSystem",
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
    "Assembly",
    "localize",
    "Localization",
    "METHODS",
    "Method",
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
    "RankFailure",
    "OptlocWarning",
    "IllConditionedWarning",
    "DivergenceWarning",
]

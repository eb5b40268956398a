"""optloc: 3-D network localization as convex optimization.

Every measurement type becomes matrix-weighted linear constraints
``sum_j W_j p_j = 0``; localization is then sparse least squares and
localizability a rank test.

The names below are imported on first use (``import optloc`` and ``optloc --help``
stay fast; the CVXPY layer in particular is loaded only when it is used).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ._utils.lazy import attach

__version__ = "0.1.0"

#: Public name -> module that defines it.
_NAMES = {
    "ConstraintBatch": "optloc.constraints",
    "LinearConstraint": "optloc.constraints",
    "displacement_constraints": "optloc.constraints",
    "gravity_alignment": "optloc.constraints",
    "gravity_constraints": "optloc.constraints",
    "tetrahedral_constraints": "optloc.constraints",
    "CollocatedNodesError": "optloc.exceptions",
    "CheckpointError": "optloc.exceptions",
    "ConstraintError": "optloc.exceptions",
    "ConvergenceError": "optloc.exceptions",
    "RankFailure": "optloc.exceptions",
    "DegenerateNeighbourhoodError": "optloc.exceptions",
    "DegenerateGeometryError": "optloc.exceptions",
    "DegenerateGeometryWarning": "optloc.exceptions",
    "DivergenceWarning": "optloc.exceptions",
    "IllConditionedWarning": "optloc.exceptions",
    "InputError": "optloc.exceptions",
    "MeasurementError": "optloc.exceptions",
    "NotLocalizableError": "optloc.exceptions",
    "OptlocError": "optloc.exceptions",
    "OptlocWarning": "optloc.exceptions",
    "ProblemFileError": "optloc.exceptions",
    "SolverError": "optloc.exceptions",
    "random_network": "optloc.generators",
    "Problem": "optloc.io",
    "load_problem": "optloc.io",
    "save_problem": "optloc.io",
    "from_networkx": "optloc.io",
    "to_networkx": "optloc.io",
    "LocalizabilityReport": "optloc.localizability",
    "check_localizability": "optloc.localizability",
    "generic_localizability": "optloc.localizability",
    "Measurements": "optloc.measurements",
    "simulate": "optloc.measurements",
    "METHODS": "optloc.methods",
    "Method": "optloc.methods",
    "SENSOR_KINDS": "optloc.network",
    "Network": "optloc.network",
    "BUILDER_KINDS": "optloc.pipeline",
    "Assembly": "optloc.pipeline",
    "Localization": "optloc.pipeline",
    "build_system": "optloc.pipeline",
    "check_problem": "optloc.pipeline",
    "placement_check": "optloc.pipeline",
    "placement_verdict": "optloc.localizability",
    "identifiability": "optloc.accuracy",
    "crb": "optloc.accuracy",
    "fisher_information": "optloc.accuracy",
    "measurement_jacobian": "optloc.accuracy",
    "estimate_frames": "optloc.accuracy",
    "localize": "optloc.pipeline",
    "Solution": "optloc.solvers",
    "localize_partial": "optloc.solvers",
    "solve_closed_form": "optloc.solvers",
    "AnchoredSystem": "optloc.system",
    "ConstraintSystem": "optloc.system",
    "formulate": "optloc.solvers.convex",
    "solve_cvxpy": "optloc.solvers.convex",
    "Formulation": "optloc.solvers.formulation",
}

__getattr__, __dir__ = attach(__name__, _NAMES)

if TYPE_CHECKING:  # the same names, for type checkers and IDEs
    from .accuracy import crb, estimate_frames, fisher_information, identifiability, measurement_jacobian
    from .constraints import (
        ConstraintBatch,
        LinearConstraint,
        displacement_constraints,
        gravity_alignment,
        gravity_constraints,
        tetrahedral_constraints,
    )
    from .exceptions import (
        CheckpointError,
        CollocatedNodesError,
        ConstraintError,
        ConvergenceError,
        DegenerateGeometryError,
        DegenerateGeometryWarning,
        DegenerateNeighbourhoodError,
        DivergenceWarning,
        IllConditionedWarning,
        InputError,
        MeasurementError,
        NotLocalizableError,
        OptlocError,
        OptlocWarning,
        ProblemFileError,
        RankFailure,
        SolverError,
    )
    from .generators import random_network
    from .io import Problem, from_networkx, load_problem, save_problem, to_networkx
    from .localizability import LocalizabilityReport, check_localizability, generic_localizability, placement_verdict
    from .measurements import Measurements, simulate
    from .methods import METHODS, Method
    from .network import SENSOR_KINDS, Network
    from .pipeline import (
        BUILDER_KINDS,
        Assembly,
        Localization,
        build_system,
        check_problem,
        localize,
        placement_check,
    )
    from .solvers import Solution, localize_partial, solve_closed_form
    from .solvers.convex import formulate, solve_cvxpy
    from .solvers.formulation import Formulation
    from .system import AnchoredSystem, ConstraintSystem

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
    "placement_check",
    "placement_verdict",
    "identifiability",
    "crb",
    "fisher_information",
    "measurement_jacobian",
    "estimate_frames",
    "localize_partial",
    "generic_localizability",
    "LocalizabilityReport",
    "random_network",
    "OptlocError",
    "InputError",
    "ProblemFileError",
    "CollocatedNodesError",
    "DegenerateNeighbourhoodError",
    "DegenerateGeometryError",
    "DegenerateGeometryWarning",
    "MeasurementError",
    "ConstraintError",
    "CheckpointError",
    "NotLocalizableError",
    "SolverError",
    "ConvergenceError",
    "RankFailure",
    "OptlocWarning",
    "IllConditionedWarning",
    "DivergenceWarning",
]

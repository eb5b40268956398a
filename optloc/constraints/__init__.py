"""Constraint builders; every one returns :class:`ConstraintBatch` objects."""

from .assemble import BUILDER_KINDS, run_builders
from .base import ConstraintBatch, LinearConstraint, constraints_from_dicts
from .displacement import DisplacementResult, displacement_constraints
from .gravity import gravity_alignment, gravity_constraints, xy_weights, z_weights
from .tetrahedral import similar_tetrahedra, tetrahedral_blocks, tetrahedral_constraints

__all__ = [
    "run_builders",
    "BUILDER_KINDS",
    "ConstraintBatch",
    "LinearConstraint",
    "constraints_from_dicts",
    "displacement_constraints",
    "DisplacementResult",
    "tetrahedral_constraints",
    "similar_tetrahedra",
    "tetrahedral_blocks",
    "gravity_constraints",
    "gravity_alignment",
    "xy_weights",
    "z_weights",
]

"""Constraint builders; every one returns :class:`ConstraintBatch` objects."""

from .base import ConstraintBatch, LinearConstraint, constraints_from_dicts
from .displacement import DisplacementResult, displacement_constraints

__all__ = [
    "ConstraintBatch",
    "LinearConstraint",
    "constraints_from_dicts",
    "displacement_constraints",
    "DisplacementResult",
]

"""Exceptions and warnings of optloc.

Input errors (bad data, bad files, bad arguments) are kept apart from
outcomes (a network that cannot be localized, a solver that fails).  Every
class also derives from the matching built-in so that ``except ValueError``
keeps working for callers that do not know optloc.
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = [
    "OptlocError",
    "InputError",
    "ProblemFileError",
    "CollocatedNodesError",
    "DegenerateNeighbourhoodError",
    "DegenerateGeometryError",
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
    "DegenerateGeometryWarning",
]


class OptlocError(Exception):
    """Base class of every error raised by optloc."""


# ---------------------------------------------------------------- bad input
class InputError(OptlocError, ValueError):
    """A value given to optloc is invalid (wrong shape, NaN, unknown node...)."""


class ProblemFileError(InputError):
    """A problem file is malformed; the message names the file field at fault."""


class CollocatedNodesError(InputError):
    """Two nodes share a position (within the collocation tolerance)."""

    def __init__(self, message: str, nodes: Sequence = ()) -> None:
        super().__init__(message)
        self.nodes = list(nodes)


class DegenerateNeighbourhoodError(InputError):
    """A neighbourhood is too degenerate to build a constraint from."""


class DegenerateGeometryError(DegenerateNeighbourhoodError):
    """A builder's element (neighbourhood, tetrahedron, gravity node) is too close to degenerate.

    Raised by the constraint builders with ``degenerate="raise"``; the message
    names the element by the file's node labels.

    Attributes
    ----------
    element : tuple
        The builder's element key (the one ``skip=`` takes).
    nodes : list
        Labels of the element's nodes.
    measure : float
        Its scale-free degeneracy measure (0: degenerate, 1: regular).
    """

    def __init__(self, message: str, element: tuple = (), nodes: Sequence = (), measure: float = float("nan")) -> None:
        super().__init__(message)
        self.element = tuple(element)
        self.nodes = list(nodes)
        self.measure = float(measure)


class MeasurementError(InputError):
    """A measurement record is invalid or inconsistent with the network."""


class ConstraintError(InputError):
    """A linear constraint is malformed (weights do not sum to zero, NaN...)."""


class CheckpointError(InputError):
    """The partitioned engine's checkpoints cannot be read, written or resumed from.

    An unreadable file, a set from another problem, partition, method or
    rank count, or an incomplete set; the message names the rank and file.
    Under MPI every rank raises the same one (the decision is collective).
    """


# ----------------------------------------------------------------- outcomes
class NotLocalizableError(OptlocError, RuntimeError):
    """The constraints do not determine some free nodes uniquely.

    Attributes
    ----------
    nodes : list
        Labels of the free nodes that cannot be located.
    nullity : int
        Dimension of the null space of ``R_f`` (the freedom left).
    """

    def __init__(self, message: str, nodes: Sequence = (), nullity: int = 0) -> None:
        super().__init__(message)
        self.nodes = list(nodes)
        self.nullity = int(nullity)


class SolverError(OptlocError, RuntimeError):
    """A numerical solver failed or returned an unusable status."""


class RankFailure(SolverError):
    """A partition of the partitioned engine failed during a run (real, or simulated in tests)."""


class ConvergenceError(SolverError):
    """An iterative method did not converge within its budget."""


# ----------------------------------------------------------------- warnings
class OptlocWarning(UserWarning):
    """Base class of optloc warnings."""


class IllConditionedWarning(OptlocWarning):
    """A numerical answer is close to a rank or singularity tolerance."""


class DivergenceWarning(OptlocWarning):
    """An iteration was forced past its stability bound or its schedule diverges."""


class DegenerateGeometryWarning(OptlocWarning):
    """A builder skipped (or could not use) near-degenerate or invalid elements; the message counts them."""

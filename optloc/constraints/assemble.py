"""Run every constraint builder that applies to a set of measurements.

One place decides which builders run (so the pipeline, the replay at random
placements and the graph-only verdict build exactly the same constraints):

``"displacement"``
    every node with sensor measurements (fang2020 Cases 1, 2.1, 2.2);
``"tetrahedral"``
    every tetrahedron of the network (chen2022 Algorithm 1);
``"gravity"``
    every node with a ``gravity`` record (wu-gravity-relative-position).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from .._utils.checks import choice
from ..exceptions import InputError
from ..measurements import Measurements
from .displacement import displacement_constraints
from .gravity import gravity_constraints
from .tetrahedral import tetrahedral_constraints

__all__ = ["BUILDER_KINDS", "run_builders"]

#: The constraint builders :func:`run_builders` can run, in this order.
BUILDER_KINDS = ("displacement", "tetrahedral", "gravity")


def run_builders(measurements: Measurements | None, *, kinds: Sequence[str] | None = None,
                 options: Mapping[str, Mapping] | None = None) -> dict:
    """The result of every builder of ``kinds`` that has measurements to work on.

    Parameters
    ----------
    measurements : Measurements or None
    kinds : sequence of str, optional
        Among :data:`BUILDER_KINDS` (default: all).
    options : mapping, optional
        Builder name -> its keyword options (e.g. ``{"displacement": {"mode": "combinations"}}``).

    Returns
    -------
    dict
        Builder name -> its result (``batches``, ``skipped``, ``weighted``,
        ``degenerate``); builders with nothing to build are absent.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> from optloc.measurements import simulate
    >>> sorted(run_builders(simulate(random_network(20, seed=0))))
    ['displacement']
    """
    kinds = BUILDER_KINDS if kinds is None else tuple(kinds)
    for k in kinds:
        choice(k, "kinds", BUILDER_KINDS)
    options = dict(options or {})
    for name, value in options.items():
        choice(name, "options", BUILDER_KINDS)
        if not isinstance(value, Mapping):
            raise InputError(f"{name}: expected a mapping of builder options, got {type(value).__name__}")
    results: dict = {}
    if measurements is None or not len(measurements):
        return results
    net = measurements.network
    if "displacement" in kinds:
        results["displacement"] = displacement_constraints(measurements, **options.get("displacement", {}))
    if "tetrahedral" in kinds and len(net.tetrahedra):
        results["tetrahedral"] = tetrahedral_constraints(measurements, **options.get("tetrahedral", {}))
    if "gravity" in kinds and "gravity" in measurements.tables:
        results["gravity"] = gravity_constraints(measurements, **options.get("gravity", {}))
    return results

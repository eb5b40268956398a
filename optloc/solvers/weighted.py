"""Weighted linear estimate: solve, re-weight by the propagated measurement noise, solve again.

The constraint weights of :mod:`optloc.constraints.weighting` depend on the
geometry (the relative positions enter the first-order propagation), so the
estimate is iterated: an unweighted closed-form solve gives a first
placement, the building blocks are whitened at it, and the whitened system
is solved again (``rounds`` times; one round already takes the weights
within the noise level of the truth's, a second changes the RMSE by about a
percent on the benchmarks of ``benchmarks/RESULTS.md``).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Mapping

import numpy as np

from ..constraints.weighting import EXACT_WEIGHT, propagated_weights
from ..exceptions import IllConditionedWarning, InputError
from ..linalg.tolerances import RANK_RTOL
from ..measurements import Measurements
from ..system import AnchoredSystem
from .closed_form import solve_closed_form
from .result import Solution

__all__ = ["solve_weighted"]


def solve_weighted(problem: object, measurements: Measurements | None = None, *, rounds: int = 2,
                   sigma: Mapping[str, float] | None = None, structure: str = "full", partial: bool = False,
                   rank_tolerance: float = RANK_RTOL, exact_weight: float = EXACT_WEIGHT) -> Solution:
    """Generalized least-squares linear estimate (module docstring).

    Parameters
    ----------
    problem : AnchoredSystem or Assembly
        The constraints with anchors and anchor positions, or an
        :class:`~optloc.pipeline.Assembly` (its ``anchored`` and ``measurements`` are used).
    measurements : Measurements, optional
        The records the constraints were built from (required with an AnchoredSystem).
    rounds : int
        Re-weighting rounds after the unweighted solve (0: the unweighted estimate).
    sigma : mapping, optional
        Kind -> sigma of records without one (default
        :data:`~optloc.constraints.weighting.DEFAULT_SIGMA`).
    structure : {"full", "kron"}
        Block whitening (:func:`~optloc.constraints.weighting.propagated_weights`).
    partial : bool
        Locate what can be located (``solve_closed_form(partial=True)``) instead of raising.
    rank_tolerance : float
        Singularity tolerance of the closed form.
    exact_weight : float
        Relative weight of exact blocks.

    Returns
    -------
    Solution
        ``method="weighted"``; ``info["rounds"]``, ``info["weighting_seconds"]``, ``info["rules"]``
        (source -> rule) and ``info["unweighted"]`` (the first estimate's positions).

    Raises
    ------
    InputError
        Without measurements, or for ``rounds < 0``.
    NotLocalizableError
        As :func:`~optloc.solvers.closed_form.solve_closed_form` (without ``partial``).

    Examples
    --------
    >>> import optloc
    >>> from optloc.solvers.weighted import solve_weighted
    >>> net = optloc.random_network(40, sensors="distance", degree=16, seed=1)
    >>> meas = optloc.simulate(net, {"distance": 0.05}, seed=2)
    >>> system = optloc.ConstraintSystem(optloc.displacement_constraints(meas).batches, net.n)
    >>> anchored = system.anchored(net.anchors, net.positions[net.anchors])
    >>> sol = solve_weighted(anchored, meas)
    >>> sol.method, sol.info["rounds"]
    ('weighted', 2)
    """
    t0 = time.perf_counter()
    if not isinstance(problem, AnchoredSystem):
        if measurements is None:
            measurements = getattr(problem, "measurements", None)
        problem = getattr(problem, "anchored", problem)
    if not isinstance(problem, AnchoredSystem):
        raise InputError(f"solve_weighted: expected an AnchoredSystem or an Assembly, got {type(problem).__name__}")
    if measurements is None:
        raise InputError("solve_weighted: the measurements the constraints were built from are needed")
    if int(rounds) != rounds or rounds < 0:
        raise InputError(f"rounds: expected an integer >= 0, got {rounds!r}")
    anchored = problem
    sol = solve_closed_form(anchored, partial=partial, rank_tolerance=rank_tolerance)
    first = sol.positions.copy()
    located = np.isfinite(first).all(axis=1)  # the verdict: weights change the estimate, never which nodes
    rules: dict = {}
    t_w = 0.0
    for _ in range(int(rounds)):
        ws = propagated_weights(anchored.system, measurements, sol.positions, sigma=sigma, structure=structure,
                                exact_weight=exact_weight)
        t_w += ws.seconds
        rules = ws.rule
        if ws.exact:
            break
        weighted = ws.system.anchored(anchored.anchors, anchored.anchor_positions)
        sol = _reweighted(weighted, sol, located, rank_tolerance, anchored.system.labels)
    sol.method = "weighted"
    sol.info = {**sol.info, "rounds": int(rounds), "weighting_seconds": t_w, "rules": rules, "unweighted": first}
    sol.residual_norm = float(np.linalg.norm(anchored.system.residuals(np.nan_to_num(sol.positions))))
    sol.solve_time = time.perf_counter() - t0
    return sol


def _reweighted(weighted: AnchoredSystem, previous: Solution, located: np.ndarray, rank_tolerance: float,
                labels: list) -> Solution:
    """Solve the whitened system, keeping the unweighted verdict.

    Positive row weights leave the null space of the constraints unchanged,
    but not the relative rank test: sigmas 10^6 apart put eigenvalues of the
    whitened ``M_ff`` below the threshold that the unweighted one clears (a
    150-node mixed network, distance sigma 1e3 and the others 1e-3: 1
    unlocalizable node unweighted, 5 whitened).  So which nodes are located
    is decided on the unweighted rows; a node the whitened solve loses keeps
    its previous estimate (with a warning), a node it adds stays unlocated.
    """
    sol = solve_closed_form(weighted, partial=True, rank_tolerance=rank_tolerance)
    lost = located & ~np.isfinite(sol.positions).all(axis=1)
    if lost.any():
        names = ", ".join(repr(labels[i]) for i in np.flatnonzero(lost)[:10])
        warnings.warn(f"solve_weighted: the whitened system is too ill-conditioned at these sigmas to locate "
                      f"{int(lost.sum())} node(s) the constraints determine ({names}); their previous estimates "
                      f"are kept", IllConditionedWarning, stacklevel=3)
        sol.positions[lost] = previous.positions[lost]
    sol.positions[~located] = np.nan
    sol.unlocalizable, sol.status = list(previous.unlocalizable), previous.status
    return sol

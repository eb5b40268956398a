"""The check from a problem file: what ``optloc check FILE`` and ``optloc solve --partial`` run."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ..io import Problem, load_problem
from ..pipeline import build_system
from .report import LocalizabilityReport
from .verdicts import DEFAULT_TESTS, check_localizability

__all__ = ["check_problem"]


def check_problem(problem: Problem | str | Path, *, tests: Sequence[str] = DEFAULT_TESTS, solve: bool = False,
                  mode: str = "nullspace", tolerance: float | None = None,
                  node_tolerance: float | None = None) -> LocalizabilityReport:
    """Build the constraints of a problem (file) and check them.

    Parameters
    ----------
    problem : Problem or path
        A problem or the path of a problem file.
    tests : sequence of str
        As in :func:`~optloc.localizability.check_localizability`.
    solve : bool
        Also locate the localizable free nodes (``report.solution``).
    mode : {"nullspace", "combinations"}
        Constraint enumeration of the displacement builder.
    tolerance, node_tolerance : float, optional
        Relative tolerances (see :func:`~optloc.localizability.check_localizability`).

    Returns
    -------
    LocalizabilityReport

    Raises
    ------
    ProblemFileError
        If the file is unreadable or malformed (an :class:`~optloc.exceptions.InputError`).

    Examples
    --------
    >>> p = Path(__file__).parents[2] / "problems" / "fang2020_fig4.json"
    >>> rep = check_problem(p, tests=["rank"])
    >>> rep.localizable, rep.rank, rep.expected_rank
    (True, 9, 9)
    """
    prob = problem if isinstance(problem, Problem) else load_problem(problem)
    _, _, system = build_system(prob, mode=mode)
    net = prob.network
    return check_localizability(system, net.anchors, net.positions, tests=tests, network=net, solve=solve,
                                tolerance=tolerance, node_tolerance=node_tolerance)

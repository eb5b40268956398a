"""Registry of every solve method: what ``optloc solve --method`` offers and the contract tests iterate over.

Each :class:`Method` names a library function taking an
:class:`~optloc.system.AnchoredSystem` first and returning a
:class:`~optloc.solvers.result.Solution`; the module behind it is imported
only when the method runs (the CVXPY layer, for one, is not imported by
``import optloc``).  :data:`METHODS` is in preference order: the closed form
first, then the centralized convex program, then the neighbour-only methods.

Method names are snake_case identifiers; ``Solution.method`` is the registry
name, followed by ``:variant`` where one method has several (``cvxpy:osqp``,
``sequential:eliminate``, ``admm:inprocess``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import import_module
from typing import TYPE_CHECKING, Any

from ._utils.checks import choice

if TYPE_CHECKING:  # imported lazily: the registry is read by ``optloc --help``
    from .solvers.result import Solution
    from .system import AnchoredSystem

__all__ = ["Method", "METHODS", "ALIASES", "COMMAND_LINE_OPTIONS", "COMMAND_LINE_METHODS", "get_method"]


@dataclass(frozen=True)
class Method:
    """One solve method.

    Attributes
    ----------
    name : str
        Registry name (``optloc solve --method NAME``).
    target : str
        ``"module:function"`` of the library function, called as
        ``function(anchored, **options)``.
    summary : str
        One line for ``--help`` and the docs.
    iterative : bool
        Takes ``tolerance`` and ``max_iterations`` and may stop unconverged.
        ``tolerance`` is on ``Solution.error_bound`` for every such method
        (and ``flow``): a certified bound on the distance to the exact
        minimizer relative to the anchors' extent; status ``"optimal"`` only
        below it (:mod:`optloc.distributed.base`).
    partial : bool
        Can locate the localizable free nodes and list the others (``partial=True``).
    neighbour_only : bool
        Every step uses only what a node's neighbours send (the distributed methods).
    options : tuple of str
        Keyword options the command line may pass (beyond ``tolerance``,
        ``max_iterations``, ``initial`` and ``edges`` of iterative methods).
    required : tuple of str
        Options without a default (e.g. the sampling intervals of ``aperiodic``).
    defaults : mapping
        Options the registry passes unless given.
    """

    name: str
    target: str
    summary: str
    iterative: bool = False
    partial: bool = False
    neighbour_only: bool = False
    options: tuple[str, ...] = ()
    required: tuple[str, ...] = ()
    defaults: Mapping[str, Any] = field(default_factory=dict)

    @property
    def function(self):
        """The library function (its module is imported now)."""
        module, name = self.target.split(":")
        return getattr(import_module(module), name)

    @property
    def accepts(self) -> tuple[str, ...]:
        """Every option the command line may give this method."""
        extra = ("tolerance", "max_iterations", "initial", "edges") if self.iterative else ()
        return extra + self.options + (("partial",) if self.partial else ())

    def run(self, anchored: AnchoredSystem, **options: Any) -> Solution:
        """Run the method on ``anchored``; ``options`` override :attr:`defaults`.

        Examples
        --------
        >>> from optloc.constraints import ConstraintBatch
        >>> from optloc.system import ConstraintSystem
        >>> b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
        >>> a = ConstraintSystem([b], 3).anchored([0, 2], [[0, 0, 0], [2, 4, 6]])
        >>> METHODS["closed_form"].run(a).positions[1].tolist()
        [1.0, 2.0, 3.0]
        """
        return self.function(anchored, **{**self.defaults, **options})


_DIST = "optloc.distributed"

#: Every method, in preference order.
METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("closed_form", "optloc.solvers.closed_form:solve_closed_form",
               "sparse factorization of M_ff (fang2020 eq. (42))", partial=True),
        Method("cvxpy", "optloc.solvers.convex:solve_cvxpy",
               "the CVXPY problem (fang2020 eq. (35)): weights, robust losses, side constraints",
               options=("solver", "loss", "huber_threshold")),
        Method("admm", f"{_DIST}.admm:solve_admm", "consensus ADMM, constraint owners and their members",
               iterative=True, neighbour_only=True, options=("rho",)),
        Method("chebyshev", f"{_DIST}.accelerated:solve_chebyshev",
               "Chebyshev semi-iteration on the gradient law", iterative=True, neighbour_only=True,
               options=("preconditioner",)),
        Method("cg", f"{_DIST}.cg:solve_cg", "conjugate gradients: block Jacobi (two reductions a step) or "
               "two-level with a coarse space per METIS part (one reduction a step, fewest rounds)",
               iterative=True, neighbour_only=True, options=("preconditioner",)),
        Method("gradient", f"{_DIST}.laws:gradient_descent", "sampled gradient law (best fixed step)",
               iterative=True, neighbour_only=True, options=("step", "gain", "preconditioner")),
        Method("flow", f"{_DIST}.laws:gradient_flow", "continuous gradient law, integrated (fang2020 (44))",
               neighbour_only=True, options=("tau", "tolerance", "initial", "edges")),
        Method("aperiodic", f"{_DIST}.laws:aperiodic_sampling", "aperiodic sampling (chen2022 section V)",
               iterative=True, neighbour_only=True, options=("intervals", "gain"), required=("intervals",)),
        Method("partial_communication", f"{_DIST}.partial:partial_communication",
               "aperiodic sampling with partial communication (chen2022 Lemma 5)", iterative=True,
               neighbour_only=True, options=("intervals", "links", "gain"), required=("intervals", "links")),
        Method("primal_dual", f"{_DIST}.primal_dual:primal_dual", "wu's primal-dual iteration",
               iterative=True, neighbour_only=True),
        Method("sequential", f"{_DIST}.sequential:sequential_localization",
               "sequential localization (fang2020 Algorithm 4)", partial=True, neighbour_only=True,
               defaults={"rule": "eliminate"}),
    )
}

#: Former spellings still accepted on the command line.
ALIASES = {"primal-dual": "primal_dual"}
#: ``optloc solve`` option (argparse dest) -> library keyword.
COMMAND_LINE_OPTIONS = {"solver": "solver", "loss": "loss", "huber_threshold": "huber_threshold",
                        "tol": "tolerance", "max_iter": "max_iterations", "tau": "tau", "gain": "gain",
                        "intervals": "intervals", "preconditioner": "preconditioner"}
#: Methods the command line offers: those whose required options it can give.
COMMAND_LINE_METHODS = tuple(name for name, m in METHODS.items()
                             if set(m.required) <= set(COMMAND_LINE_OPTIONS.values()))


def get_method(name: str) -> Method:
    """The registered method called ``name`` (or a former spelling of it).

    Examples
    --------
    >>> get_method("primal-dual").name
    'primal_dual'
    """
    return METHODS[choice(ALIASES.get(name, name), "method", METHODS)]

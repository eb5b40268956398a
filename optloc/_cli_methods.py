"""How ``optloc solve --method M`` runs each method: option checks and calls (helpers of :mod:`optloc.cli`).

Every method gets the same :class:`~optloc.system.ConstraintSystem`
(:func:`~optloc.pipeline.build_system`), the network's anchors and their
positions, and, for the iterative ones, the file's ``initial`` estimates
(zeros where a free node has none) and its edges for the message counts.
"""

from __future__ import annotations

import numpy as np

from .exceptions import InputError
from .io import Problem
from .pipeline import build_system
from .solvers.result import Solution
from .system import ConstraintSystem

__all__ = ["METHODS", "NOT_CONVERGED", "check_options", "run_method", "is_root"]

METHODS = ("closed_form", "cvxpy", "admm", "chebyshev", "gradient", "flow", "aperiodic", "primal-dual",
           "sequential")
_ITERATIVE = ("admm", "chebyshev", "gradient", "aperiodic", "primal-dual")
#: Method-specific options (argparse dest -> methods that take it); given to another method, an error.
OPTION_METHODS = {
    "solver": ("cvxpy",),
    "loss": ("cvxpy",),
    "huber_threshold": ("cvxpy",),
    "tol": _ITERATIVE + ("flow",),
    "max_iter": _ITERATIVE,
    "engine": ("admm", "gradient"),
    "n_parts": ("admm", "gradient"),
    "tau": ("flow",),
    "gain": ("aperiodic",),
    "intervals": ("aperiodic",),
}
#: Solution statuses that mean "stopped without converging": no estimates are shown (exit 3).
NOT_CONVERGED = ("max_iterations", "diverged", "inaccurate")
#: Methods that can leave free nodes unlocated and still show the others (``--partial``).
PARTIAL_METHODS = ("closed_form", "sequential")


def check_options(args) -> None:
    """Refuse options the chosen method does not take (an :class:`InputError`, exit 2)."""
    for dest, methods in OPTION_METHODS.items():
        if getattr(args, dest) is not None and args.method not in methods:
            flag = "--" + dest.replace("_", "-")
            raise InputError(f"{flag}: applies to --method {'/'.join(methods)}, not {args.method!r}")
    if args.partial and args.method not in PARTIAL_METHODS:
        raise InputError(f"--partial: applies to --method {'/'.join(PARTIAL_METHODS)}, not {args.method!r}")
    if args.method == "aperiodic" and args.intervals is None:
        raise InputError("--intervals: required with --method aperiodic (sampling intervals of one period)")
    if args.huber_threshold is not None and args.loss != "huber":
        raise InputError("--huber-threshold: applies to --loss huber")
    if args.n_parts is not None and args.engine != "inprocess":
        raise InputError("--n-parts: applies to --engine inprocess (under MPI: one partition per rank)")


def run_method(args, problem: Problem) -> tuple[Solution, ConstraintSystem]:
    """Build the system and run ``args.method``; the solution and the system.

    Raises what the method raises (``NotLocalizableError``,
    ``ConvergenceError``, ``SolverError``, ``InputError``).
    """
    _, _, system = build_system(problem, mode=args.mode)
    net = problem.network
    anchors, pa = net.anchors, net.positions[net.anchors]
    initial = None if problem.initial is None else np.where(np.isfinite(problem.initial), problem.initial, 0.0)
    if args.engine is not None:
        return _partitioned(args, system, anchors, pa, initial), system
    return _RUNNERS[args.method](args, system, net, anchors, pa, initial), system


def _iteration_options(args) -> dict:
    out = {}
    if args.tol is not None:
        out["tolerance"] = args.tol
    if args.max_iter is not None:
        out["max_iterations"] = args.max_iter
    return out


def _closed_form(args, system, net, anchors, pa, initial) -> Solution:
    from .solvers.closed_form import solve_closed_form

    return solve_closed_form(system.anchored(anchors, pa))


def _cvxpy(args, system, net, anchors, pa, initial) -> Solution:
    from .solvers.convex import solve_cvxpy

    return solve_cvxpy(system.anchored(anchors, pa), solver=args.solver or "clarabel", loss=args.loss or "squares", huber_threshold="auto" if args.huber_threshold is None else args.huber_threshold)


def _admm(args, system, net, anchors, pa, initial) -> Solution:
    from .distributed.admm import solve_admm

    return solve_admm(system.anchored(anchors, pa), initial=initial, edges=net.edges, **_iteration_options(args))


def _chebyshev(args, system, net, anchors, pa, initial) -> Solution:
    from .distributed.accelerated import solve_chebyshev

    return solve_chebyshev(system.anchored(anchors, pa), initial=initial, edges=net.edges, **_iteration_options(args))


def _gradient(args, system, net, anchors, pa, initial) -> Solution:
    from .distributed.laws import gradient_descent

    return gradient_descent(system.anchored(anchors, pa), initial=initial, edges=net.edges, **_iteration_options(args))


def _flow(args, system, net, anchors, pa, initial) -> Solution:
    from .distributed.laws import gradient_flow

    tol = {} if args.tol is None else {"tolerance": args.tol}
    return gradient_flow(system.anchored(anchors, pa), tau=args.tau, initial=initial, edges=net.edges, **tol)


def _aperiodic(args, system, net, anchors, pa, initial) -> Solution:
    from .distributed.laws import aperiodic_sampling

    return aperiodic_sampling(system.anchored(anchors, pa), intervals=args.intervals, gain=1.0 if args.gain is None else args.gain, initial=initial, edges=net.edges, **_iteration_options(args))


def _primal_dual(args, system, net, anchors, pa, initial) -> Solution:
    from .distributed.primal_dual import primal_dual

    return primal_dual(system.anchored(anchors, pa), initial=initial, edges=net.edges, **_iteration_options(args))


def _sequential(args, system, net, anchors, pa, initial) -> Solution:
    from .distributed.sequential import sequential_localization

    return sequential_localization(system.anchored(anchors, pa), rule="eliminate")


_RUNNERS = {"closed_form": _closed_form, "cvxpy": _cvxpy, "admm": _admm, "chebyshev": _chebyshev,
            "gradient": _gradient, "flow": _flow, "aperiodic": _aperiodic, "primal-dual": _primal_dual,
            "sequential": _sequential}


def _partitioned(args, system, anchors, pa, initial) -> Solution:
    """ADMM or the gradient law on the partitioned engine (in-process, or one partition per MPI rank)."""
    from .distributed.base import check_localizable
    from .distributed.engine import solve_partitioned

    check_localizable(system.anchored(anchors, pa))  # the engine itself does not test M_ff
    kw = {} if args.tol is None else {"tolerance": args.tol}
    if args.max_iter is not None:
        kw["max_rounds"] = args.max_iter
    return solve_partitioned(system.anchored(anchors, pa), method=args.method, engine=args.engine, n_parts=args.n_parts, initial=np.zeros((system.n, 3)) if initial is None else initial, **kw)


def is_root(engine: str | None) -> bool:
    """False on MPI ranks other than 0 (they print nothing)."""
    if engine != "mpi":
        return True
    from .distributed._transport_mpi import comm_world

    return comm_world().Get_rank() == 0

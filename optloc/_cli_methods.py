"""How ``optloc solve --method M`` runs each method of :data:`optloc.methods.METHODS` (helpers of :mod:`optloc.cli`).

Every method gets the same :class:`~optloc.system.AnchoredSystem`
(:func:`~optloc.pipeline.build_system`), and the iterative ones the file's
``initial`` estimates (zeros where a free node has none) and its edges for
the message counts.  Neighbour-only methods do not test localizability
themselves; the command line runs the verdict (the closed form's) first, so
an unlocalizable network exits 1 whatever the method, and a method that
leaves nodes of a localizable network unlocated (sequential localization)
exits 3: a limitation of the method, not of the network.

Library errors recommend library keywords (``force=True``,
``accept_inaccurate=True``, ``check=True``); :func:`for_command_line` words
them for the command line, which has none of these options.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

import numpy as np

from .exceptions import InputError
from .methods import ALIASES, COMMAND_LINE_METHODS, COMMAND_LINE_OPTIONS, METHODS, get_method
from .solvers.result import NOT_CONVERGED

if TYPE_CHECKING:  # the library is imported when a command runs, not for ``--help``
    from ._cli_progress import Progress
    from .io import Problem
    from .pipeline import Assembly
    from .solvers.result import Solution
    from .system import AnchoredSystem, ConstraintSystem

__all__ = ["CLI_METHODS", "builder_options", "METHOD_CHOICES", "NOT_CONVERGED", "check_options", "run_method",
           "is_root", "for_command_line", "retry_hint", "LIBRARY_HINTS", "ENGINE_OPTIONS", "launcher_rank", "mpi_first"]

CLI_OPTIONS = COMMAND_LINE_OPTIONS
CLI_METHODS = COMMAND_LINE_METHODS
#: Methods the partitioned engine runs (``--engine``).
ENGINE_METHODS = ("admm", "gradient", "cg")
#: Options of the partitioned engine only (``args`` attribute -> option).
ENGINE_OPTIONS = {"checkpoint_dir": "--checkpoint-dir", "checkpoint_every": "--checkpoint-every",
                  "resume": "--resume", "out": "--out"}
#: Advice in library messages (keywords a caller of the library can pass) -> the command line's words.
LIBRARY_HINTS = {
    "pass force=True to run it anyway": "choose a smaller --gain or other --intervals (a divergent schedule "
                                         "is not run)",
    "pass accept_inaccurate=True to take the answer, or loosen the tolerances": "try another --solver or "
                                                                                 "--method closed_form",
    "(check=True names every such node)": "(optloc check FILE names every such node)",
    "pass solver_options= with a higher limit or looser tolerances": "try another --solver or --method "
                                                                     "closed_form",
}


def for_command_line(message: str) -> str:
    """``message`` with the library's advice replaced by options the command line has.

    Examples
    --------
    >>> for_command_line("the schedule diverges; pass force=True to run it anyway")
    'the schedule diverges; choose a smaller --gain or other --intervals (a divergent schedule is not run)'
    """
    for library, cli in LIBRARY_HINTS.items():
        message = message.replace(library, cli)
    return message


def retry_hint(method_name: str) -> str:
    """What may make ``method_name`` converge, in options it takes.

    Examples
    --------
    >>> retry_hint("flow")
    'loosen --tol or use --method closed_form'
    """
    accepts = get_method(method_name).accepts
    tips = (["raise --max-iter"] if "max_iterations" in accepts else []) + \
        (["loosen --tol"] if "tolerance" in accepts else [])
    tips.append("use --method closed_form")
    return ", ".join(tips[:-1]) + (" or " if len(tips) > 1 else "") + tips[-1]


def check_options(args) -> None:
    """Refuse options the chosen method does not take (an :class:`InputError`, exit 2)."""
    method = get_method(args.method)
    args.method = method.name
    for dest, option in CLI_OPTIONS.items():
        if getattr(args, dest) is not None and option not in method.accepts:
            takers = [n for n in CLI_METHODS if option in METHODS[n].accepts]
            raise InputError(f"--{dest.replace('_', '-')}: applies to --method {'/'.join(takers)}, "
                             f"not {method.name!r}")
    for dest in ("engine", "n_parts"):
        if getattr(args, dest) is not None and method.name not in ENGINE_METHODS:
            raise InputError(f"--{dest.replace('_', '-')}: applies to --method {'/'.join(ENGINE_METHODS)}, "
                             f"not {method.name!r}")
    if args.partial and not method.partial:
        partial = [n for n in CLI_METHODS if METHODS[n].partial]
        raise InputError(f"--partial: applies to --method {'/'.join(partial)}, not {method.name!r}")
    for option in method.required:
        dest = next(d for d, o in CLI_OPTIONS.items() if o == option)
        if getattr(args, dest) is None:
            raise InputError(f"--{dest.replace('_', '-')}: required with --method {method.name}")
    if args.huber_threshold is not None and args.loss != "huber":
        raise InputError("--huber-threshold: applies to --loss huber")
    if args.preconditioner is not None and args.engine is not None:
        raise InputError("--preconditioner: applies without --engine (the engine's cg is two-level)")
    if args.preconditioner == "two_level" and args.method != "cg":
        raise InputError(f"--preconditioner two_level: applies to --method cg, not {args.method!r}")
    if args.n_parts is not None and args.engine != "inprocess":
        raise InputError("--n-parts: applies to --engine inprocess (under MPI: one partition per rank)")
    _check_engine_options(args)


def _check_engine_options(args) -> None:
    """Checkpoint and output options: only with ``--engine``, and only in combinations that do something."""
    for dest, option in ENGINE_OPTIONS.items():
        if getattr(args, dest) not in (None, False) and args.engine is None:
            raise InputError(f"{option}: applies to --engine inprocess/mpi (with --method "
                             f"{'/'.join(ENGINE_METHODS)})")
    if args.resume and args.checkpoint_dir is None:
        raise InputError("--resume: needs --checkpoint-dir (the directory of the checkpoints to resume from)")
    if args.checkpoint_every is not None:
        if args.checkpoint_dir is None:
            raise InputError("--checkpoint-every: needs --checkpoint-dir (where to write the checkpoints)")
        if args.checkpoint_every < 1:
            raise InputError(f"--checkpoint-every: expected a positive number of rounds, got {args.checkpoint_every}")
    if args.checkpoint_dir is not None and args.checkpoint_every is None and not args.resume:
        raise InputError("--checkpoint-dir: needs --checkpoint-every N (to write checkpoints) or --resume (to "
                         "read them)")


def builder_options(args) -> dict:
    """``build_system`` keywords from ``--mode`` and ``--degenerate``."""
    common = {} if getattr(args, "degenerate", None) is None else {"degenerate": args.degenerate}
    return {"displacement": {"mode": args.mode, **common}, "tetrahedral": dict(common), "gravity": dict(common)}


def run_method(args, problem: Problem, *, assembly: Assembly | None = None,
               progress: Progress | None = None) -> tuple[Solution, ConstraintSystem]:
    """Build the system (unless ``assembly`` is the one already built) and run ``args.method``.

    Returns the solution and the system.  ``progress`` is told each stage,
    and its bar follows the iterations of the methods that call back
    (:class:`~optloc.distributed.base.IterativeMethod`; not the
    partitioned engine, which has no such hook).

    Raises what the method raises (``NotLocalizableError``,
    ``ConvergenceError``, ``SolverError``, ``InputError``).  Neighbour-only
    methods run after the closed form's verdict; when such a method leaves
    free nodes unlocated, ``info["not_localizable"]`` lists those the verdict
    also rejects (empty on a localizable network).
    """
    from ._cli_progress import Progress
    from .pipeline import build_system
    from .solvers.closed_form import solve_closed_form

    progress = Progress("solve", enabled=False) if progress is None else progress
    method = get_method(args.method)
    if assembly is None:
        progress.stage("build")
    asm = build_system(problem, **builder_options(args)) if assembly is None else assembly
    anchored = asm.anchored
    verdict = None
    if method.neighbour_only:  # the verdict: raises NotLocalizableError naming the nodes
        progress.stage("verdict")
        verdict = solve_closed_form(anchored, partial=bool(args.partial and method.partial))
    options = {lib: getattr(args, dest) for dest, lib in CLI_OPTIONS.items() if getattr(args, dest) is not None}
    initial = None if problem.initial is None else np.where(np.isfinite(problem.initial), problem.initial, 0.0)
    progress.stage(method.name if args.engine is None else f"{method.name} on the partitioned engine")
    if args.engine is not None:
        return _partitioned(args, anchored, initial, options), asm.system
    if "initial" in method.accepts:
        options.update(initial=initial, edges=problem.network.edges)
    callback = progress.iterations(options.get("tolerance", _default_tolerance())) if method.iterative else None
    if callback is not None:
        options["callback"] = callback
    sol = method.run(anchored, **options)
    if verdict is not None and sol.unlocalizable:
        # nodes the verdict locates but the method did not: its limitation (exit 3), not the network's
        sol.info["not_localizable"] = list(verdict.unlocalizable)
    return sol, asm.system


def _default_tolerance() -> float:
    """The iterative methods' default ``tolerance`` (where the progress bar ends)."""
    from .distributed.base import DEFAULT_TOLERANCE

    return DEFAULT_TOLERANCE


def _partitioned(args, anchored: AnchoredSystem, initial: np.ndarray | None, options: dict) -> Solution:
    """ADMM, the gradient law or two-level CG on the partitioned engine (in-process, or one partition per rank)."""
    from .distributed.engine import solve_partitioned

    return solve_partitioned(anchored, method=args.method, engine=args.engine, n_parts=args.n_parts,
                             initial=np.zeros((anchored.n, 3)) if initial is None else initial,
                             checkpoint_dir=args.checkpoint_dir, checkpoint_every=args.checkpoint_every or 0,
                             resume=args.resume, **options)


def is_root(engine: str | None) -> bool:
    """False on MPI ranks other than 0 (they print nothing).

    Under ``--engine mpi`` the rank is MPI's; otherwise (and when mpi4py is
    missing) the launcher's (``mpiexec`` sets ``OMPI_COMM_WORLD_RANK``,
    ``PMIX_RANK`` or ``PMI_RANK``), so that a job prints one error line, not
    one per rank.

    Examples
    --------
    >>> is_root(None)  # not under mpiexec
    True
    """
    if engine == "mpi":
        from .distributed.engine import mpi_rank
        from .exceptions import OptlocError

        try:
            return mpi_rank() == 0
        except OptlocError:  # no mpi4py: the error that says so is printed by rank 0 of the launcher
            pass
    return launcher_rank() == 0


def launcher_rank() -> int:
    """This process's rank as the MPI launcher's environment gives it (0 outside a launcher).

    Examples
    --------
    >>> launcher_rank()  # not under mpiexec
    0
    """
    for var in ("OMPI_COMM_WORLD_RANK", "PMIX_RANK", "PMI_RANK"):
        value = os.environ.get(var, "")
        if value.isdigit():
            return int(value)
    return 0


def mpi_first(message: str | None) -> str | None:
    """Rank 0's ``message`` on every MPI rank (a collective: every rank calls it).

    Examples
    --------
    >>> mpi_first(None)  # doctest: +SKIP
    """
    from .distributed.engine import mpi_allgather

    return mpi_allgather(message)[0]


#: Former spellings accepted by ``--method`` (not listed in ``--help``).
METHOD_CHOICES = CLI_METHODS + tuple(ALIASES)

"""The ``optloc`` command: ``solve``, ``check``, ``generate``, ``simulate`` and ``plot``.

``optloc generate`` writes a random network as a problem file, ``optloc
simulate`` adds measurement records to one, ``optloc solve`` locates the free
nodes, ``optloc check`` says whether they can be located, and ``optloc plot``
draws a problem and a solution.  Every command reads ``-`` as standard input
and writes ``-o -`` to standard output, so they pipe::

    optloc generate --nodes 50 --seed 1 -o - | optloc simulate - --noise distance=0 -o - | optloc solve -

A progress bar on standard error (tqdm, when installed) shows long runs when
standard error is a terminal; ``--quiet`` turns it off.

Exit status
-----------
0
    Every free node located (``solve``), or localizable (``check``).
1
    Some free nodes cannot be located: a one-line message names them and no
    estimate is shown as if it were unique.  With ``solve --partial`` the
    localizable nodes' estimates are shown and the others listed.
2
    Bad input: unreadable or malformed file (or standard input), unknown or
    inapplicable option, bad step or schedule, unusable checkpoints, an
    output that cannot be written, ``--plot`` without matplotlib (one line on
    stderr, no traceback, nothing on stdout).
3
    The method stopped without a converged answer: an iterative method ran
    out of iterations or diverged, or a numerical solver failed.  No
    estimates are shown.  This is apart from 1 because it says nothing
    about the network: more iterations, a looser ``--tol`` or another
    ``--method`` may locate every node.
141
    Standard output was closed early (``optloc check FILE | head -1``):
    the command stops quietly, as a tool killed by SIGPIPE would.

Under ``mpiexec ... --engine mpi`` every rank exits with the same status and
only rank 0 prints (estimates, warnings and the one error line).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import sys
import warnings

import numpy as np

from ._cli_format import summary_line, table_lines
from ._cli_help import HelpFormatter
from ._cli_io import STDIN_NAME, STDIO, read_problem
from ._cli_make import add_generate, add_simulate, run_generate, run_simulate
from ._cli_methods import (
    CLI_METHODS,
    METHOD_CHOICES,
    NOT_CONVERGED,
    builder_options,
    check_options,
    for_command_line,
    is_root,
    mpi_first,
    retry_hint,
    run_method,
)
from ._cli_plot import PlotRequest, add_plot, read_truth, require_matplotlib, run_plot, truth_positions
from ._cli_progress import Progress, bar_enabled, print_above
from .exceptions import DegenerateNeighbourhoodError, InputError, NotLocalizableError, OptlocError, SolverError

__all__ = ["main"]

TOP_EXAMPLES = """\
examples:
  optloc solve problems/fang2020_fig5.json
  optloc generate --nodes 50 --seed 1 -o - | optloc simulate - --noise distance=0.01 -o - | optloc solve -
  optloc COMMAND --help      (each command's options, with examples)
"""

SOLVE_EXAMPLES = """\
examples:
  optloc solve problems/fang2020_fig5.json
  optloc solve data.json --json > sol.json
  optloc solve data.json --truth truth.json --plot sol.png
  optloc solve problems/chen2022_fig2.json --method admm --tol 1e-10
  optloc solve problems/wu_gravity_20.json --method gradient --engine inprocess --n-parts 3
  optloc generate --nodes 50 -o - | optloc simulate - --noise distance=0.01 -o - | optloc solve -
"""

CHECK_EXAMPLES = """\
examples:
  optloc check problems/fang2020_fig4.json
  optloc check net.json --json --plot unlocalizable.png
  optloc check graph.edgelist --generic --anchors a1,a2,a3,a4 --sensors relative_position
"""


#: The refinement's default step tolerance (the progress bar fills towards it).
REFINE_TOLERANCE = 1e-8


class _UsageError(Exception):
    """argparse rejected the command line (reported in one line, exit 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line instead of usage + message, and no SystemExit
        raise _UsageError(message)


def _version() -> str:
    """The installed distribution's version, else the package's (a source tree that is not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("optloc")
    except PackageNotFoundError:
        from . import __version__

        return __version__


class _Version(argparse.Action):
    """``--version``, looked up only when asked for (the metadata lookup costs a little on every start)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings=option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"optloc {_version()}")
        parser.exit()


def _parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-q", "--quiet", action="store_true",
                        help="no progress bar (and no line saying what generate, simulate or plot wrote)")
    p = _Parser(prog="optloc", description="3-D network localization as convex optimization.",
                epilog=TOP_EXAMPLES, formatter_class=HelpFormatter)
    p.add_argument("--version", action=_Version, help="print the version and exit")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND",
                           title="commands (optloc COMMAND --help for each)")
    _add_solve(sub, [common])
    _add_check(sub, [common])
    add_generate(sub, [common])
    add_simulate(sub, [common])
    add_plot(sub, [common])
    return p


def _add_solve(sub, parents: list) -> None:
    s = sub.add_parser("solve", parents=parents, help="locate the free nodes of a problem file",
                       description="Locate the free nodes of a problem file: a one-line summary (located, RMSE "
                                   "where the truth is known, time), then a table of the estimates; exit 1 "
                                   "names the nodes that cannot be located, exit 3 a method that did not "
                                   "converge.", epilog=SOLVE_EXAMPLES, formatter_class=HelpFormatter)
    s.add_argument("file", help="problem file (JSON, format optloc-problem; - reads standard input)")
    s.add_argument("--json", action="store_true", help="print a JSON document instead of a table")
    s.add_argument("--mode", choices=["nullspace", "combinations"], default="nullspace",
                   help="constraint enumeration (default: nullspace)")
    s.add_argument("--degenerate", choices=["raise", "skip", "weight"],
                   help="near-degenerate (nearly coplanar/colinear) neighbourhoods and tetrahedra: refuse the "
                        "file, skip them, or down-weight them (default: weight)")
    s.add_argument("--refine", action=argparse.BooleanOptionalAction, default=None,
                   help="maximum-likelihood refinement on the raw measurements after the closed form, with a "
                        "standard deviation per node (default: on when the measurements carry noise)")
    s.add_argument("--partial", action="store_true",
                   help="locate the localizable free nodes and list the others (exit 1 if any); "
                        "closed_form and sequential")
    s.add_argument("--method", choices=METHOD_CHOICES, default="closed_form", metavar="METHOD",
                   help=f"one of {', '.join(CLI_METHODS)} (default: closed_form)")
    s.add_argument("--truth", metavar="TRUTH.json",
                   help="true positions of a file written with simulate --hide-truth: the RMSE and the error "
                        "column (the solve never sees them)")
    s.add_argument("--plot", metavar="OUT.png",
                   help="also draw the network, the estimates beside the truth, the nodes not located and the "
                        "refinement's uncertainty ellipsoids (needs matplotlib)")
    g = s.add_argument_group("cvxpy")
    g.add_argument("--solver", choices=["clarabel", "osqp", "scs"], help="default: clarabel")
    g.add_argument("--loss", choices=["squares", "huber", "l1"], help="default: squares")
    g.add_argument("--huber-threshold", type=float, metavar="X", help="default: auto (robust residual scale)")
    g = s.add_argument_group("iterative methods")
    g.add_argument("--tol", type=float,
                   help="stop when the bound on the distance to the exact minimizer, relative to the anchors' "
                        "extent, is below this (default 1e-8); status optimal only then")
    g.add_argument("--max-iter", type=int,
                   help="iteration budget (default: the method's; gradient, aperiodic, primal_dual: scaled "
                        "from the spectral rate)")
    g.add_argument("--tau", type=float, help="flow: seconds to 10%% of the initial error bound")
    g.add_argument("--gain", type=float, help="aperiodic: gain k_c (default 1)")
    g.add_argument("--intervals", type=float, nargs="+", metavar="D", help="aperiodic: intervals of one period")
    g.add_argument("--preconditioner", choices=["none", "block_jacobi", "two_level"],
                   help="cg (default block_jacobi; two_level: a coarse space per METIS part, fewest rounds), "
                        "chebyshev and gradient (default none; block_jacobi)")
    g = s.add_argument_group("partitioned engine (admm, gradient, cg)")
    g.add_argument("--engine", choices=["inprocess", "mpi"],
                   help="run on the partitioned engine (mpi: under mpiexec, one partition per rank)")
    g.add_argument("--n-parts", type=int, help="partitions of --engine inprocess (default 2)")
    g.add_argument("--checkpoint-dir", metavar="DIR", help="directory of the checkpoints (two files per rank)")
    g.add_argument("--checkpoint-every", type=int, metavar="N", help="write a checkpoint every N rounds")
    g.add_argument("--resume", action="store_true",
                   help="start from the latest round every rank saved in --checkpoint-dir (none saved: round 0)")
    g.add_argument("--out", metavar="FILE",
                   help="also write the estimates to FILE (.npz: positions of every node in file order, labels, "
                        "iterations, timings); only when every free node is located (exit 0)")


def _add_check(sub, parents: list) -> None:
    c = sub.add_parser("check", parents=parents, help="is every free node localizable by the constraints?",
                       description="Is every free node localizable by the constraints the file gives? Exact "
                                   "data are judged at the data, noisy data by the exact rank test at random "
                                   "placements (noise cannot flip the verdict); exit 1 names the nodes that "
                                   "are not.", epilog=CHECK_EXAMPLES, formatter_class=HelpFormatter)
    c.add_argument("file", help="problem file (JSON, format optloc-problem; - reads standard input)")
    c.add_argument("--json", action="store_true", help="print a JSON document instead of text")
    c.add_argument("--mode", choices=["nullspace", "combinations"], default="nullspace",
                   help="constraint enumeration (default: nullspace)")
    c.add_argument("--degenerate", choices=["raise", "skip", "weight"],
                   help="near-degenerate elements: refuse, skip or down-weight (default: weight)")
    c.add_argument("--rank-tolerance", "--tolerance", dest="rank_tolerance", type=float,
                   help="relative eigenvalue tolerance of the rank decision (default 1e-12)")
    c.add_argument("--node-tolerance", type=float,
                   help="null-space norm above which a node is unlocalizable (default 1e-6)")
    c.add_argument("--plot", metavar="OUT.png",
                   help="also draw the network with the unlocalizable nodes marked (needs matplotlib)")
    c.add_argument("--generic", action="store_true",
                   help="judge the graph alone (no positions needed): the exact rank test at random placements; "
                        "FILE may also be GraphML (node attributes sensor, anchor, knows_z) or an edge list "
                        "(.edgelist, .edges, .txt)")
    c.add_argument("--anchors", metavar="ID,ID,...", help="--generic on an edge list or GraphML: the anchors")
    c.add_argument("--sensors", metavar="KIND",
                   help="--generic on an edge list or GraphML: the sensor kind of nodes without one")
    c.add_argument("--realizations", type=int, default=5,
                   help="--generic: random placements to test (default 5)")


def _check(args) -> int:
    from .linalg.tolerances import NODE_TOL, RANK_RTOL
    from .pipeline import build_system, check_problem

    if args.generic:
        if args.plot:
            raise InputError("--plot: not with --generic (a bare graph has no positions to draw)")
        from ._cli_generic import run_generic

        return run_generic(args)
    if args.anchors is not None or args.sensors is not None:
        raise InputError("--anchors and --sensors: only with --generic")
    require_matplotlib(args.plot, "--plot")
    problem = _read(args)
    args.progress.stage("build")
    asm = build_system(problem, **builder_options(args))
    args.progress.stage("verdict")
    report = check_problem(asm, rank_tolerance=RANK_RTOL if args.rank_tolerance is None else args.rank_tolerance,
                           node_tolerance=NODE_TOL if args.node_tolerance is None else args.node_tolerance)
    args.picture.unlocated(report.unlocalizable_nodes)
    print(json.dumps(report.to_dict()) if args.json else report)
    return 0 if report.localizable else 1


def _read(args):
    """The problem of ``args.file`` (``-``: standard input), remembered for ``--plot``."""
    args.progress.stage("read")
    problem = read_problem(args.file)
    args.picture.problem = problem
    return problem


def _noisy_verdict(args, problem):
    """Noisy data: the assembly and its placement verdict (the verdict noise cannot flip), else None."""
    from .pipeline import build_system, placement_check, problem_is_exact

    if problem_is_exact(problem):
        return None
    args.progress.stage("build")
    asm = build_system(problem, **builder_options(args))
    args.progress.stage("verdict")
    return asm, placement_check(asm)


def _solve(args) -> int:
    check_options(args)
    if args.file == STDIO and args.engine == "mpi":
        raise InputError("FILE: standard input (-) reaches rank 0 only under mpiexec; give the file's name")
    if args.file == STDIO and args.truth == STDIO:
        raise InputError("--truth: standard input already carries the problem (FILE is -)")
    require_matplotlib(args.plot, "--plot")
    problem = _read(args)
    args.truth_positions = truth_positions(problem, read_truth(args.truth, problem))
    args.picture.truth = args.truth_positions
    if _refining(args, problem):
        return _solve_refined(args, problem)
    noisy = _noisy_verdict(args, problem)  # on every MPI rank (seeded): all of them must take the same exit
    if noisy is not None and not noisy[1].all_localizable:
        asm, verdict = noisy
        if args.partial and args.method == "closed_form":
            return _solve_masked(args, problem, asm, verdict)
        return _fail(args, args.method, 1, f"not localizable by these constraints (noisy data, judged by the exact "
                     f"rank test at random placements): {_names(verdict.unlocalizable_nodes)} cannot be located "
                     f"(--partial locates the others)", nodes=verdict.unlocalizable_nodes)
    if args.partial and args.method == "closed_form":
        return _solve_partial(args, problem)
    return _run(args, problem, None if noisy is None else noisy[0])


def _refining(args, problem) -> bool:
    """Refine? ``--refine`` / ``--no-refine``, else when the measurements carry noise (closed form only)."""
    from .pipeline import problem_is_exact, simulates

    has_records = problem.measurements is not None or simulates(problem)
    if args.refine is None:
        return args.method == "closed_form" and has_records and not problem_is_exact(problem)
    if args.refine and args.method != "closed_form":
        raise InputError(f"--refine: applies to --method closed_form, not {args.method!r}")
    if args.refine and not has_records:
        raise InputError("--refine: the problem has no measurements to refine on (constraints only)")
    return bool(args.refine)


def _solve_refined(args, problem) -> int:
    """Closed form, then maximum likelihood on the measurements; the exit follows what the measurements determine.

    The linear start locates what the linear constraints locate (at random placements for noisy data);
    on range, bearing and angle networks the stitched or frames-first starts compete with it
    (:func:`~optloc.accuracy.refine.refinement_start`); the refinement places and refines every node the
    measurements determine, and leaves NaN (exit 1) only those they do not.
    """
    from .accuracy.refine import refine, refinement_start
    from .pipeline import build_system, placement_check
    from .solvers.partial import localize_partial, solve_masked

    args.progress.stage("build")
    asm = build_system(problem, **builder_options(args))
    net = problem.network
    args.progress.stage("linear start")
    if asm.exact:
        start = localize_partial(asm.anchored)
    else:
        start = solve_masked(asm.anchored, placement_check(asm).unlocalizable_mask(net.n))
    try:
        with np.errstate(invalid="ignore", divide="ignore"):  # NaN starts of unlocated nodes are expected
            args.progress.stage("refinement start")
            first, first_name = refinement_start(asm.measurements, start.positions)
            args.progress.stage("refine")
            sol = refine(asm.measurements, first, callback=args.progress.iterations(REFINE_TOLERANCE))
    except (SolverError, DegenerateNeighbourhoodError) as exc:  # the start, not the file: a limit of the method
        return _fail(args, "refine", 3, f"refinement failed from the linear start ({exc}); --no-refine gives the "
                     f"linear estimate", status="failed")
    sol.solve_time += start.solve_time
    if sol.status in NOT_CONVERGED:
        return _fail(args, "refine", 3, f"refinement did not converge ({sol.stop_reason}); --no-refine gives "
                     f"the linear estimate", status=sol.status)
    if sol.unlocalizable and not args.partial:
        return _fail(args, "refine", 1, f"not determined by the measurements (to first order): "
                     f"{_names(sol.unlocalizable)} (--partial shows the others)", nodes=sol.unlocalizable)
    chi2 = sol.info.get("chi2", {})
    extra = {"linear": start.method, "start": first_name, "chi2": chi2, "outliers": sol.info.get("outliers", [])[:20],
             "std": {str(net.labels[i]): float(v) for i, v in zip(sol.free.tolist(), sol.info.get("std", []))
                     if np.isfinite(v)}}
    _report(args, problem, asm.system, sol, extra, "not determined by the measurements")
    if not args.json and chi2.get("p_value") is not None and chi2["p_value"] < 1e-3:  # after the table
        print_above(f"optloc: warning: the fit is implausible under the records' sigmas (chi-square p = "
                    f"{chi2['p_value']:.2g}); {len(sol.info.get('outliers', []))} record(s) flagged")
    return 1 if sol.unlocalizable else 0


def _solve_masked(args, problem, asm, verdict) -> int:
    """``--partial`` on noisy data: the least-squares estimates of the nodes the verdict locates (exit 1)."""
    from .solvers.partial import solve_masked

    args.progress.stage("solve")
    sol = solve_masked(asm.anchored, verdict.unlocalizable_mask(problem.network.n))
    _report(args, problem, asm.system, sol, {"rank": int(verdict.rank), "expected_rank": int(verdict.expected_rank),
                                              "basis": "random placements"},
            "not localizable by these constraints (at random placements)")
    return 1


def _run(args, problem, assembly=None) -> int:
    try:
        sol, system = run_method(args, problem, assembly=assembly, progress=args.progress)
    except NotLocalizableError as exc:
        return _fail(args, args.method, 1, for_command_line(str(exc)), nodes=exc.nodes)
    except SolverError as exc:  # ConvergenceError (divergence) included
        return _fail(args, args.method, 3, f"{args.method} failed: {for_command_line(str(exc))}", status="failed")
    except OptlocError as exc:  # bad input (exit 2 in main), its advice worded for the command line
        raise type(exc)(for_command_line(str(exc))) from exc
    if sol.status in NOT_CONVERGED:
        return _fail(args, sol.method, 3, f"{sol.method} did not converge ({sol.stop_reason}); "
                     f"{retry_hint(args.method)}", status=sol.status)
    # a neighbour-only method that misses nodes the verdict locates: the method's limit (3), not the network's (1)
    limited = sorted(set(sol.unlocalizable) - set(sol.info.get("not_localizable", sol.unlocalizable)), key=str)
    if sol.unlocalizable and not args.partial:
        why = ("a limitation of the method: the network is localizable (--method closed_form locates them; "
               "--partial shows the nodes reached)" if limited else "--partial shows the others")
        return _fail(args, sol.method, 3 if limited else 1,
                     f"sequential localization did not reach {_names(sol.unlocalizable)} ({why})",
                     nodes=sol.unlocalizable, status="method_limit" if limited else "not_localizable")
    extra = {"order": [list(t) for t in sol.info["order"]]} if "order" in sol.info else {}
    if np.isfinite(sol.error_bound):
        extra["error_bound"] = sol.error_bound
    if args.engine is not None:
        extra["resumed_from"] = sol.info["resumed_from"]
        _write_out(args, problem, sol)
    _report(args, problem, system, sol, extra, "not reached by sequential localization"
            + (" (a limitation of the method: the network is localizable)" if limited else ""))
    if limited:
        print_above(f"optloc: sequential localization did not reach {_names(limited)} of a localizable network "
                    f"(a limitation of the method; --method closed_form locates them)")
        return 3
    return 1 if sol.unlocalizable else 0


def _write_out(args, problem, sol) -> None:
    """``--out``: every node's estimate as .npz, written by rank 0; every rank learns whether it could."""
    if args.out is None:
        return
    error = None
    if is_root(args.engine):
        try:
            with open(args.out, "wb") as fh:  # a file object: savez would otherwise append .npz to the name
                np.savez(fh, positions=sol.positions, labels=np.array([str(x) for x in problem.network.labels]),
                         free=sol.free, iterations=sol.iterations, rounds=sol.info["rounds"],
                         resumed_from=-1 if sol.info["resumed_from"] is None else sol.info["resumed_from"],
                         round_time=sol.info["round_time"], exchange_time=sol.info["exchange_time"])
        except OSError as exc:
            error = f"--out: cannot write {args.out} ({exc.strerror or exc})"
    if args.engine == "mpi":
        error = mpi_first(error)
    if error is not None:
        raise InputError(error)


def _solve_partial(args, problem) -> int:
    from .localizability import check_localizability
    from .pipeline import build_system

    args.progress.stage("build")
    system = build_system(problem, **builder_options(args)).system
    net = problem.network
    args.progress.stage("solve")
    report = check_localizability(system.anchored(net.anchors), positions=net.positions, tests=["rank"],
                                  network=net, solve=True)
    _report(args, problem, system, report.solution,
            {"rank": int(report.rank), "expected_rank": int(report.expected_rank)}, report.verdict)
    return 0 if report.localizable else 1


def _report(args, problem, system, sol, extra: dict, others: str) -> None:
    """Print the located free nodes (table or JSON); ``others`` words the list of the rest."""
    net = problem.network
    truth = getattr(args, "truth_positions", None)
    truth = net.positions if truth is None else truth
    located = [i for i in sol.free.tolist() if np.isfinite(sol.positions[i]).all()]
    known = np.isfinite(truth[located]).all(axis=1) if located else np.zeros(0, bool)
    rmse = sol.rmse(truth) if known.any() else None
    _picture(args, net, sol)
    if args.json:
        info = {k: sol.info[k] for k in ("messages", "rounds") if k in sol.info}
        doc = {"estimates": {str(net.labels[i]): sol.positions[i].tolist() for i in located}, "rmse": rmse,
               "unlocalizable_nodes": list(sol.unlocalizable), "method": sol.method, "status": sol.status,
               "iterations": sol.iterations, "stop_reason": sol.stop_reason,
               "n_constraints": system.n_constraints, "residual_norm": sol.residual_norm,
               "solve_time": sol.solve_time, **info, **extra}
        print(json.dumps(_plain(doc)))
        return
    source = problem.name or (STDIN_NAME if args.file == STDIO else args.file)
    print(summary_line(source, located=len(located), free=len(net.free), rmse=rmse, known=int(known.sum()),
                       method=sol.method, seconds=sol.solve_time, iterations=sol.iterations, nodes=net.n,
                       anchors=int(net.anchors.sum()), constraints=system.n_constraints))
    errors = np.linalg.norm(sol.positions[located] - truth[located], axis=1) if known.any() else None
    print("\n".join(table_lines([net.labels[i] for i in located], sol.positions[located], errors=errors,
                                std=extra.get("std"), error_bound=extra.get("error_bound"),
                                extent=_extent(sol, net), rmse=rmse)))
    _trailer(extra, sol, others)


def _extent(sol, net) -> float:
    """The length the iterative methods' error bound is relative to (the anchors' bounding-box diagonal)."""
    if "extent" in sol.info:
        return float(sol.info["extent"])
    a = net.positions[net.anchors]
    return float(np.linalg.norm(np.ptp(a, axis=0))) if len(a) else 1.0


def _trailer(extra: dict, sol, others: str) -> None:
    """The lines after the table: implausible records, the sequential order, a resume, the nodes not located."""
    if extra.get("outliers"):
        worst = extra["outliers"][0]
        print(f"outliers: {len(extra['outliers'])} record(s) implausible under their sigma; worst: "
              f"{worst['kind']} at {worst['at']!r} (normalized residual {worst['normalized_residual']:.3g})")
    if "order" in extra:
        print("order (round): " + ", ".join(f"{lab!r} ({r})" for lab, r, _ in extra["order"]))
    if extra.get("resumed_from") is not None:
        print(f"resumed from round {extra['resumed_from']}")
    if sol.unlocalizable:
        print(f"{others}: " + ", ".join(map(repr, sol.unlocalizable)))


def _picture(args, net, sol) -> None:
    """Hand ``--plot`` the estimates shown, the nodes listed as not located and the refinement's covariances."""
    if args.picture.path is None:
        return
    est = sol.positions.copy()
    unloc = [net.index(lab) for lab in sol.unlocalizable]
    est[unloc] = np.nan  # listed as not located: not drawn as if estimated
    cov = sol.info.get("covariance")
    cov = cov if cov is not None and np.shape(cov) == (len(net.free), 3, 3) else None
    args.picture.estimates(est, sol.unlocalizable, cov)


def _fail(args, method: str, code: int, message: str, *, nodes=(), status: str = "not_localizable") -> int:
    """Exit ``code`` with one line on stderr (and, with --json, a document without estimates)."""
    message = " ".join(str(message).split())
    args.picture.unlocated(nodes)
    if args.json:
        print(json.dumps(_plain({"estimates": {}, "rmse": None, "unlocalizable_nodes": list(nodes),
                                 "method": method, "status": status, "message": message})))
    args.progress.close()  # the line replaces the bar, not interleaved with it
    print(f"optloc: {message}", file=sys.stderr)
    return code


def _names(labels, limit: int = 20) -> str:
    s = ", ".join(repr(x) for x in list(labels)[:limit])
    more = f" and {len(labels) - limit} more" if len(labels) > limit else ""
    return f"{len(labels)} free node(s): {s}{more}"


def _plain(x):
    """JSON-ready: numpy scalars to Python, non-finite floats to null."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print_above(f"optloc: warning: {' '.join(str(message).split())}")


def main(argv: list[str] | None = None) -> int:
    """Run the command line.

    Parameters
    ----------
    argv : list of str, optional
        Arguments after ``optloc`` (default ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit status (see the module docstring).

    Examples
    --------
    >>> from pathlib import Path
    >>> fig4 = Path(__file__).parents[1] / "problems" / "fang2020_fig4.json"
    >>> main(["solve", str(fig4), "--method", "sequential"])  # doctest: +ELLIPSIS
    fang2020 Fig. 4: located 3 of 3 free nodes, RMSE ..., sequential:eliminate in ... s (3 iterations); 7 nodes ...
          node            x            y            z        error
            f1  10.00000000  20.00000000   0.00000000   0.00000000
            f2  10.00000000  40.00000000   0.00000000   0.00000000
            f3   2.50000000  30.00000000  30.00000000   0.00000000
    order (round): 'f1' (1), 'f2' (2), 'f3' (3)
    0
    >>> main(["--version"])  # doctest: +ELLIPSIS
    optloc ...
    0
    """
    args = None
    with warnings.catch_warnings(), contextlib.ExitStack() as quiet:
        warnings.showwarning = _show_warning  # one line per warning, restored on exit
        try:
            try:
                args = _parser().parse_args(argv)
            except SystemExit as exc:  # --help and --version: printed; their status, not an exception
                return int(exc.code or 0)
            if not is_root(getattr(args, "engine", None)):  # MPI ranks other than 0 print nothing (same exit)
                quiet.enter_context(contextlib.redirect_stdout(io.StringIO()))
                quiet.enter_context(contextlib.redirect_stderr(io.StringIO()))
            return _run_command(args)
        except (_UsageError, OptlocError) as exc:
            if is_root(getattr(args, "engine", None)):  # one line per job under mpiexec, not one per rank
                print(f"optloc: error: {' '.join(str(exc).split())}", file=sys.stderr)
            return 2
        except BrokenPipeError:  # e.g. `optloc check FILE | head -1`: stop quietly, as a SIGPIPE'd tool would
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at interpreter exit
            return 128 + 13


_RUNNERS = {"solve": _solve, "check": _check, "generate": run_generate, "simulate": run_simulate, "plot": run_plot}


def _run_command(args) -> int:
    """Run ``args.command`` under its progress bar.

    What ``solve`` and ``check`` print is held until the bar is gone and the
    ``--plot`` picture is written: a failure (exit 2) leaves stdout empty.
    The other commands remove the bar themselves before they write.
    """
    args.picture = PlotRequest(getattr(args, "plot", None))
    held = io.StringIO()
    with Progress(args.command, enabled=bar_enabled(args.quiet)) as args.progress:
        if args.command in ("solve", "check"):
            with contextlib.redirect_stdout(held):
                code = _RUNNERS[args.command](args)
        else:
            code = _RUNNERS[args.command](args)
    if is_root(getattr(args, "engine", None)):
        args.picture.write()
    sys.stdout.write(held.getvalue())
    sys.stdout.flush()  # a closed pipe fails here, inside main, not at the interpreter's exit
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

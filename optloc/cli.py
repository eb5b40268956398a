"""The ``optloc`` command: ``optloc solve FILE`` and ``optloc check FILE``.

Exit status
-----------
0
    Every free node located (``solve``), or localizable (``check``).
1
    Some free nodes cannot be located: a one-line message names them and no
    estimate is shown as if it were unique.  With ``solve --partial`` the
    localizable nodes' estimates are shown and the others listed.
2
    Bad input: unreadable or malformed file, unknown or inapplicable option,
    bad step or schedule, unusable checkpoints (one line on stderr, no
    traceback, no estimates).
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
from .exceptions import DegenerateNeighbourhoodError, InputError, NotLocalizableError, OptlocError, SolverError

__all__ = ["main"]


class _UsageError(Exception):
    """argparse rejected the command line (reported in one line, exit 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line instead of usage + message, and no SystemExit
        raise _UsageError(message)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="optloc", description="3-D network localization as convex optimization.")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("solve", help="locate the free nodes of a problem file")
    s.add_argument("file", help="problem file (JSON, format optloc-problem)")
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
    g = s.add_argument_group("partitioned engine (admm, gradient)")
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
    c = sub.add_parser("check", help="is every free node localizable by the constraints?")
    c.add_argument("file", help="problem file (JSON, format optloc-problem)")
    c.add_argument("--json", action="store_true", help="print a JSON document instead of text")
    c.add_argument("--mode", choices=["nullspace", "combinations"], default="nullspace")
    c.add_argument("--degenerate", choices=["raise", "skip", "weight"],
                   help="near-degenerate elements: refuse, skip or down-weight (default: weight)")
    c.add_argument("--rank-tolerance", "--tolerance", dest="rank_tolerance", type=float,
                   help="relative eigenvalue tolerance of the rank decision (default 1e-12)")
    c.add_argument("--node-tolerance", type=float, help="null-space norm above which a node is unlocalizable")
    return p


def _check(args) -> int:
    from .io import load_problem
    from .linalg.tolerances import NODE_TOL, RANK_RTOL
    from .pipeline import build_system, check_problem

    asm = build_system(load_problem(args.file), **builder_options(args))
    report = check_problem(asm, rank_tolerance=RANK_RTOL if args.rank_tolerance is None else args.rank_tolerance,
                           node_tolerance=NODE_TOL if args.node_tolerance is None else args.node_tolerance)
    print(json.dumps(report.to_dict()) if args.json else report)
    return 0 if report.localizable else 1


def _noisy_verdict(args, problem):
    """Noisy data: the assembly and its placement verdict (the verdict noise cannot flip), else None."""
    from .pipeline import build_system, placement_check, problem_is_exact

    if problem_is_exact(problem):
        return None
    asm = build_system(problem, **builder_options(args))
    return asm, placement_check(asm)


def _solve(args) -> int:
    from .io import load_problem

    check_options(args)
    problem = load_problem(args.file)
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

    asm = build_system(problem, **builder_options(args))
    net = problem.network
    if asm.exact:
        start = localize_partial(asm.anchored)
    else:
        start = solve_masked(asm.anchored, placement_check(asm).unlocalizable_mask(net.n))
    try:
        with np.errstate(invalid="ignore", divide="ignore"):  # NaN starts of unlocated nodes are expected
            first, first_name = refinement_start(asm.measurements, start.positions)
            sol = refine(asm.measurements, first)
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
    if not args.json and chi2.get("p_value") is not None and chi2["p_value"] < 1e-3:
        print(f"optloc: warning: the fit is implausible under the records' sigmas (chi-square p = "
              f"{chi2['p_value']:.2g}); {len(sol.info.get('outliers', []))} record(s) flagged", file=sys.stderr)
    return 1 if sol.unlocalizable else 0


def _solve_masked(args, problem, asm, verdict) -> int:
    """``--partial`` on noisy data: the least-squares estimates of the nodes the verdict locates (exit 1)."""
    from .solvers.partial import solve_masked

    sol = solve_masked(asm.anchored, verdict.unlocalizable_mask(problem.network.n))
    _report(args, problem, asm.system, sol, {"rank": int(verdict.rank), "expected_rank": int(verdict.expected_rank),
                                              "basis": "random placements"},
            "not localizable by these constraints (at random placements)")
    return 1


def _run(args, problem, assembly=None) -> int:
    try:
        sol, system = run_method(args, problem, assembly=assembly)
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
        print(f"optloc: sequential localization did not reach {_names(limited)} of a localizable network "
              f"(a limitation of the method; --method closed_form locates them)", file=sys.stderr)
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

    system = build_system(problem, **builder_options(args)).system
    net = problem.network
    report = check_localizability(system.anchored(net.anchors), positions=net.positions, tests=["rank"],
                                  network=net, solve=True)
    _report(args, problem, system, report.solution,
            {"rank": int(report.rank), "expected_rank": int(report.expected_rank)}, report.verdict)
    return 0 if report.localizable else 1


def _report(args, problem, system, sol, extra: dict, others: str) -> None:
    """Print the located free nodes (table or JSON); ``others`` words the list of the rest."""
    net = problem.network
    located = [i for i in sol.free.tolist() if np.isfinite(sol.positions[i]).all()]
    known = np.isfinite(net.positions[located]).all(axis=1) if located else np.zeros(0, bool)
    rmse = sol.rmse(net.positions) if known.any() else None
    if args.json:
        info = {k: sol.info[k] for k in ("messages", "rounds") if k in sol.info}
        doc = {"estimates": {str(net.labels[i]): sol.positions[i].tolist() for i in located}, "rmse": rmse,
               "unlocalizable_nodes": list(sol.unlocalizable), "method": sol.method, "status": sol.status,
               "iterations": sol.iterations, "stop_reason": sol.stop_reason,
               "n_constraints": system.n_constraints, "residual_norm": sol.residual_norm,
               "solve_time": sol.solve_time, **info, **extra}
        print(json.dumps(_plain(doc)))
        return
    its = f", {sol.iterations} iterations" if sol.iterations else ""
    print(f"{problem.name or args.file}: {net.n} nodes ({int(net.anchors.sum())} anchors), "
          f"{system.n_constraints} constraints, {sol.method} in {sol.solve_time:.3f} s{its}")
    err = np.linalg.norm(sol.positions[located] - net.positions[located], axis=1) if located else []
    std = extra.get("std")
    print(f"{'node':>10} {'x':>12} {'y':>12} {'z':>12}" + (f" {'std':>11}" if std is not None else "")
          + (f" {'error':>11}" if known.any() else ""))
    for row, i in enumerate(located):
        x, y, z = sol.positions[i]
        line = f"{str(net.labels[i]):>10} {x:12.6g} {y:12.6g} {z:12.6g}"
        if std is not None:
            line += f" {std[str(net.labels[i])]:11.3e}" if str(net.labels[i]) in std else f" {'-':>11}"
        if known.any():
            line += f" {err[row]:11.3e}" if np.isfinite(err[row]) else f" {'-':>11}"
        print(line)
    if rmse is not None:
        print(f"RMSE {rmse:.6e}" + ("" if known.all() else " (over free nodes with known positions)"))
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


def _fail(args, method: str, code: int, message: str, *, nodes=(), status: str = "not_localizable") -> int:
    """Exit ``code`` with one line on stderr (and, with --json, a document without estimates)."""
    message = " ".join(str(message).split())
    if args.json:
        print(json.dumps(_plain({"estimates": {}, "rmse": None, "unlocalizable_nodes": list(nodes),
                                 "method": method, "status": status, "message": message})))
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
    print(f"optloc: warning: {' '.join(str(message).split())}", file=sys.stderr)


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
    fang2020 Fig. 4: 7 nodes (4 anchors), 3 constraints, sequential:eliminate in ... s, 3 iterations
          node            x            y            z       error
            f1           10           20 ...
            f2           10           40 ...
            f3          2.5           30           30 ...
    RMSE ...
    order (round): 'f1' (1), 'f2' (2), 'f3' (3)
    0
    """
    args = None
    with warnings.catch_warnings(), contextlib.ExitStack() as quiet:
        warnings.showwarning = _show_warning  # one line per warning, restored on exit
        try:
            args = _parser().parse_args(argv)
            if args.command == "check":
                return _check(args)
            if not is_root(args.engine):  # MPI ranks other than 0 print nothing (they reach the same exit)
                quiet.enter_context(contextlib.redirect_stdout(io.StringIO()))
                quiet.enter_context(contextlib.redirect_stderr(io.StringIO()))
            return _solve(args)
        except (_UsageError, OptlocError) as exc:
            if is_root(getattr(args, "engine", None)):  # one line per job under mpiexec, not one per rank
                print(f"optloc: error: {' '.join(str(exc).split())}", file=sys.stderr)
            return 2
        except BrokenPipeError:  # e.g. `optloc check FILE | head -1`: stop quietly, as a SIGPIPE'd tool would
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at interpreter exit
            return 128 + 13


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""The ``optloc`` command.

Exit status: 0 every free node located; 1 some free nodes cannot be located
(a one-line message names them, no estimates are shown); 2 bad input (a
one-line message on stderr, no traceback).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from .exceptions import NotLocalizableError, OptlocError
from .io import load_problem
from .pipeline import localize

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="optloc", description="3-D network localization as convex optimization.")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("solve", help="locate the free nodes of a problem file")
    s.add_argument("file", help="problem file (JSON, format optloc-problem)")
    s.add_argument("--json", action="store_true", help="print a JSON document instead of a table")
    s.add_argument("--mode", choices=["nullspace", "combinations"], default="nullspace",
                   help="constraint enumeration (default: nullspace)")
    return p


def _solve(args) -> int:
    problem = load_problem(args.file)
    net = problem.network
    truth_known = net.has_positions(net.free)
    try:
        loc = localize(problem, mode=args.mode)
    except NotLocalizableError as exc:
        if args.json:
            print(json.dumps({"estimates": {}, "rmse": None, "unlocalizable_nodes": exc.nodes,
                              "message": str(exc)}))
        print(f"optloc: {exc}", file=sys.stderr)
        return 1
    sol = loc.solution
    est = {str(net.labels[i]): sol.positions[i].tolist() for i in net.free.tolist()}
    known = np.isfinite(net.positions[net.free]).all(axis=1)
    rmse = sol.rmse(net.positions) if known.any() else None
    if args.json:
        doc = {
            "estimates": est,
            "rmse": rmse,
            "unlocalizable_nodes": [],
            "method": sol.method,
            "n_constraints": loc.system.n_constraints,
            "residual_norm": sol.residual_norm,
            "solve_time": sol.solve_time,
        }
        print(json.dumps(doc))
        return 0
    title = problem.name or args.file
    print(f"{title}: {net.n} nodes ({int(net.anchors.sum())} anchors), "
          f"{loc.system.n_constraints} constraints, closed form in {sol.solve_time:.3f} s")
    err = sol.errors(net.positions)
    print(f"{'node':>10} {'x':>12} {'y':>12} {'z':>12}" + (f" {'error':>11}" if known.any() else ""))
    for row, i in enumerate(net.free.tolist()):
        x, y, z = sol.positions[i]
        line = f"{str(net.labels[i]):>10} {x:12.6g} {y:12.6g} {z:12.6g}"
        if known.any():
            line += f" {err[row]:11.3e}" if np.isfinite(err[row]) else f" {'-':>11}"
        print(line)
    if rmse is not None:
        note = "" if truth_known else " (over free nodes with known positions)"
        print(f"RMSE {rmse:.6e}{note}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    args = _parser().parse_args(argv)
    try:
        if args.command == "solve":
            return _solve(args)
    except OptlocError as exc:
        msg = " ".join(str(exc).split())
        print(f"optloc: error: {msg}", file=sys.stderr)
        return 2
    return 2  # pragma: no cover - argparse rejects unknown commands


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

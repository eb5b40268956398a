"""``optloc generate`` and ``optloc simulate``: problem files from random networks and simulated records.

``generate`` writes :func:`~optloc.generators.random_network` in the problem
format (positions, anchors, sensor kinds, frames and edges; no noise, no
records): ``optloc solve`` on it simulates exact measurements.  ``simulate``
adds the measurement records (each with its sigma), and ``--hide-truth``
writes them the way real data look: free positions null and no frames, the
truth in a file of its own (:func:`~optloc.io.truth_to_dict`).

``--tetrahedra`` (chen2022's angle-induced chains) is not offered: each
tetrahedron needs a Z-aware node and the chain its own generator, which the
library does not have yet.
"""

from __future__ import annotations

import argparse
import json
import math
import warnings
from collections import Counter
from typing import TYPE_CHECKING

from ._cli_help import HelpFormatter
from ._cli_io import STDIO, check_writable, read_problem, source_name, write_json
from .exceptions import InputError, OptlocWarning

if TYPE_CHECKING:
    from .io import Problem
    from .measurements import Measurements
    from .network import Network

__all__ = ["add_generate", "add_simulate", "run_generate", "run_simulate", "parse_sensors", "parse_noise"]

GENERATE_EXAMPLES = """\
examples:
  optloc generate --nodes 200 --degree 20 --seed 1 -o net.json
  optloc generate --nodes 100 --radius 35 --sensors distance=2,bearing=1 --gravity 0.2 -o net.json
  optloc generate --nodes 50 --seed 3 -o - | optloc simulate - --noise distance=0.01 -o - | optloc solve -
"""

SIMULATE_EXAMPLES = """\
examples:
  optloc simulate net.json --noise distance=0.01,bearing=0.001 --seed 2 -o data.json
  optloc simulate net.json --noise angle=0.01 --hide-truth --truth-out truth.json -o data.json
  optloc solve data.json --truth truth.json
"""

#: Library keywords in generator messages -> the options of ``optloc generate``.
GENERATE_HINTS = {"pass more anchors, a larger degree, or localizable=False":
                  "pass more --anchors, a larger --degree (or --radius), or --not-localizable"}

_MAX_SEED = 2**63  # what the problem reader accepts


def add_generate(sub, parents: list) -> argparse.ArgumentParser:
    """The ``generate`` subcommand's parser."""
    g = sub.add_parser("generate", parents=parents, help="write a random network as a problem file",
                       description="A random geometric network in a cube, with random local frames, in the "
                                   "problem format (no noise, no records; optloc solve simulates exact ones). "
                                   "By default the graph is densified until every free node is localizable.",
                       epilog=GENERATE_EXAMPLES, formatter_class=HelpFormatter)
    g.add_argument("--nodes", type=int, required=True, metavar="N", help="number of free nodes")
    g.add_argument("--anchors", type=int, default=4, metavar="K",
                   help="number of anchors, the nodes nearest the cube's corners (at least 4; default 4)")
    dense = g.add_mutually_exclusive_group()
    dense.add_argument("--degree", type=float, metavar="D", help="target mean degree (default 10)")
    dense.add_argument("--radius", type=float, metavar="R",
                       help="join every pair closer than R (the unit-disk graph) instead of aiming at a degree")
    g.add_argument("--min-degree", type=int, default=6, metavar="M",
                   help="join every node to at least its M nearest (default 6)")
    g.add_argument("--box", type=float, default=100.0, metavar="SIDE", help="edge length of the cube (default 100)")
    g.add_argument("--sensors", default="mixed", metavar="KINDS",
                   help="mixed (the five kinds in equal shares), one kind, or shares KIND=SHARE,... of "
                        "relative_position, distance, bearing, angle, ratio (default mixed)")
    g.add_argument("--gravity", type=float, default=0.0, metavar="SHARE",
                   help="share of the nodes that know the gravity direction in their frame (default 0)")
    g.add_argument("--seed", type=int, metavar="S",
                   help="seed of positions, kinds and frames (default: drawn at random and written to the file)")
    g.add_argument("--not-localizable", dest="localizable", action="store_false",
                   help="the plain random graph: do not densify it until every free node is localizable")
    _output_options(g, "the problem file")
    return g


def add_simulate(sub, parents: list) -> argparse.ArgumentParser:
    """The ``simulate`` subcommand's parser."""
    s = sub.add_parser("simulate", parents=parents, help="add simulated measurement records to a problem file",
                       description="Simulate every node's measurements in its local frame from the file's true "
                                   "positions and frames, and write them into the file, each record with its "
                                   "sigma (records the file had are replaced).",
                       epilog=SIMULATE_EXAMPLES, formatter_class=HelpFormatter)
    s.add_argument("file", help="problem file with true positions (JSON; - reads standard input)")
    s.add_argument("--noise", action="append", default=[], metavar="KIND=SIGMA,...",
                   help="standard deviation per kind: relative_position and distance in length units, bearing, "
                        "angle, z_angle, ray_plane_angle and gravity in radians, ratio relative; kinds not "
                        "named are exact (repeatable; default: every record exact)")
    s.add_argument("--seed", type=int, metavar="S",
                   help="seed of the noise (default: drawn at random and written to the file)")
    s.add_argument("--hide-truth", action="store_true",
                   help="write the file as real data look: free positions null and no frames (needs --truth-out)")
    s.add_argument("--truth-out", metavar="TRUTH.json",
                   help="write every node's true position and frame to this file (format optloc-truth)")
    _output_options(s, "the problem file with its records")
    return s


def _output_options(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("-o", "--output", required=True, metavar="FILE", help=f"where to write {what} (- for stdout)")
    p.add_argument("--json", action="store_true",
                   help="print a JSON summary of what was written (not with -o -, whose stdout is the file)")


# ------------------------------------------------------------------ option values
def parse_sensors(value: str) -> str | dict[str, float]:
    """``--sensors``: ``"mixed"``, one kind, or ``{kind: share}`` from ``KIND=SHARE,...`` (a bare kind: share 1).

    Examples
    --------
    >>> parse_sensors("mixed"), parse_sensors("distance")
    ('mixed', 'distance')
    >>> parse_sensors("distance=2,bearing")
    {'distance': 2.0, 'bearing': 1.0}
    >>> parse_sensors("range")
    Traceback (most recent call last):
    ...
    optloc.exceptions.InputError: --sensors: unknown kind 'range'; expected mixed or kinds among relative_position, \
distance, bearing, angle, ratio
    """
    from .network import SENSOR_KINDS

    value = value.strip()
    if value == "mixed":
        return value
    shares = _pairs(value, "--sensors", SENSOR_KINDS, "mixed or kinds", default=1.0, what="a share")
    if len(shares) == 1 and "=" not in value:
        return next(iter(shares))
    if not any(v > 0 for v in shares.values()):
        raise InputError(f"--sensors: the shares are all zero in {value!r}")
    return shares


def parse_noise(values: list[str]) -> dict[str, float]:
    """``--noise`` (each ``KIND=SIGMA,...``, repeatable): ``{kind: sigma}``.

    Examples
    --------
    >>> parse_noise(["distance=0.01,bearing=1e-3", "angle=0"])
    {'distance': 0.01, 'bearing': 0.001, 'angle': 0.0}
    >>> parse_noise(["distance"])
    Traceback (most recent call last):
    ...
    optloc.exceptions.InputError: --noise: expected KIND=SIGMA, got 'distance'
    """
    from .measurements import NOISE_KINDS

    noise: dict[str, float] = {}
    for value in values:
        for kind, sigma in _pairs(value, "--noise", NOISE_KINDS, "kinds", default=None, what="a sigma").items():
            if kind in noise:
                raise InputError(f"--noise: {kind} given twice")
            noise[kind] = sigma
    return noise


def _pairs(value: str, option: str, kinds, expected: str, *, default: float | None, what: str) -> dict[str, float]:
    """``KIND=NUMBER,...`` as a mapping; a bare ``KIND`` gets ``default`` (None: not allowed)."""
    out: dict[str, float] = {}
    for item in (s.strip() for s in value.split(",")):
        kind, eq, number = (s.strip() for s in item.partition("="))
        if not eq and default is None:
            raise InputError(f"{option}: expected KIND={what.split()[-1].upper()}, got {item!r}")
        if kind not in kinds:
            raise InputError(f"{option}: unknown kind {kind!r}; expected {expected} among {', '.join(kinds)}")
        if kind in out:
            raise InputError(f"{option}: {kind} given twice")
        out[kind] = _non_negative(number, f"{option}: {kind}", what) if eq else float(default)
    return out


def _non_negative(text: str, where: str, what: str) -> float:
    try:
        x = float(text)
    except ValueError:
        x = float("nan")
    if not (math.isfinite(x) and x >= 0):
        raise InputError(f"{where}: expected {what} (a finite number >= 0), got {text!r}")
    return x


def _check_generate(args) -> None:
    """Every option in range, named as on the command line (the library would name its keywords)."""
    checks = [(args.nodes >= 1, "--nodes", "at least 1 free node", args.nodes),
              (args.anchors >= 4, "--anchors", "at least 4 (non-coplanar) anchors", args.anchors),
              (args.min_degree >= 0, "--min-degree", "a number >= 0", args.min_degree),
              (args.degree is None or (math.isfinite(args.degree) and args.degree > 0), "--degree",
               "a positive number", args.degree),
              (args.radius is None or (math.isfinite(args.radius) and args.radius > 0), "--radius",
               "a positive number", args.radius),
              (math.isfinite(args.box) and args.box > 0, "--box", "a positive number", args.box),
              (0.0 <= args.gravity <= 1.0, "--gravity", "a share in [0, 1]", args.gravity)]
    for ok, option, expected, got in checks:
        if not ok:
            raise InputError(f"{option}: expected {expected}, got {got}")
    _check_seed(args.seed)


def _check_seed(seed: int | None) -> None:
    if seed is not None and not 0 <= seed < _MAX_SEED:
        raise InputError(f"--seed: expected an integer in [0, 2**63), got {seed}")


def _fresh_seed() -> int:
    """A seed for a run without ``--seed``, written to the file so that it can be repeated."""
    import secrets

    return secrets.randbelow(2**31)


def _print_summary(args, document: dict, line: str) -> None:
    """The line (or ``--json`` document) saying what was written; nothing when stdout is the file itself."""
    if args.output == STDIO or args.quiet and not args.json:
        return
    print(json.dumps(document) if args.json else line)


def _refuse_json_to_stdout(args) -> None:
    if args.json and args.output == STDIO:
        raise InputError("--json: standard output carries the file (-o -); give -o a file name")


# ------------------------------------------------------------------ generate
def run_generate(args) -> int:
    """``optloc generate``: write a random network (exit 0), or refuse the options (exit 2)."""
    from .generators import random_network
    from .io import Problem, problem_to_dict

    _check_generate(args)
    _refuse_json_to_stdout(args)
    sensors = parse_sensors(args.sensors)
    check_writable(args.output, "-o")
    seed = _fresh_seed() if args.seed is None else args.seed
    args.progress.stage("network")
    options = {"n_anchors": args.anchors, "degree": 10.0 if args.degree is None else args.degree,
               "min_degree": args.min_degree, "sensors": sensors, "seed": seed, "size": args.box,
               "localizable": args.localizable, "radius": args.radius, "gravity": args.gravity}
    try:
        net = random_network(args.nodes, **options)
    except InputError as exc:
        message = str(exc)
        for library, cli in GENERATE_HINTS.items():
            message = message.replace(library, cli)
        raise InputError(message) from exc
    call = ", ".join([str(args.nodes)] + [f"{k}={v!r}" for k, v in options.items()])
    problem = Problem(net, seed=seed, name=f"random network ({args.nodes} free nodes, seed {seed})",
                      description=f"optloc generate: random_network({call})")
    document = problem_to_dict(problem, include_measurements=False)
    args.progress.close()  # before the file and the summary reach the terminal
    write_json(args.output, document, "-o")
    _print_summary(args, *_network_summary(args.output, net, seed))
    return 0


def _network_summary(path: str, net: Network, seed: int) -> tuple[dict, str]:
    kinds = Counter(s for s in net.sensors if s is not None)
    n_anchors = int(net.anchors.sum())
    mean_degree = 2 * len(net.edges) / net.n if net.n else 0.0
    doc = {"output": path, "nodes": net.n, "free": net.n - n_anchors, "anchors": n_anchors,
           "edges": len(net.edges), "mean_degree": mean_degree, "sensors": dict(kinds),
           "knows_gravity": int(net.knows_gravity.sum()), "seed": seed}
    gravity = f", {doc['knows_gravity']} know gravity" if doc["knows_gravity"] else ""
    line = (f"wrote {path}: {net.n} nodes ({doc['free']} free, {n_anchors} anchors), {len(net.edges)} edges "
            f"(mean degree {mean_degree:.1f}), sensors {_counts(kinds)}{gravity}, seed {seed}")
    return doc, line


def _counts(counter: Counter) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(counter.items())) or "none"


# ------------------------------------------------------------------ simulate
def _check_simulate(args) -> dict[str, float]:
    noise = parse_noise(args.noise)
    _check_seed(args.seed)
    _refuse_json_to_stdout(args)
    if args.hide_truth and args.truth_out is None:
        raise InputError("--hide-truth: needs --truth-out TRUTH.json (where the hidden truth is written)")
    if args.truth_out == STDIO and args.output == STDIO:
        raise InputError("--truth-out: standard output already carries the problem (-o -); give a file name")
    if args.truth_out is not None and args.truth_out == args.output:
        raise InputError(f"--truth-out: the same file as -o ({args.output})")
    check_writable(args.output, "-o")
    check_writable(args.truth_out, "--truth-out")
    return noise


def _require_truth(problem: Problem, source: str) -> None:
    """Measurements are simulated from the true positions: every node needs one."""
    import numpy as np

    net = problem.network
    missing = np.flatnonzero(~np.isfinite(net.positions).all(axis=1))
    if missing.size:
        lab = net.labels[int(missing[0])]
        raise InputError(f"{source}: node {lab!r} (nodes[{int(missing[0])}].position) has no position, and "
                         f"{missing.size} node(s) in all: measurements are simulated from the true positions "
                         f"(a file written with --hide-truth has none; simulate the file it came from)")


def run_simulate(args) -> int:
    """``optloc simulate``: write the file with simulated records (exit 0), or refuse the input (exit 2)."""
    from .io import Problem, problem_to_dict, truth_to_dict
    from .measurements import simulate

    noise = _check_simulate(args)
    source = source_name(args.file)
    args.progress.stage("read")
    problem = read_problem(args.file)
    _require_truth(problem, source)
    seed = _fresh_seed() if args.seed is None else args.seed
    args.progress.stage("simulate")
    meas = simulate(problem.network, noise, seed=seed)
    _warn_about(problem, meas, noise, source)
    out = Problem(problem.network, meas, problem.constraints, noise, seed, problem.initial, problem.name,
                  problem.description)
    document = problem_to_dict(out, hide_truth=args.hide_truth)
    args.progress.close()
    if args.truth_out is not None:
        write_json(args.truth_out, truth_to_dict(problem.network), "--truth-out")
    write_json(args.output, document, "-o")
    _print_summary(args, *_records_summary(args, meas, noise, seed))
    return 0


def _warn_about(problem: Problem, meas: Measurements, noise: dict, source: str) -> None:
    """Records replaced, and noise given for kinds the network does not measure (a typo, most often)."""
    if problem.measurements is not None and len(problem.measurements):
        warnings.warn(f"{source}: its {len(problem.measurements)} measurement records are replaced by the "
                      f"simulated ones", OptlocWarning, stacklevel=2)
    absent = [k for k in noise if k not in meas.tables]
    if absent:
        warnings.warn(f"--noise: the network gives no {', '.join(absent)} records (kinds measured: "
                      f"{', '.join(meas.tables) or 'none'})", OptlocWarning, stacklevel=2)


def _records_summary(args, meas: Measurements, noise: dict, seed: int) -> tuple[dict, str]:
    counts = Counter({k: len(t) for k, t in meas.tables.items()})
    doc = {"output": args.output, "records": dict(counts), "noise": noise, "seed": seed,
           "hide_truth": bool(args.hide_truth), "truth": args.truth_out}
    sigmas = ", ".join(f"{k}={v:g}" for k, v in noise.items()) or "none (exact records)"
    truth = f"; truth in {args.truth_out}" if args.truth_out is not None else ""
    line = (f"wrote {args.output}: {len(meas)} records ({_counts(counts)}), noise {sigmas}, seed {seed}"
            f"{', free positions and frames hidden' if args.hide_truth else ''}{truth}")
    return doc, line

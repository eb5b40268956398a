"""Pictures on the command line: ``optloc plot`` and the ``--plot`` option of ``solve`` and ``check``.

The network is drawn in 3-D by :func:`optloc.plotting.plot_network`: anchors,
edges coloured by the measuring node's sensor kind, estimates beside the
truth where it is known (error segments between them), unlocalizable nodes
marked with a red cross, and the refinement's uncertainty ellipsoids (three
standard deviations) when ``solve`` refines.  matplotlib is optional
(``pip install 'optloc[plot]'``): without it ``--plot`` is refused (exit 2)
before any work.  The format follows the file name's suffix (``.png``,
``.svg``, ``.pdf``...); ``-o -`` writes PNG to standard output.
"""

from __future__ import annotations

import argparse
import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ._cli_help import HelpFormatter
from ._cli_io import STDIO, check_writable, read_json, read_problem, source_name, write_bytes
from .exceptions import InputError, ProblemFileError

if TYPE_CHECKING:
    from .io import Problem

__all__ = ["add_plot", "run_plot", "PlotRequest", "require_matplotlib", "read_solution", "read_truth",
           "truth_positions"]

PLOT_EXAMPLES = """\
examples:
  optloc plot net.json -o net.png
  optloc solve data.json --json > sol.json && optloc plot data.json --solution sol.json --truth truth.json -o sol.png
  optloc solve data.json --plot sol.png       (the same from solve; with the refinement's ellipsoids)
"""

#: Suffixes ``--plot`` and ``optloc plot -o`` write (matplotlib's own formats, raster through Pillow).
FORMATS = ("png", "svg", "svgz", "pdf", "eps", "ps", "jpg", "jpeg", "tif", "tiff", "webp")
_SOLUTION_FIELDS = ("estimates", "unlocalizable_nodes")


def add_plot(sub, parents: list) -> argparse.ArgumentParser:
    """The ``plot`` subcommand's parser."""
    p = sub.add_parser("plot", parents=parents, help="draw a problem (and a solution) in 3-D",
                       description="Draw the network of a problem file in 3-D: anchors, edges by sensor kind, "
                                   "true positions where known; with --solution the estimates beside them, the "
                                   "error segments and the unlocalizable nodes marked.",
                       epilog=PLOT_EXAMPLES, formatter_class=HelpFormatter)
    p.add_argument("file", help="problem file (JSON; - reads standard input)")
    p.add_argument("--solution", metavar="SOL.json",
                   help="the output of optloc solve --json (estimates and unlocalizable nodes; - reads stdin)")
    p.add_argument("--truth", metavar="TRUTH.json",
                   help="true positions of a file written with simulate --hide-truth (format optloc-truth)")
    p.add_argument("--title", help="title of the figure (default: the problem's name)")
    p.add_argument("-o", "--output", required=True, metavar="OUT.png",
                   help="the picture; its suffix gives the format (png, svg, pdf, ...); - writes PNG to stdout")
    p.add_argument("--json", action="store_true",
                   help="print a JSON summary of what was drawn (not with -o -, whose stdout is the picture)")
    return p


def require_matplotlib(path: str | None, option: str) -> None:
    """Refuse a picture that cannot be made (no matplotlib, an unknown suffix, no directory) before any work."""
    if path is None:
        return
    if path != STDIO and Path(path).suffix.lower().lstrip(".") not in FORMATS:
        raise InputError(f"{option}: expected a picture file name ending in one of "
                         f"{', '.join('.' + f for f in FORMATS[:3])}, ..., got {path!r}")
    check_writable(path, option)
    try:
        import matplotlib.figure  # noqa: F401
    except ImportError:
        raise InputError(f"{option}: needs matplotlib: pip install 'optloc[plot]'") from None


def _render(problem: Problem, path: str, option: str, *, estimates=None, truth=None, unlocalizable=(),
            covariances=None, title: str | None = None) -> None:
    """Draw and write the picture (``-``: PNG on standard output)."""
    from .plotting import plot_network

    net = problem.network
    known = [lab for lab in unlocalizable if lab in set(net.labels)]
    ax = plot_network(net, estimates, truth=truth, unlocalizable=known, covariances=covariances,
                      title=title if title is not None else problem.name or None)
    buf = io.BytesIO()
    suffix = "png" if path == STDIO else Path(path).suffix.lower().lstrip(".")
    ax.get_figure().savefig(buf, format=suffix, dpi=120)
    write_bytes(path, buf.getvalue(), option)


class PlotRequest:
    """What ``solve --plot`` or ``check --plot`` draws, gathered while the command runs.

    The command records the problem, then either its estimates
    (:meth:`estimates`) or only the nodes it could not locate
    (:meth:`unlocated`); :meth:`write` draws them.

    Examples
    --------
    >>> req = PlotRequest(None)  # no --plot: every call does nothing
    >>> req.write()
    """

    def __init__(self, path: str | None, truth: np.ndarray | None = None) -> None:
        self.path, self.truth = path, truth
        self.problem: Problem | None = None
        self.positions: np.ndarray | None = None
        self.unlocalizable: list = []
        self.covariances: np.ndarray | None = None

    def estimates(self, positions: np.ndarray, unlocalizable: Sequence, covariances: np.ndarray | None = None
                  ) -> None:
        """The estimates shown (NaN rows: not located) and the nodes listed as not located."""
        self.positions, self.unlocalizable, self.covariances = positions, list(unlocalizable), covariances

    def unlocated(self, nodes: Sequence) -> None:
        """No estimates shown: only these nodes are marked."""
        self.positions, self.unlocalizable, self.covariances = None, list(nodes), None

    def write(self) -> None:
        """Draw what was recorded (nothing without ``--plot`` or before the problem was read)."""
        if self.path is None or self.problem is None:
            return
        _render(self.problem, self.path, "--plot", estimates=self.positions, truth=self.truth,
                unlocalizable=self.unlocalizable, covariances=self.covariances)


# ------------------------------------------------------------------ solution and truth files
def read_solution(path: str, problem: Problem) -> tuple[np.ndarray, list]:
    """``(positions, unlocalizable)`` from the output of ``optloc solve --json`` (anchors at the file's).

    Examples
    --------
    >>> import json, tempfile, os
    >>> from pathlib import Path
    >>> from optloc.io import load_problem
    >>> fig4 = load_problem(Path(__file__).parents[1] / "problems" / "fang2020_fig4.json")
    >>> sol = os.path.join(tempfile.mkdtemp(), "sol.json")
    >>> _ = Path(sol).write_text(json.dumps({"estimates": {"f1": [10, 20, 30]}, "unlocalizable_nodes": ["f2"]}))
    >>> pos, unloc = read_solution(sol, fig4)
    >>> pos[fig4.network.index("f1")].tolist(), unloc
    ([10.0, 20.0, 30.0], ['f2'])
    """
    from ._utils.fields import numbers

    where = source_name(path)
    doc = read_json(path)
    if not isinstance(doc, Mapping) or not all(k in doc for k in _SOLUTION_FIELDS):
        raise ProblemFileError(f"{where}: expected the output of optloc solve --json (an object with "
                               f"{' and '.join(repr(k) for k in _SOLUTION_FIELDS)})")
    net = problem.network
    keys = {str(lab): i for i, lab in enumerate(net.labels)}
    estimates, unloc = doc["estimates"], doc["unlocalizable_nodes"]
    if not isinstance(estimates, Mapping):
        raise ProblemFileError(f"{where}: estimates: expected an object {{id: [x, y, z]}}, got {estimates!r:.60}")
    if not isinstance(unloc, list):
        raise ProblemFileError(f"{where}: unlocalizable_nodes: expected a list of node ids, got {unloc!r:.60}")
    positions = np.full((net.n, 3), np.nan)
    positions[net.anchors] = net.positions[net.anchors]
    for key, value in estimates.items():
        if key not in keys:
            raise ProblemFileError(f"{where}: estimates[{key!r}]: not a node of the problem file")
        positions[keys[key]] = numbers(value, f"{where}: estimates[{key!r}]", (3,), error=ProblemFileError)
    labels = []
    for k, lab in enumerate(unloc):
        if not isinstance(lab, (int, str)) or isinstance(lab, bool) or str(lab) not in keys:
            raise ProblemFileError(f"{where}: unlocalizable_nodes[{k}]: {lab!r:.60} is not a node of the "
                                   f"problem file")
        labels.append(net.labels[keys[str(lab)]])
    return positions, labels


def read_truth(path: str | None, problem: Problem) -> np.ndarray | None:
    """True positions from a truth file (``simulate --truth-out``), or None without one."""
    if path is None:
        return None
    from .io import truth_from_dict

    return truth_from_dict(read_json(path), problem.network, source=source_name(path))[0]


def truth_positions(problem: Problem, truth: np.ndarray | None) -> np.ndarray:
    """The file's positions, completed by a truth file's where the file has none (real-data files).

    Examples
    --------
    >>> from optloc.io import Problem
    >>> from optloc.network import Network
    >>> net = Network([[0, 0, 0], [np.nan] * 3], [[0, 1]], anchors=[True, False])
    >>> truth_positions(Problem(net), np.array([[9, 9, 9], [1, 2, 3]])).tolist()
    [[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]]
    """
    own = problem.network.positions
    if truth is None:
        return own
    return np.where(np.isfinite(own).all(axis=1, keepdims=True), own, truth)


# ------------------------------------------------------------------ optloc plot
def run_plot(args) -> int:
    """``optloc plot``: write the picture (exit 0), or refuse the input (exit 2)."""
    if args.json and args.output == STDIO:
        raise InputError("--json: standard output carries the picture (-o -); give -o a file name")
    if args.file == STDIO and args.solution == STDIO:
        raise InputError("--solution: standard input already carries the problem (FILE is -)")
    require_matplotlib(args.output, "-o")
    args.progress.stage("read")
    problem = read_problem(args.file)
    estimates, unloc = (None, []) if args.solution is None else read_solution(args.solution, problem)
    truth = truth_positions(problem, read_truth(args.truth, problem))
    args.progress.stage("draw")
    _render(problem, args.output, "-o", estimates=estimates, truth=truth, unlocalizable=unloc, title=args.title)
    args.progress.close()
    if args.output != STDIO and (args.json or not args.quiet):
        print(json.dumps(_summary(args, problem, estimates, unloc)) if args.json else _line(args, problem,
                                                                                             estimates, unloc))
    return 0


def _summary(args, problem: Problem, estimates: np.ndarray | None, unloc: list) -> dict[str, Any]:
    net = problem.network
    located = 0 if estimates is None else int(np.isfinite(estimates[net.free]).all(axis=1).sum())
    return {"output": args.output, "nodes": net.n, "anchors": int(net.anchors.sum()), "estimates": located,
            "unlocalizable_nodes": unloc}


def _line(args, problem: Problem, estimates: np.ndarray | None, unloc: list) -> str:
    doc = _summary(args, problem, estimates, unloc)
    drawn = "" if estimates is None else f", {doc['estimates']} estimates"
    marked = f", {len(unloc)} unlocalizable node(s) marked" if unloc else ""
    return f"wrote {args.output}: {doc['nodes']} nodes ({doc['anchors']} anchors){drawn}{marked}"

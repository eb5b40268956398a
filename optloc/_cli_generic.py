"""``optloc check FILE --generic``: the verdict of a bare graph (no positions), per node.

FILE is a problem file (positions may be null; records and noise are not
needed), a GraphML file (node attributes ``sensor``, ``anchor``, ``knows_z``)
or an edge list networkx reads (one ``i j`` pair per line; sensor kinds and
anchors from ``--sensors`` and ``--anchors``).  The verdict is
:func:`~optloc.localizability.generic_localizability`: the exact rank test
at ``--realizations`` random placements of the graph, anchors without known
positions placed at random too (the report says so).
"""

from __future__ import annotations

import json
from pathlib import Path

import networkx as nx

from .exceptions import InputError
from .network import SENSOR_KINDS

__all__ = ["run_generic", "read_graph"]

GRAPH_SUFFIXES = {".graphml": "GraphML", ".edgelist": "edge list", ".txt": "edge list", ".edges": "edge list"}


def _flag(value, where: str) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.strip().lower() in ("true", "false", "1", "0"):
        return value.strip().lower() in ("true", "1")
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    raise InputError(f"{where}: expected true or false, got {value!r:.40}")


def read_graph(path: str, anchors: str | None, sensors: str | None) -> tuple[nx.Graph, list, list, list]:
    """``(graph, sensor per node, anchor labels, knows_z per node)`` of a GraphML file or an edge list.

    Examples
    --------
    >>> import tempfile, os
    >>> f = os.path.join(tempfile.mkdtemp(), "g.edgelist")
    >>> _ = open(f, "w").write("a b\\nb c\\na c\\n")
    >>> g, kinds, anchors, _ = read_graph(f, "a,b", "relative_position")
    >>> sorted(g.nodes), kinds, anchors
    (['a', 'b', 'c'], ['relative_position', 'relative_position', 'relative_position'], ['a', 'b'])
    """
    p = Path(path)
    kind = GRAPH_SUFFIXES.get(p.suffix.lower())
    try:
        g = nx.read_graphml(p) if kind == "GraphML" else nx.read_edgelist(p, nodetype=str, data=False)
    except OSError as exc:
        raise InputError(f"{p}: cannot read file ({exc.strerror or exc})") from None
    except Exception as exc:  # networkx raises parser-specific errors (ParseError, TypeError, ...)
        raise InputError(f"{p}: not a readable {kind} ({' '.join(str(exc).split())[:120]})") from None
    if g.number_of_nodes() == 0:
        raise InputError(f"{p}: no nodes in the {kind}")
    nodes = list(g.nodes)
    default = sensors
    if default is not None and default not in SENSOR_KINDS:
        raise InputError(f"--sensors: expected one of {list(SENSOR_KINDS)}, got {default!r}")
    kinds = []
    for v in nodes:
        s = g.nodes[v].get("sensor", default)
        if s is not None and s not in SENSOR_KINDS:
            raise InputError(f"{p}: node {v!r}: sensor: expected one of {list(SENSOR_KINDS)}, got {s!r}")
        kinds.append(s)
    if anchors is not None:
        chosen = [a.strip() for a in anchors.split(",") if a.strip()]
        unknown = [a for a in chosen if a not in g]
        if unknown:
            raise InputError(f"--anchors: unknown node id {unknown[0]!r} (not in {p.name})")
    else:
        chosen = [v for v in nodes if _flag(g.nodes[v].get("anchor", False), f"{p}: node {v!r}: anchor")]
    if not chosen:
        raise InputError(f"{p}: no anchors: give --anchors ID,ID,... (or an 'anchor' node attribute in GraphML)")
    knows_z = [_flag(g.nodes[v].get("knows_z", False), f"{p}: node {v!r}: knows_z") for v in nodes]
    return g, kinds, chosen, knows_z


def run_generic(args) -> int:
    """The ``--generic`` verdict of ``args.file``; exit 0 (localizable) or 1, the report on stdout."""
    from .localizability import generic_localizability

    if not isinstance(args.realizations, int) or args.realizations < 1:
        raise InputError(f"--realizations: expected an integer >= 1, got {args.realizations!r}")
    suffix = Path(args.file).suffix.lower() if args.file != "-" else ""
    args.progress.stage("verdict")
    if suffix in GRAPH_SUFFIXES:
        g, kinds, anchors, knows_z = read_graph(args.file, args.anchors, args.sensors)
        report = generic_localizability(g, kinds, anchors, knows_z=knows_z, realizations=args.realizations, seed=0)
    else:
        if args.anchors is not None or args.sensors is not None:
            raise InputError("--anchors and --sensors apply to graph files (GraphML, edge lists); a problem "
                             "file gives its own anchors and sensor kinds")
        from ._cli_io import read_problem

        problem = read_problem(args.file)
        report = generic_localizability(problem.network, realizations=args.realizations, seed=0)
    print(json.dumps(report.to_dict(), default=str) if args.json else report)
    return 0 if report.localizable else 1

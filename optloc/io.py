"""Problem files (JSON, ``"format": "optloc-problem"``) and networkx conversion.

The format is documented in the README.  Every error names the file field at
fault, e.g. ``nodes[3].frame`` or ``edges[12]``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import networkx as nx
import numpy as np

from .constraints.base import ConstraintBatch, constraints_from_dicts
from .data_types import Seed
from .exceptions import InputError, OptlocError, ProblemFileError
from .measurements import NOISE_KINDS, Measurements
from .network import SENSOR_KINDS, Network

__all__ = ["Problem", "load_problem", "save_problem", "problem_from_dict", "problem_to_dict",
           "to_networkx", "from_networkx", "FORMAT", "VERSION"]

FORMAT = "optloc-problem"
VERSION = 1
_NODE_FIELDS = {"id", "position", "anchor", "sensor", "knows_z", "knows_gravity", "frame", "initial", "label"}
_TOP_FIELDS = {"format", "version", "name", "description", "nodes", "edges", "directed", "tetrahedra", "noise",
               "seed", "measurements", "constraints"}


@dataclass
class Problem:
    """A localization problem as read from a file.

    Attributes
    ----------
    network : Network
    measurements : Measurements or None
        Given records; None means "simulate from the network".
    constraints : list of ConstraintBatch
        Constraints given directly (added to whatever measurements give).
    noise : dict
        Noise sigma per kind for simulation.
    seed : int or None
        Seed for simulation.
    initial : numpy.ndarray or None
        ``(n, 3)`` initial estimates (NaN rows where none).
    name : str
    """

    network: Network
    measurements: Measurements | None = None
    constraints: list = field(default_factory=list)
    noise: dict = field(default_factory=dict)
    seed: int | None = None
    initial: np.ndarray | None = None
    name: str = ""
    description: str = ""


def _fail(where: str, msg: str) -> None:
    raise ProblemFileError(f"{where}: {msg}")


def _vector(value, where: str, shape) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        _fail(where, f"expected numbers of shape {shape}, got {value!r:.60}")
    if arr.shape != shape:
        _fail(where, f"expected shape {shape}, got {arr.shape}")
    if not np.isfinite(arr).all():
        _fail(where, "NaN or infinite value")
    return arr


def _flag(obj: Mapping, key: str, where: str) -> bool:
    """``obj[key]`` (default false), which must be a JSON boolean."""
    value = obj.get(key, False)
    if not isinstance(value, bool):
        _fail(f"{where}.{key}", f"expected true or false, got {value!r}")
    return value


def _node_ids(value, where: str, width: int, expected: str, index: Mapping, repr_limit: int | None = None) -> None:
    """Check that ``value`` is a list of ``width`` known node ids (``expected`` describes it)."""
    if not isinstance(value, list) or len(value) != width:
        got = repr(value) if repr_limit is None else repr(value)[:repr_limit]
        _fail(where, f"expected {expected}, got {got}")
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, str)) or v not in index:
            _fail(where, f"unknown node id {v!r}")


def problem_from_dict(data: Mapping, *, source: str = "problem") -> Problem:  # noqa: C901 - split by issue 14
    """Build a :class:`Problem` from the parsed JSON object.

    Raises
    ------
    ProblemFileError
        On any malformed field (the message names it).
    """
    if not isinstance(data, Mapping):
        _fail(source, "expected a JSON object at the top level")
    if data.get("format") != FORMAT:
        _fail(f"{source}.format", f"expected {FORMAT!r}, got {data.get('format')!r}")
    if data.get("version") != VERSION:
        _fail(f"{source}.version", f"expected {VERSION}, got {data.get('version')!r}")
    unknown = set(data) - _TOP_FIELDS
    if unknown:
        _fail(source, f"unknown field {sorted(unknown)[0]!r}; expected fields among {sorted(_TOP_FIELDS)}")
    nodes = data.get("nodes")
    if not isinstance(nodes, list) or not nodes:
        _fail(f"{source}.nodes", "expected a non-empty list of node objects")
    n = len(nodes)
    labels, pos, anchors, sensors, knows_z = [], np.full((n, 3), np.nan), np.zeros(n, bool), [], []
    knows_gravity = []
    frames = np.zeros((n, 3, 3))
    has_frame = np.zeros(n, bool)
    initial = np.full((n, 3), np.nan)
    keys: dict = {}  # id as text -> position in nodes
    for k, nd in enumerate(nodes):
        where = f"nodes[{k}]"
        if not isinstance(nd, Mapping):
            _fail(where, "expected an object")
        extra = set(nd) - _NODE_FIELDS
        if extra:
            _fail(where, f"unknown field {sorted(extra)[0]!r}")
        if "id" not in nd:
            _fail(where, "missing field 'id'")
        nid = nd["id"]
        if isinstance(nid, bool) or not isinstance(nid, (int, str)):
            _fail(f"{where}.id", f"expected an integer or a string, got {nid!r}")
        if str(nid) in keys:  # 5 and "5" would share one output key (solve --json): refuse, never drop one
            other = keys[str(nid)]
            _fail(f"{where}.id", f"duplicate node id: {nid!r} collides with the id {labels[other]!r} of "
                  f"nodes[{other}] (ids must differ as text)")
        keys[str(nid)] = k
        labels.append(nid)
        anchor = _flag(nd, "anchor", where)
        anchors[k] = anchor
        if nd.get("position") is not None:
            pos[k] = _vector(nd["position"], f"{where}.position", (3,))
        elif anchor:
            _fail(f"{where}.position", "an anchor needs a position")
        s = nd.get("sensor")
        if s is not None and s not in SENSOR_KINDS:
            _fail(f"{where}.sensor", f"expected one of {list(SENSOR_KINDS)} or null, got {s!r}")
        sensors.append(s)
        knows_z.append(_flag(nd, "knows_z", where))
        knows_gravity.append(_flag(nd, "knows_gravity", where))
        if nd.get("frame") is not None:
            frames[k] = _vector(nd["frame"], f"{where}.frame", (3, 3))
            has_frame[k] = True
        if nd.get("initial") is not None:
            initial[k] = _vector(nd["initial"], f"{where}.initial", (3,))
    index = {lab: k for k, lab in enumerate(labels)}
    edges = data.get("edges", [])
    if not isinstance(edges, list):
        _fail(f"{source}.edges", "expected a list of [i, j] pairs")
    for k, e in enumerate(edges):
        _node_ids(e, f"edges[{k}]", 2, "a pair [i, j]", index)
        if e[0] == e[1]:
            _fail(f"edges[{k}]", f"self-loop at node {e[0]!r}")
    tetrahedra = data.get("tetrahedra", [])
    if not isinstance(tetrahedra, list):
        _fail(f"{source}.tetrahedra", "expected a list of [z, a, b, c] node-id lists")
    for k, t in enumerate(tetrahedra):
        _node_ids(t, f"tetrahedra[{k}]", 4, "four node ids [z, a, b, c]", index, repr_limit=60)
    directed = _flag(data, "directed", source)
    seed = data.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
        _fail(f"{source}.seed", f"expected an integer >= 0, got {seed!r}")
    rng = np.random.default_rng(seed)
    if not has_frame.all():
        from .geometry import random_rotations

        frames[~has_frame] = random_rotations(int((~has_frame).sum()), rng)
    noise = data.get("noise") or {}
    if not isinstance(noise, Mapping):
        _fail(f"{source}.noise", "expected an object {kind: sigma}")
    for kind, sigma in noise.items():
        if kind not in NOISE_KINDS:
            _fail(f"{source}.noise", f"unknown kind {kind!r}; expected keys among {list(NOISE_KINDS)}")
        if isinstance(sigma, bool) or not isinstance(sigma, (int, float)) or not math.isfinite(sigma) or sigma < 0:
            _fail(f"{source}.noise.{kind}", f"expected a finite number >= 0, got {sigma!r}")
    try:
        net = Network(pos, [tuple(e) for e in edges], anchors=anchors, sensors=sensors, frames=frames,
                      knows_z=knows_z, knows_gravity=knows_gravity, tetrahedra=tetrahedra, labels=labels,
                      directed=directed)
    except ProblemFileError:
        raise
    except InputError as exc:
        _fail(source, str(exc))
    meas = None
    if data.get("measurements") is not None:
        if not isinstance(data["measurements"], list):
            _fail(f"{source}.measurements", "expected a list of records")
        try:
            meas = Measurements.from_records(net, data["measurements"])
        except OptlocError as exc:
            _fail(source, str(exc))
    cons: list[ConstraintBatch] = []
    if data.get("constraints") is not None:
        if not isinstance(data["constraints"], list):
            _fail(f"{source}.constraints", "expected a list of {nodes, weights} objects")
        try:
            cons = constraints_from_dicts(data["constraints"], net.index)
        except OptlocError as exc:
            _fail(source, str(exc))
    return Problem(net, meas, cons, dict(noise), seed, initial if np.isfinite(initial).any() else None,
                   str(data.get("name", "")), str(data.get("description", "")))


def load_problem(path: str | Path) -> Problem:
    """Read a problem file.

    Examples
    --------
    >>> from pathlib import Path
    >>> p = load_problem(Path(__file__).parent.parent / "problems" / "fang2020_fig4.json")
    >>> p.network.n
    7
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ProblemFileError(f"{path}: cannot read file ({exc.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:  # JSON files are UTF-8 (RFC 8259)
        raise ProblemFileError(f"{path}: not UTF-8 text (byte {exc.start}: {raw[exc.start:exc.start + 1]!r}); "
                               f"save the file as UTF-8") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ProblemFileError(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except RecursionError:
        raise ProblemFileError(f"{path}: JSON nested too deeply to read") from None
    return problem_from_dict(data, source=str(path.name))


def problem_to_dict(problem: Problem, *, include_measurements: bool = True) -> dict:
    """The JSON object of a problem (inverse of :func:`problem_from_dict`)."""
    net = problem.network
    nodes = []
    for k in range(net.n):
        nd = {"id": net.labels[k], "anchor": bool(net.anchors[k])}
        nd["position"] = None if np.isnan(net.positions[k]).any() else net.positions[k].tolist()
        nd["sensor"] = net.sensors[k]
        if net.knows_z[k]:
            nd["knows_z"] = True
        if net.knows_gravity[k]:
            nd["knows_gravity"] = True
        nd["frame"] = net.frames[k].tolist()
        if problem.initial is not None and np.isfinite(problem.initial[k]).all():
            nd["initial"] = problem.initial[k].tolist()
        nodes.append(nd)
    lab = net.labels
    out = {"format": FORMAT, "version": VERSION}
    if problem.name:
        out["name"] = problem.name
    if problem.description:
        out["description"] = problem.description
    out["nodes"] = nodes
    out["edges"] = [[lab[a], lab[b]] for a, b in net.edges.tolist()]
    if net.directed:
        out["directed"] = True
    if len(net.tetrahedra):
        out["tetrahedra"] = [[lab[v] for v in t] for t in net.tetrahedra.tolist()]
    out["noise"] = dict(problem.noise)
    if problem.seed is not None:
        out["seed"] = int(problem.seed)
    if include_measurements and problem.measurements is not None:
        out["measurements"] = problem.measurements.to_records()
    if problem.constraints:
        cons = []
        for b in problem.constraints:
            for c in b:
                w = [float(c.blocks[j, 0, 0]) for j in range(len(c.nodes))] if b.is_scalar else c.blocks.tolist()
                cons.append({"nodes": [lab[v] for v in c.nodes], "weights": w})
        out["constraints"] = cons
    return out


def save_problem(problem: Problem, path: str | Path, *, include_measurements: bool = True) -> None:
    """Write a problem file (indented JSON)."""
    Path(path).write_text(json.dumps(problem_to_dict(problem, include_measurements=include_measurements),
                                     indent=1) + "\n")


def to_networkx(network: Network) -> nx.Graph:
    """networkx graph keyed by labels with ``position``, ``anchor``, ``sensor``,
    ``knows_z``, ``knows_gravity`` and ``frame`` node attributes; the
    tetrahedra (labels) in ``graph.graph["tetrahedra"]``.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> net = random_network(10, seed=0)
    >>> g = to_networkx(net)
    >>> from_networkx(g).n == net.n
    True
    """
    g = nx.DiGraph() if network.directed else nx.Graph()
    for k, lab in enumerate(network.labels):
        g.add_node(lab, position=network.positions[k].copy(), anchor=bool(network.anchors[k]),
                   sensor=network.sensors[k], knows_z=bool(network.knows_z[k]),
                   knows_gravity=bool(network.knows_gravity[k]), frame=network.frames[k].copy())
    if len(network.tetrahedra):
        g.graph["tetrahedra"] = [[network.labels[v] for v in t] for t in network.tetrahedra.tolist()]
    g.add_edges_from((network.labels[a], network.labels[b]) for a, b in network.edges.tolist())
    return g


def from_networkx(graph: nx.Graph, *, seed: Seed = None) -> Network:
    """Network from a networkx graph with the attributes of :func:`to_networkx`.

    Missing ``position`` means unknown (free nodes only); missing ``frame``
    is drawn at random from ``seed``.
    """
    labels = list(graph.nodes)
    n = len(labels)
    pos = np.full((n, 3), np.nan)
    frames = np.zeros((n, 3, 3))
    has = np.zeros(n, bool)
    for k, lab in enumerate(labels):
        d = graph.nodes[lab]
        if d.get("position") is not None:
            pos[k] = d["position"]
        if d.get("frame") is not None:
            frames[k] = d["frame"]
            has[k] = True
    if not has.all():
        from .geometry import random_rotations

        frames[~has] = random_rotations(int((~has).sum()), seed)
    return Network(pos, graph, anchors=[bool(graph.nodes[v].get("anchor", False)) for v in labels],
                   sensors=[graph.nodes[v].get("sensor") for v in labels], frames=frames,
                   knows_z=[bool(graph.nodes[v].get("knows_z", False)) for v in labels],
                   knows_gravity=[bool(graph.nodes[v].get("knows_gravity", False)) for v in labels],
                   tetrahedra=graph.graph.get("tetrahedra"), labels=labels)

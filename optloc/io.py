"""Problem files (JSON, ``"format": "optloc-problem"``) and networkx conversion.

The format is documented in the README.  Every error names the file field at
fault, e.g. ``nodes[3].frame`` or ``edges[12]``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import networkx as nx
import numpy as np

from ._utils.fields import flag, json_list, known_fields, node_id, number, numbers, text
from .constraints.base import ConstraintBatch, constraints_from_dicts
from .data_types import Seed
from .exceptions import InputError, OptlocError, ProblemFileError
from .measurements import NOISE_KINDS, Measurements
from .network import SENSOR_KINDS, Network

__all__ = ["Problem", "load_problem", "save_problem", "problem_from_dict", "problem_to_dict",
           "truth_to_dict", "truth_from_dict", "parse_json", "to_networkx", "from_networkx", "FORMAT", "VERSION",
           "TRUTH_FORMAT"]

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


@dataclass
class _Nodes:
    """The ``nodes`` section, column by column."""

    labels: list
    positions: np.ndarray
    anchors: np.ndarray
    sensors: list
    knows_z: list
    knows_gravity: list
    frames: np.ndarray
    has_frame: np.ndarray
    initial: np.ndarray

    @property
    def index(self) -> dict:
        return {lab: k for k, lab in enumerate(self.labels)}


def _header(data, source: str) -> tuple[str, str]:
    """Format, version and the top-level fields; returns the name and description."""
    if not isinstance(data, Mapping):
        _fail(source, "expected a JSON object at the top level")
    if data.get("format") != FORMAT:
        _fail(f"{source}.format", f"expected {FORMAT!r}, got {data.get('format')!r}")
    version = data.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version != VERSION:
        _fail(f"{source}.version", f"expected the integer {VERSION}, got {version!r}")
    known_fields(data, _TOP_FIELDS, source, error=ProblemFileError)
    return text(data, "name", source, error=ProblemFileError), text(data, "description", source,
                                                                   error=ProblemFileError)


def _node(nd, k: int, cols: _Nodes, keys: dict, source: str) -> None:
    """Read ``nodes[k]`` into row ``k`` of ``cols``; ``keys`` maps ids as text to rows (collisions refused)."""
    where = f"{source}: nodes[{k}]"
    known_fields(nd, _NODE_FIELDS, where, required=("id",), error=ProblemFileError)
    nid = nd["id"]
    if isinstance(nid, bool) or not isinstance(nid, (int, str)):
        _fail(f"{where}.id", f"expected an integer or a string, got {nid!r:.60}")
    where = f"{source}: node {nid!r:.40}: nodes[{k}]"
    if str(nid) in keys:  # 5 and "5" would share one output key (solve --json): refuse, never drop one
        other = keys[str(nid)]
        _fail(f"{where}.id", f"duplicate node id: {nid!r} collides with the id {cols.labels[other]!r} of "
              f"nodes[{other}] (ids must differ as text)")
    keys[str(nid)] = k
    cols.labels.append(nid)
    cols.anchors[k] = flag(nd, "anchor", where, error=ProblemFileError)
    if nd.get("position") is not None:
        cols.positions[k] = numbers(nd["position"], f"{where}.position", (3,), error=ProblemFileError)
    elif cols.anchors[k]:
        _fail(f"{where}.position", "an anchor needs a position")
    sensor = nd.get("sensor")
    if sensor is not None and (not isinstance(sensor, str) or sensor not in SENSOR_KINDS):
        _fail(f"{where}.sensor", f"expected one of {list(SENSOR_KINDS)} or null, got {sensor!r}")
    cols.sensors.append(sensor)
    cols.knows_z.append(flag(nd, "knows_z", where, error=ProblemFileError))
    cols.knows_gravity.append(flag(nd, "knows_gravity", where, error=ProblemFileError))
    text(nd, "label", where, error=ProblemFileError)
    if nd.get("frame") is not None:
        cols.frames[k] = numbers(nd["frame"], f"{where}.frame", (3, 3), error=ProblemFileError)
        cols.has_frame[k] = True
    if nd.get("initial") is not None:
        cols.initial[k] = numbers(nd["initial"], f"{where}.initial", (3,), error=ProblemFileError)


def _nodes(data: Mapping, source: str) -> _Nodes:
    """The ``nodes`` section (frames not given are left for :func:`_network` to draw)."""
    nodes = data.get("nodes")
    if not isinstance(nodes, list) or not nodes:
        _fail(f"{source}.nodes", "expected a non-empty list of node objects")
    n = len(nodes)
    cols = _Nodes([], np.full((n, 3), np.nan), np.zeros(n, bool), [], [], [], np.zeros((n, 3, 3)),
                  np.zeros(n, bool), np.full((n, 3), np.nan))
    keys: dict = {}
    for k, nd in enumerate(nodes):
        _node(nd, k, cols, keys, source)
    return cols


def _tuples(data: Mapping, key: str, width: int, what: str, source: str, index: Mapping) -> list[tuple]:
    """``edges`` or ``tetrahedra``: lists of ``width`` distinct node ids, as tuples of ids."""
    out = []
    for k, item in enumerate(json_list(data, key, source, what, error=ProblemFileError)):
        where = f"{source}: {key}[{k}]"
        if not isinstance(item, list) or len(item) != width:
            _fail(where, f"expected {what}, got {item!r:.60}")
        rows = [node_id(v, f"{where}[{j}]", index, error=ProblemFileError) for j, v in enumerate(item)]
        if len(set(rows)) < width:
            _fail(where, f"a node appears twice: {item!r}" if width > 2 else f"self-loop at node {item[0]!r}")
        out.append(tuple(item))
    return out


def _noise(data: Mapping, source: str) -> dict:
    """The ``noise`` section: ``{kind: sigma}`` (absent or null: no noise)."""
    noise = data.get("noise")
    if noise is None:
        return {}
    if not isinstance(noise, Mapping):
        _fail(f"{source}.noise", f"expected an object {{kind: sigma}}, got {noise!r:.60}")
    for kind, sigma in noise.items():
        if kind not in NOISE_KINDS:
            _fail(f"{source}.noise", f"unknown kind {kind!r}; expected keys among {list(NOISE_KINDS)}")
        number(sigma, f"{source}.noise.{kind}", low=0.0, error=ProblemFileError)
    return dict(noise)


def _seed(data: Mapping, source: str) -> int | None:
    seed = data.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63):
        _fail(f"{source}.seed", f"expected an integer >= 0, got {seed!r}")
    return seed


def _network(cols: _Nodes, edges: list, tetrahedra: list, directed: bool, rng, source: str) -> Network:
    if not cols.has_frame.all():
        from .geometry import random_rotations

        cols.frames[~cols.has_frame] = random_rotations(int((~cols.has_frame).sum()), rng)
    try:
        return Network(cols.positions, edges, anchors=cols.anchors, sensors=cols.sensors, frames=cols.frames,
                       knows_z=cols.knows_z, knows_gravity=cols.knows_gravity, tetrahedra=tetrahedra,
                       labels=cols.labels, directed=directed)
    except ProblemFileError:
        raise
    except InputError as exc:
        _fail(source, str(exc))


def _measurements(data: Mapping, source: str, net: Network) -> Measurements | None:
    if data.get("measurements") is None:
        return None
    records = json_list(data, "measurements", source, "records", error=ProblemFileError)
    try:
        return Measurements.from_records(net, records)
    except OptlocError as exc:
        _fail(source, str(exc))


def _constraints(data: Mapping, source: str, net: Network) -> list[ConstraintBatch]:
    items = json_list(data, "constraints", source, "{nodes, weights} objects", error=ProblemFileError)
    try:
        return constraints_from_dicts(items, net.index) if items else []
    except OptlocError as exc:
        _fail(source, str(exc))


def problem_from_dict(data: Mapping, *, source: str = "problem") -> Problem:
    """Build a :class:`Problem` from the parsed JSON object, section by section.

    The reader is strict (README, "Problem files"): one accepted type per
    field, no unknown fields, numbers finite and within
    :data:`~optloc._utils.fields.MAX_MAGNITUDE`.

    Raises
    ------
    ProblemFileError
        On any malformed field (the message names it).

    Examples
    --------
    >>> p = problem_from_dict({"format": FORMAT, "version": 1, "nodes": [
    ...     {"id": "a", "anchor": True, "position": [0, 0, 0]}, {"id": "b", "position": None}],
    ...     "edges": [["a", "b"]]})
    >>> p.network.n, p.network.labels
    (2, ['a', 'b'])
    """
    name, description = _header(data, source)
    cols = _nodes(data, source)
    index = cols.index
    edges = _tuples(data, "edges", 2, "a pair [i, j]", source, index)
    tetrahedra = _tuples(data, "tetrahedra", 4, "four node ids [z, a, b, c]", source, index)
    directed = flag(data, "directed", source, error=ProblemFileError)
    seed = _seed(data, source)
    noise = _noise(data, source)
    net = _network(cols, edges, tetrahedra, directed, np.random.default_rng(seed), source)
    meas = _measurements(data, source, net)
    cons = _constraints(data, source, net)
    initial = cols.initial if np.isfinite(cols.initial).any() else None
    return Problem(net, meas, cons, noise, seed, initial, name, description)


def parse_json(raw: bytes, where: str) -> object:
    """Decode (UTF-8, an optional byte-order mark) and parse JSON; ``where`` names the source in messages.

    Shared by :func:`load_problem` and the command line's standard input, so both fail alike.

    Examples
    --------
    >>> parse_json(b'{"a": [1, 2]}', "x.json")
    {'a': [1, 2]}
    >>> parse_json(b'{"a": ', "<stdin>")
    Traceback (most recent call last):
    ...
    optloc.exceptions.ProblemFileError: <stdin>: not valid JSON (line 1, column 7: Expecting value)
    """
    try:
        text = raw.decode("utf-8-sig")  # a byte-order mark, which some Windows editors write, is dropped
    except UnicodeDecodeError as exc:  # JSON files are UTF-8 (RFC 8259)
        raise ProblemFileError(f"{where}: not UTF-8 text (byte {exc.start}: {raw[exc.start:exc.start + 1]!r}); "
                               f"save the file as UTF-8") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ProblemFileError(f"{where}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except RecursionError:
        raise ProblemFileError(f"{where}: JSON nested too deeply to read") from None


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
    data = parse_json(raw, str(path))
    return problem_from_dict(data, source=str(path.name))


def _node_dict(problem: Problem, k: int, hide_truth: bool) -> dict:
    net = problem.network
    nd = {"id": net.labels[k], "anchor": bool(net.anchors[k])}
    hidden = hide_truth and not net.anchors[k]
    nd["position"] = None if hidden or np.isnan(net.positions[k]).any() else net.positions[k].tolist()
    nd["sensor"] = net.sensors[k]
    if net.knows_z[k]:
        nd["knows_z"] = True
    if net.knows_gravity[k]:
        nd["knows_gravity"] = True
    if not hide_truth:
        nd["frame"] = net.frames[k].tolist()
    if problem.initial is not None and np.isfinite(problem.initial[k]).all():
        nd["initial"] = problem.initial[k].tolist()
    return nd


def problem_to_dict(problem: Problem, *, include_measurements: bool = True, hide_truth: bool = False) -> dict:
    """The JSON object of a problem (inverse of :func:`problem_from_dict`).

    With ``hide_truth`` the file looks like real data: free-node positions
    are null and no frames are written (nobody knows them), while anchors,
    records and everything else stay; :func:`truth_to_dict` gives what was
    left out.  Such a file needs measurement records (nothing can be
    simulated from it), so ``include_measurements`` must hold.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> from optloc.measurements import simulate
    >>> net = random_network(10, seed=0, localizable=False)
    >>> d = problem_to_dict(Problem(net, simulate(net, seed=1)), hide_truth=True)
    >>> all((n["position"] is None) != n["anchor"] for n in d["nodes"]), "frame" in d["nodes"][0]
    (True, False)
    """
    net = problem.network
    if hide_truth and (not include_measurements or problem.measurements is None):
        raise InputError("hide_truth: the file needs its measurement records (nothing can be simulated "
                         "without the positions); simulate them first")
    nodes = [_node_dict(problem, k, hide_truth) for k in range(net.n)]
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


TRUTH_FORMAT = "optloc-truth"


def truth_to_dict(network: Network) -> dict:
    """The truth a real-data file leaves out (:func:`problem_to_dict` with ``hide_truth``): every node's
    position and frame, keyed by its id as text (ids are unique as text).

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> net = random_network(5, seed=0, localizable=False)
    >>> t = truth_to_dict(net)
    >>> t["format"], len(t["positions"]), np.allclose(truth_from_dict(t, net)[0], net.positions)
    ('optloc-truth', 9, True)
    """
    lab = [str(v) for v in network.labels]
    return {"format": TRUTH_FORMAT, "version": VERSION,
            "positions": {k: network.positions[i].tolist() for i, k in enumerate(lab)},
            "frames": {k: network.frames[i].tolist() for i, k in enumerate(lab)}}


def truth_from_dict(data: Mapping, network: Network, *, source: str = "truth") -> tuple[np.ndarray, np.ndarray]:
    """``(positions, frames)`` of ``network``'s nodes from a truth object; nodes it omits get NaN."""
    known_fields(data, ("format", "version", "positions", "frames"), source, required=("format", "positions"),
                 error=ProblemFileError)
    if data["format"] != TRUTH_FORMAT:
        _fail(f"{source}.format", f"expected {TRUTH_FORMAT!r}, got {data['format']!r:.60}")
    pos, frames = np.full((network.n, 3), np.nan), np.full((network.n, 3, 3), np.nan)
    keys = {str(v): i for i, v in enumerate(network.labels)}
    for field_, out, shape in (("positions", pos, (3,)), ("frames", frames, (3, 3))):
        table = data.get(field_) or {}
        if not isinstance(table, Mapping):
            _fail(f"{source}.{field_}", f"expected an object {{id: value}}, got {table!r:.60}")
        for key, value in table.items():
            if key not in keys:
                _fail(f"{source}.{field_}", f"unknown node id {key!r}")
            out[keys[key]] = numbers(value, f"{source}.{field_}[{key!r}]", shape, error=ProblemFileError)
    return pos, frames


def save_problem(problem: Problem, path: str | Path, *, include_measurements: bool = True,
                 hide_truth: bool = False) -> None:
    """Write a problem file (indented JSON); ``hide_truth`` as in :func:`problem_to_dict`."""
    Path(path).write_text(json.dumps(problem_to_dict(problem, include_measurements=include_measurements,
                                                     hide_truth=hide_truth), indent=1) + "\n")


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

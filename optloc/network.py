"""The network model: positions, anchors, graph, sensor kind and frame per node."""

from __future__ import annotations

from collections.abc import Hashable, Iterable, Mapping, Sequence
from types import MappingProxyType

import networkx as nx
import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ._utils.checks import as_float_array, check_finite, check_rotations
from .data_types import AnchorSpec, ArrayLike, Edges, NodeLabel, Positions, Seed
from .exceptions import CollocatedNodesError, InputError
from .geometry import random_rotations

__all__ = ["Network", "SENSOR_KINDS"]

#: The five measurement kinds of fang2020-mixed-measurements eq. (15):
#: R, D, B, A and RoD.  ``None`` marks a node that measures nothing.
SENSOR_KINDS = ("relative_position", "distance", "bearing", "angle", "ratio")

#: Default collocation tolerance, relative to the extent of the network.
COLLOCATION_TOL = 1e-9


class Network:
    """A 3-D sensor network with anchors and per-node local frames.

    Node ``k`` (``0 <= k < n``) carries the label ``labels[k]``; every argument
    that names nodes (edges, anchors, dictionaries) uses labels.  Positions of
    free nodes may be unknown (a NaN row) when the network describes real
    data; anchors always need a position.

    Parameters
    ----------
    positions : array_like, shape (n, 3)
        Node positions in the global frame; NaN rows for unknown free nodes.
    graph : networkx.Graph, networkx.DiGraph or iterable of pairs
        Measurement graph.  Undirected unless a ``DiGraph`` is given or
        ``directed=True``; a directed edge ``(j, i)`` means node ``i``
        measures node ``j`` (``j`` is an in-neighbour of ``i``).
    anchors : iterable of labels or boolean mask of length n
        The anchor nodes.
    sensors : str, sequence or mapping, optional
        Sensor kind per node, one of :data:`SENSOR_KINDS` or ``None``.
    frames : array_like, shape (n, 3, 3), optional
        Local-to-global rotations ``Q_i`` (``e_ij = Q_i e_ij^i``); random
        (uniform on SO(3), from ``seed``) when omitted.
    knows_z : mapping or boolean sequence, optional
        Nodes that know the direction of the global Z axis (they measure the
        angle between Z and each ray, chen2022-angle-tetrahedra section II-B).
    knows_gravity : mapping or boolean sequence, optional
        Nodes that measure the gravity vector in their own frame
        (wu-gravity-relative-position section 4.2).
    tetrahedra : sequence of 4-tuples of labels, optional
        Tetrahedral angle sets ``[z, a, b, c]`` (chen2022 section III-B), the
        Z-aware node first.  Their six edges are added to the graph (both
        directions when the graph is directed).
    labels : sequence of hashable, optional
        Node labels (default ``0..n-1``).
    directed : bool, optional
        Force a directed graph for an edge list.
    seed : None, int or numpy.random.Generator
        Seed for the random frames.
    collocation_tol : float
        Two known positions closer than ``collocation_tol`` times the network
        extent are collocated, which is an error.

    Examples
    --------
    >>> net = Network(np.eye(3), [(0, 1), (1, 2)], anchors=[0], sensors="distance", seed=1)
    >>> net.n, net.free.tolist(), net.neighbors(1).tolist()
    (3, [1, 2], [0, 2])
    """

    def __init__(
        self,
        positions: Positions,
        graph: nx.Graph | Edges,
        *,
        anchors: AnchorSpec,
        sensors: str | Sequence[str | None] | None = None,
        frames: ArrayLike | None = None,
        knows_z: ArrayLike | None = None,
        knows_gravity: ArrayLike | None = None,
        tetrahedra: ArrayLike | None = None,
        labels: Sequence[Hashable] | None = None,
        directed: bool | None = None,
        seed: Seed = None,
        collocation_tol: float = COLLOCATION_TOL,
    ) -> None:
        pos = as_float_array(positions, "positions", (-1, 3))
        n = pos.shape[0]
        self.labels: list = list(range(n)) if labels is None else list(labels)
        if len(self.labels) != n:
            raise InputError(f"labels: expected {n} labels, got {len(self.labels)}")
        self._index = {lab: k for k, lab in enumerate(self.labels)}
        if len(self._index) != n:
            raise InputError("labels: expected unique node ids, got duplicates")
        check_finite(pos, "positions", self.labels, allow_nan_rows=True)
        self.positions = pos
        self.positions.flags.writeable = False

        self.anchors = self._node_mask(anchors, "anchors")
        unknown_anchor = np.flatnonzero(self.anchors & np.isnan(pos).any(axis=1))
        if unknown_anchor.size:
            raise InputError(f"anchor {self.labels[unknown_anchor[0]]!r} has no position")

        if isinstance(graph, nx.Graph):
            self.directed = graph.is_directed() if directed is None else bool(directed)
            extra = [v for v in graph.nodes if v not in self._index]
            if extra:
                raise InputError(f"graph: unknown node id {extra[0]!r}")
            pairs = list(graph.edges())
        else:
            self.directed = bool(directed)
            pairs = list(graph)
        self.knows_z = np.array([bool(v) for v in self._per_node(knows_z, "knows_z", False)])
        self.knows_gravity = np.array([bool(v) for v in self._per_node(knows_gravity, "knows_gravity", False)])
        self.tetrahedra = self._tetrahedra(tetrahedra)
        self.edges = self._edge_array(pairs + self._tetra_pairs())
        self.sensors = self._per_node(sensors, "sensors", None)
        for k, s in enumerate(self.sensors):
            if s is not None and s not in SENSOR_KINDS:
                raise InputError(
                    f"sensor of node {self.labels[k]!r}: expected one of {list(SENSOR_KINDS)} or None, got {s!r}"
                )
        if frames is None:
            self.frames = random_rotations(n, seed)
        else:
            self.frames = as_float_array(frames, "frames", (n, 3, 3)).copy()
            check_finite(self.frames.reshape(n, 9), "frames", self.labels)
            check_rotations(self.frames, self.labels)
        self._check_collocated(collocation_tol)
        self._adj: sp.csr_matrix | None = None
        self._graph: nx.Graph | None = None

    # ------------------------------------------------------------ validation
    @property
    def label_index(self) -> Mapping:
        """Read-only ``{label: index}``."""
        return MappingProxyType(self._index)

    def index(self, label: NodeLabel) -> int:
        """Index of the node with ``label``; :class:`InputError` if unknown."""
        try:
            return self._index[label]
        except (KeyError, TypeError):
            raise InputError(f"unknown node id {label!r}") from None

    def _node_mask(self, nodes, name: str) -> np.ndarray:
        n = len(self.labels)
        arr = np.asarray(nodes if not isinstance(nodes, set) else sorted(nodes, key=str))
        if arr.dtype == bool and arr.shape == (n,):
            return arr.copy()
        mask = np.zeros(n, dtype=bool)
        for lab in (arr.tolist() if arr.ndim else [arr.item()]):
            mask[self.index(lab)] = True
        return mask

    def _edge_array(self, pairs) -> np.ndarray:
        out = np.empty((len(pairs), 2), dtype=np.int64)
        for k, pair in enumerate(pairs):
            if len(pair) < 2:
                raise InputError(f"edge {k}: expected a pair of node ids, got {pair!r}")
            a, b = self.index(pair[0]), self.index(pair[1])
            if a == b:
                raise InputError(f"edge {k}: self-loop at node {pair[0]!r}")
            out[k] = a, b
        if not self.directed:
            out.sort(axis=1)
        return np.unique(out, axis=0) if len(out) else out

    def _tetrahedra(self, tetrahedra) -> np.ndarray:
        """Validate the tetrahedra: four distinct known nodes, the first Z-aware."""
        items = [] if tetrahedra is None else list(tetrahedra)
        out = np.empty((len(items), 4), dtype=np.int64)
        for k, tet in enumerate(items):
            where = f"tetrahedra[{k}]"
            if isinstance(tet, (str, bytes)) or not hasattr(tet, "__len__") or len(tet) != 4:
                raise InputError(f"{where}: expected four node ids [z, a, b, c], got {tet!r:.60}")
            try:
                out[k] = [self.index(v) for v in tet]
            except InputError as exc:
                raise InputError(f"{where}: {exc}") from None
            if len(set(out[k].tolist())) != 4:
                raise InputError(f"{where}: expected four distinct nodes, got {list(tet)!r}")
            if not self.knows_z[out[k, 0]]:
                aware = [self.labels[v] for v in out[k, 1:] if self.knows_z[v]]
                hint = f"node {aware[0]!r} does: put it first" if aware else "no node of it does"
                raise InputError(
                    f"{where}: the first node {tet[0]!r} must be the Z-aware vertex, but it does not know "
                    f"the global Z axis (knows_z); {hint}"
                )
        return out

    def _tetra_pairs(self) -> list:
        if not len(self.tetrahedra):
            return []
        a, b = np.triu_indices(4, 1)
        pairs = np.stack([self.tetrahedra[:, a], self.tetrahedra[:, b]], -1).reshape(-1, 2)
        if self.directed:
            pairs = np.concatenate([pairs, pairs[:, ::-1]])
        lab = self.labels
        return [(lab[i], lab[j]) for i, j in pairs.tolist()]

    def _per_node(self, value, name: str, default) -> list:
        n = len(self.labels)
        if value is None:
            return [default] * n
        if isinstance(value, (str, bool, np.bool_)):
            return [value] * n
        if isinstance(value, Mapping):
            out = [default] * n
            for lab, v in value.items():
                out[self.index(lab)] = v
            return out
        vals = list(value)
        if len(vals) != n:
            raise InputError(f"{name}: expected {n} entries, got {len(vals)}")
        return vals

    def _check_collocated(self, tol: float) -> None:
        known = np.flatnonzero(~np.isnan(self.positions).any(axis=1))
        if known.size < 2:
            return
        p = self.positions[known]
        extent = float(np.ptp(p, axis=0).max())
        pairs = cKDTree(p).query_pairs(max(tol * extent, np.finfo(float).tiny), output_type="ndarray")
        if len(pairs):
            a, b = known[pairs[0]]
            raise CollocatedNodesError(
                f"nodes {self.labels[a]!r} and {self.labels[b]!r} are collocated "
                f"(distance {np.linalg.norm(self.positions[a] - self.positions[b]):.3g})",
                nodes=[self.labels[a], self.labels[b]],
            )

    # ------------------------------------------------------------ properties
    @property
    def n(self) -> int:
        """Number of nodes."""
        return len(self.labels)

    @property
    def free(self) -> np.ndarray:
        """Indices of the free nodes, increasing."""
        return np.flatnonzero(~self.anchors)

    @property
    def anchor_indices(self) -> np.ndarray:
        """Indices of the anchor nodes, increasing."""
        return np.flatnonzero(self.anchors)

    @property
    def adjacency(self) -> sp.csr_matrix:
        """Sparse ``(n, n)`` adjacency; row ``i`` lists the nodes ``i`` measures."""
        if self._adj is None:
            n = self.n
            src, dst = self.edges[:, 0], self.edges[:, 1]
            if self.directed:  # edge (j, i): i measures j, so row i holds j
                rows, cols = dst, src
            else:
                rows, cols = np.concatenate([src, dst]), np.concatenate([dst, src])
            adj = sp.csr_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n, n))
            adj.sum_duplicates()
            adj.sort_indices()
            self._adj = adj
        return self._adj

    def neighbors(self, i: int) -> np.ndarray:
        """Indices of the nodes node ``i`` measures (in-neighbours if directed)."""
        a = self.adjacency
        return a.indices[a.indptr[i] : a.indptr[i + 1]]

    def degree(self) -> np.ndarray:
        """Number of measured neighbours per node."""
        return np.diff(self.adjacency.indptr)

    @property
    def graph(self) -> nx.Graph:
        """The measurement graph as networkx (nodes are indices, with attributes)."""
        if self._graph is None:
            g = nx.DiGraph() if self.directed else nx.Graph()
            for k in range(self.n):
                g.add_node(
                    k,
                    label=self.labels[k],
                    anchor=bool(self.anchors[k]),
                    sensor=self.sensors[k],
                    knows_z=bool(self.knows_z[k]),
                    knows_gravity=bool(self.knows_gravity[k]),
                )
            g.add_edges_from(map(tuple, self.edges.tolist()))
            self._graph = g
        return self._graph

    def has_positions(self, nodes: Iterable[int] | None = None) -> bool:
        """True when every node in ``nodes`` (default: all) has a known position."""
        idx = np.arange(self.n) if nodes is None else np.asarray(list(nodes), dtype=int)
        return bool(np.isfinite(self.positions[idx]).all())

    def transformed(self, matrix: ArrayLike | None = None, translation: ArrayLike | None = None) -> Network:
        """Copy with positions ``p -> A p + t``; frames turn with the rotation factor of ``A``

        (so a similarity leaves every local measurement unchanged)."""
        a = np.eye(3) if matrix is None else np.asarray(matrix, float)
        t = np.zeros(3) if translation is None else np.asarray(translation, float)
        u, s, vt = np.linalg.svd(a)
        rot = u @ vt if np.linalg.det(u @ vt) > 0 else None
        frames = self.frames if rot is None else np.einsum("ij,njk->nik", rot, self.frames)
        lab = self.labels
        return Network(
            self.positions @ a.T + t,
            [(lab[i], lab[j]) for i, j in self.edges.tolist()],
            anchors=self.anchors,
            sensors=self.sensors,
            frames=frames,
            knows_z=self.knows_z,
            knows_gravity=self.knows_gravity,
            tetrahedra=[[lab[v] for v in t] for t in self.tetrahedra.tolist()],
            labels=lab,
            directed=self.directed,
        )

    def __repr__(self) -> str:
        kind = "directed" if self.directed else "undirected"
        return f"Network(n={self.n}, anchors={int(self.anchors.sum())}, edges={len(self.edges)}, {kind})"

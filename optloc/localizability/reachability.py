"""wu-gravity-relative-position: NS-1, NS-2 (2-reachability) and ``H`` nonsingular.

Theorem 1 of the paper (after Lin, Fu, Diao 2015): a generic network is
self-localizable iff (NS-1) there are at least two anchors and (NS-2) every
free node is 2-reachable from the anchors: it stays reachable from the anchor
set after the removal of any one other node, along the measurement direction
(edge ``(j, i)``: ``i`` measures ``j``, so information flows ``j -> i``).
With a super-source joined to every anchor, a node is 2-reachable exactly
when its immediate dominator is the super-source (no single other node lies
on every path to it), which ``networkx.immediate_dominators`` computes in
near-linear time.

``H`` (the free block of the complex Laplacian of the xy weights) and
``H^z`` (of the z weights) are tested for full column rank from the
constraints with sources ``"gravity_xy"`` (blocks ``[[a, -b, 0], [b, a, 0]]``,
the real form of ``a + ib``) and ``"gravity_z"`` (blocks ``[0, 0, w_z]``).
"""

from __future__ import annotations

import networkx as nx
import numpy as np

from ..data_types import AnchorSpec
from ..linalg.nullspace import psd_null
from ..linalg.tolerances import RANK_RTOL
from ..system import AnchoredSystem, ConstraintSystem
from .report import TestResult

__all__ = ["two_reachable", "gravity_graph", "ns1_test", "ns2_test", "h_test", "GRAVITY_XY", "GRAVITY_Z"]

GRAVITY_XY = "gravity_xy"
GRAVITY_Z = "gravity_z"
REF = "wu-gravity-relative-position Theorem 1"
_SOURCE = ("optloc", "super-source")


def two_reachable(graph: nx.Graph, anchors: AnchorSpec) -> dict:
    """Node -> True when it is 2-reachable from the anchor set (NS-2).

    ``graph`` is directed along the measurement direction (``DiGraph``) or
    undirected; anchors map to True.

    Examples
    --------
    >>> g = nx.DiGraph([(0, 2), (1, 2), (2, 3), (1, 3), (3, 4)])
    >>> r = two_reachable(g, [0, 1])
    >>> [r[v] for v in (2, 3, 4)]
    [True, True, False]
    """
    anchors = set(anchors)
    g = nx.DiGraph(graph) if graph.is_directed() else nx.DiGraph(nx.to_directed(graph))
    g.add_node(_SOURCE)
    g.add_edges_from((_SOURCE, a) for a in anchors if a in g)
    idom = nx.immediate_dominators(g, _SOURCE)
    out = {}
    for v in graph.nodes:
        out[v] = v in anchors or (v in idom and idom[v] == _SOURCE)
    return out


def gravity_graph(system: ConstraintSystem) -> nx.DiGraph:
    """Measurement graph of the gravity constraints: ``j -> i`` for each in-neighbour ``j`` of ``i``.

    The measuring node ``i`` is the constraint's owner, or its first node when
    it has no owner.
    """
    g = nx.DiGraph()
    g.add_nodes_from(range(system.n))
    for b in system.batches:
        if not b.source.startswith("gravity"):
            continue
        own = np.where(b.owner >= 0, b.owner, b.nodes[:, 0])
        for row, i in zip(b.nodes.tolist(), own.tolist()):
            g.add_edges_from((j, i) for j in row if j != i)
    return g


def ns1_test(anchors: AnchorSpec) -> TestResult:
    """NS-1: at least two anchors."""
    n_a = int(np.count_nonzero(anchors)) if np.asarray(anchors).dtype == bool else len(anchors)
    return TestResult("wu_ns1", n_a >= 2, {"anchors": n_a}, REF + " (NS-1)",
                      "" if n_a >= 2 else "fewer than two anchors")


def ns2_test(graph: nx.Graph, anchors: AnchorSpec, labels: list | None = None) -> TestResult:
    """NS-2: every free node 2-reachable from the anchors (along the measurement direction)."""
    a = np.asarray(anchors)
    anc = np.flatnonzero(a).tolist() if a.dtype == bool else list(anchors)
    r = two_reachable(graph, anc)
    bad = [v for v, ok in r.items() if not ok]
    lab = [labels[v] for v in bad] if labels is not None else bad
    return TestResult("wu_ns2", not bad, {"not_2_reachable": len(bad), "directed": graph.is_directed()},
                      REF + " (NS-2)", "" if not bad else "free nodes not 2-reachable from the anchors", lab)


def h_test(anchored: AnchoredSystem, *, rank_tolerance: float = RANK_RTOL) -> TestResult:
    """``H`` (xy) and ``H^z`` of full column rank over the free nodes.

    References
    ----------
    wu-gravity-relative-position Theorem 1, Remark 2.
    """
    name = "wu_H"
    system, free = anchored.system, anchored.free
    figs: dict = {}
    ok_all, seen = True, False
    for src, axes, label in ((GRAVITY_XY, (0, 1), "H"), (GRAVITY_Z, (2,), "H_z")):
        bs = [b for b in system.batches if b.source.startswith(src)]
        if not bs:
            continue
        seen = True
        r = ConstraintSystem(bs, system.n, dedupe=False).R
        cols = (3 * free[:, None] + np.array(axes)[None, :]).ravel()
        h = r[:, cols]
        h = h[np.diff(h.tocsr().indptr) > 0]
        v, _ = psd_null((h.T @ h).tocsc(), rank_tolerance=rank_tolerance)
        figs[f"{label}_rank"] = int(len(cols) - v.shape[1])
        figs[f"{label}_columns"] = int(len(cols))
        ok_all &= v.shape[1] == 0
    if not seen:
        return TestResult(name, None, {}, REF, "no gravity constraints")
    return TestResult(name, ok_all, figs, REF + ", Remark 2",
                      "" if ok_all else "H or H^z singular: some xy or z coordinates are not fixed")

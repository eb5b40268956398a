"""The papers' standing assumptions, each naming the nodes at fault.

* fang2020-mixed-measurements Assumption 1: no two nodes collocated; each
  anchor has two anchor neighbours ``j, k`` with ``i, j, k`` mutual
  neighbours; each free node has four neighbours ``j, k, h, l`` with
  ``i, j, k, h, l`` mutual neighbours and not colinear.
* fang2020-technical-details Assumptions 2 and 3 (relaxed, coplanar
  constraints): each anchor has two anchor neighbours, each free node three
  neighbours (Assumption 3: the free node and its neighbours not colinear).
* chen2022-angle-tetrahedra Problem 1: at least two anchors, and every
  tetrahedron has a node that knows the global Z axis.
* degree conditions: fang2020 (four neighbours per free node, three with
  the coplanar relaxation), chen2022 (three), wu (two in-neighbours).

Assumptions are sufficient conditions of the constructions; the verdict
never depends on them.
"""

from __future__ import annotations

import networkx as nx
import numpy as np

from .._utils.cliques import adjacency_sets, neighbourhood_cliques
from ..network import Network
from ..system import ConstraintSystem
from .report import TestResult
from .theorems import SPAN_TOL

__all__ = ["fang2020_assumption1", "fang2020_assumption2", "fang2020_assumption3", "chen2022_problem1",
           "degree_conditions", "all_assumptions"]

_F1 = "fang2020-mixed-measurements Assumption 1"
_F23 = "fang2020-technical-details Assumption {}"


def _undirected(network) -> nx.Graph:
    g = nx.Graph()
    g.add_nodes_from(range(network.n))
    g.add_edges_from(map(tuple, network.edges.tolist()))
    return g


def _colinear(points: np.ndarray) -> bool | None:
    if not np.isfinite(points).all():
        return None
    d = points[1:] - points[0]
    s = np.linalg.svd(d, compute_uv=False)
    return bool(s.size < 2 or s[1] <= SPAN_TOL * max(s[0], 1e-300))


def _anchor_fault(g: nx.Graph, network, mutual: bool) -> list:
    anchors = set(network.anchor_indices.tolist())
    bad = []
    for a in sorted(anchors):
        nb = [v for v in g[a] if v in anchors]
        if mutual:
            ok = any(g.has_edge(u, v) for i, u in enumerate(nb) for v in nb[i + 1:])
        else:
            ok = len(nb) >= 2
        if not ok:
            bad.append(a)
    return bad


def fang2020_assumption1(network: Network) -> TestResult:
    """Assumption 1 of fang2020, literally (mutual neighbours; positions for colinearity).

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> fang2020_assumption1(random_network(20, seed=0)).passed
    False
    """
    g = _undirected(network)
    bad_anchor = _anchor_fault(g, network, mutual=True)
    bad_free, unknown = [], 0
    pos = network.positions
    adj = adjacency_sets(network)
    for i in network.free.tolist():
        ok = False
        for clique in neighbourhood_cliques(adj, sorted(adj[i])):
            if len(clique) >= 4:
                col = _colinear(pos[[i] + clique])
                if col is None:
                    unknown += 1
                    ok = True  # cannot check without positions; do not blame the node
                    break
                if not col:
                    ok = True
                    break
        if not ok:
            bad_free.append(i)
    bad = bad_anchor + bad_free
    lab = network.labels
    note = ("" if not bad else f"{len(bad_anchor)} anchor(s) without an anchor triangle, {len(bad_free)} "
            "free node(s) without four mutually adjacent non-colinear neighbours")
    return TestResult("fang2020_assumption1", not bad,
                      {"anchors_at_fault": len(bad_anchor), "free_at_fault": len(bad_free),
                       "colinearity_unchecked": unknown}, _F1, note, [lab[v] for v in bad])


def _relaxed(network, colinear: bool, number: int) -> TestResult:
    g = _undirected(network)
    bad_anchor = _anchor_fault(g, network, mutual=False)
    bad_free = []
    pos = network.positions
    for i in network.free.tolist():
        nb = list(g[i])
        if len(nb) < 3 or (colinear and _colinear(pos[[i] + nb]) is True):
            bad_free.append(i)
    bad = bad_anchor + bad_free
    return TestResult(f"fang2020_assumption{number}", not bad,
                      {"anchors_at_fault": len(bad_anchor), "free_at_fault": len(bad_free)},
                      _F23.format(number), "" if not bad else "anchors with fewer than two anchor neighbours or "
                      "free nodes with fewer than three neighbours" + (" or colinear with them" if colinear else ""),
                      [network.labels[v] for v in bad])


def fang2020_assumption2(network: Network) -> TestResult:
    """Assumption 2 of the technical details (two anchor neighbours per anchor, three neighbours per free node)."""
    return _relaxed(network, False, 2)


def fang2020_assumption3(network: Network) -> TestResult:
    """Assumption 3 of the technical details (Assumption 2, and no free node colinear with its neighbours)."""
    return _relaxed(network, True, 3)


def chen2022_problem1(network: Network, system: ConstraintSystem) -> TestResult:
    """Problem 1 of chen2022: ``n_a >= 2`` and a Z-aware node in every tetrahedron."""
    tet = [b for b in system.batches if b.source.startswith("tetrahedral")]
    ref = "chen2022-angle-tetrahedra Problem 1"
    if not tet:
        return TestResult("chen2022_problem1", None, {}, ref, "no tetrahedral constraints")
    kz = np.asarray(network.knows_z, bool)
    nodes = np.concatenate([b.nodes for b in tet])
    blind = ~kz[nodes].any(axis=1)
    n_a = int(network.anchors.sum())
    bad = sorted(set(nodes[blind].ravel().tolist()))
    ok = n_a >= 2 and not blind.any()
    note = "" if ok else (f"{int(blind.sum())} tetrahedra without a Z-aware node" +
                          ("; fewer than two anchors" if n_a < 2 else ""))
    return TestResult("chen2022_problem1", ok, {"anchors": n_a, "tetrahedra": int(nodes.shape[0]),
                                                "without_z_node": int(blind.sum())}, ref, note,
                      [network.labels[v] for v in bad])


def degree_conditions(network: Network, system: ConstraintSystem | None = None) -> TestResult:
    """Free nodes below the degree their constraint kinds need.

    fang2020 displacement constraints need four neighbours (three with the
    coplanar relaxation), chen2022 tetrahedra three, wu gravity constraints two
    in-neighbours; a node is at fault below the smallest requirement among the
    kinds present in ``system`` (all displacement when no system is given).
    """
    deg = network.degree()[network.free]
    need = []
    if system is None or any(b.is_scalar for b in system.batches):
        need.append(4)
    if system is not None and any(b.source.startswith("tetrahedral") for b in system.batches):
        need.append(3)
    if system is not None and any(b.source.startswith("gravity") for b in system.batches):
        need.append(2)
    req = min(need) if need else 4
    figs = {"min_degree": int(deg.min()) if deg.size else 0, "required": req,
            "below_4_fang2020": int((deg < 4).sum()), "below_3_chen2022": int((deg < 3).sum()),
            "below_2_wu": int((deg < 2).sum())}
    bad = network.free[deg < req]
    return TestResult("degree_conditions", not bad.size, figs,
                      "fang2020 Assumption 1; chen2022 Remark 2; wu Theorem 1 (NS-2)",
                      "" if not bad.size else f"free nodes with fewer than {req} measured neighbours",
                      [network.labels[v] for v in bad.tolist()])


def all_assumptions(network: Network, system: ConstraintSystem) -> dict:
    """Every assumption check that applies, keyed by name."""
    out = {}
    if system.is_scalar or any(b.is_scalar for b in system.batches):
        for f in (fang2020_assumption1, fang2020_assumption2, fang2020_assumption3):
            r = f(network)
            out[r.name] = r
    r = chen2022_problem1(network, system)
    if r.passed is not None:
        out[r.name] = r
    r = degree_conditions(network, system)
    out[r.name] = r
    return out

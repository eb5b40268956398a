"""Graph-only (generic) localizability from random realizations.

Given only a graph, the sensor kind of each node and the anchors, the
localizability of a *generic* realization is decided by checking a few random
ones (positions uniform in a cube, frames uniform on SO(3), noise-free
measurements, the package's displacement builder).  Generic properties hold
for almost every realization, so the realizations should agree; their
agreement is reported, and a node is generically unlocalizable when every
realization says so.  Special geometry is exactly what this test ignores:
fang2020 Fig. 4 is localizable through coplanar and colinear neighbourhoods,
a generic realization of its graph is not.

Constraints come from measurements only (the displacement builder of
:func:`~optloc.constraints.displacement_constraints`); constraints given
directly in a problem have no graph-only meaning and are not used.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import networkx as nx
import numpy as np

from .._utils.checks import as_seed_rng
from ..constraints.assemble import run_builders
from ..data_types import AnchorSpec, ArrayLike, Seed
from ..exceptions import InputError
from ..geometry import random_rotations
from ..measurements import simulate
from ..network import Network
from ..system import ConstraintSystem
from .report import VERDICT_NO, VERDICT_YES
from .structural import placement_verdict

__all__ = ["generic_localizability", "GenericReport"]


@dataclass
class GenericReport:
    """Verdicts of several random placements of one graph (:func:`~optloc.localizability.placement_verdict`).

    Attributes
    ----------
    localizable : bool
        Every placement is localizable by its constraints.
    agreement : float
        Fraction of placements that share the majority verdict.
    verdicts : list of bool
        One per placement.
    unlocalizable_nodes : list
        Free nodes unlocalizable in some placement.
    varying_nodes : list
        Free nodes whose verdict differs between placements.
    ranks : list of int
        ``rank R_f`` per placement.
    expected_rank : int
        ``3 n_f``.
    anchors_placed : bool
        The anchors had no known positions and were placed at random too
        (the verdict is then about the graph with anchors in general position).
    """

    localizable: bool
    agreement: float
    verdicts: list
    unlocalizable_nodes: list
    varying_nodes: list
    ranks: list = field(default_factory=list)
    expected_rank: int = 0
    anchors_placed: bool = False

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {"localizable": self.localizable, "agreement": self.agreement, "verdicts": self.verdicts,
                "unlocalizable_nodes": self.unlocalizable_nodes, "varying_nodes": self.varying_nodes,
                "ranks": self.ranks, "expected_rank": self.expected_rank, "anchors_placed": self.anchors_placed}

    def __str__(self) -> str:
        word = VERDICT_YES if self.localizable else VERDICT_NO
        s = (f"generically {word} ({sum(self.verdicts)} of {len(self.verdicts)} placements localizable, "
             f"agreement {self.agreement:.0%})")
        if self.anchors_placed:
            s += "\n  anchors without known positions were placed at random"
        if self.unlocalizable_nodes:
            s += f"\n  unlocalizable: {self.unlocalizable_nodes}"
        if self.varying_nodes:
            s += f"\n  verdict varies between placements: {self.varying_nodes}"
        return s


def generic_localizability(network_or_graph: Network | nx.Graph, sensors: str | list | None = None,
                           anchors: AnchorSpec | None = None, *, realizations: int = 5, seed: Seed = None,
                           knows_z: ArrayLike | None = None, size: float = 100.0, mode: str = "nullspace"
                           ) -> GenericReport:
    """Localizability of generic placements of a graph with sensor kinds and anchors.

    The records are those a noise-free simulation of the graph makes (every
    sensor kind's measurements, Z angles, ray-plane angles of the network's
    tetrahedra, gravity); every builder that applies runs
    (:func:`~optloc.constraints.run_builders`), and the exact rank test is
    taken at ``realizations`` random placements
    (:func:`~optloc.localizability.placement_verdict`).  Anchors stay at their
    positions when a network gives them; otherwise they are placed at random
    too, and the report says so.

    Parameters
    ----------
    network_or_graph : Network, networkx.Graph or networkx.DiGraph
        A network (its graph, sensors, anchors, Z and gravity knowledge and
        tetrahedra are the defaults; the free nodes' positions are ignored)
        or a graph keyed by labels.
    sensors : str, sequence or mapping, optional
        Sensor kind per node (see :class:`~optloc.network.Network`).
    anchors : iterable of labels or boolean mask
        The anchors (required with a plain graph).
    realizations : int
        Number of random placements.
    seed : None, int or numpy.random.Generator
        Source of positions and frames.
    knows_z : mapping or sequence, optional
        Nodes that know the global Z axis.
    size : float
        Edge of the cube positions are drawn from when none are known.
    mode : {"nullspace", "combinations"}
        Enumeration of the displacement builder.

    Returns
    -------
    GenericReport

    Examples
    --------
    >>> g = nx.complete_graph(6)
    >>> rep = generic_localizability(g, "relative_position", [0, 1, 2, 3], realizations=3, seed=0)
    >>> rep.localizable, rep.agreement, rep.anchors_placed
    (True, 1.0, True)
    """
    if not isinstance(realizations, int) or realizations < 1:
        raise InputError(f"realizations: expected an integer >= 1, got {realizations!r}")
    rng = as_seed_rng(seed)
    extra: dict = {}
    if isinstance(network_or_graph, Network):
        base = network_or_graph
        labels, pairs, directed = base.labels, [(base.labels[a], base.labels[b]) for a, b in base.edges.tolist()], \
            base.directed
        sensors = base.sensors if sensors is None else sensors
        anchors = base.anchors if anchors is None else anchors
        knows_z = base.knows_z if knows_z is None else knows_z
        extra = {"knows_gravity": base.knows_gravity,
                 "tetrahedra": [[base.labels[i] for i in t] for t in base.tetrahedra.tolist()]}
        known = base.positions
    elif isinstance(network_or_graph, nx.Graph):
        labels, pairs, directed = list(network_or_graph.nodes), list(network_or_graph.edges()), \
            network_or_graph.is_directed()
        known = None
    else:
        raise TypeError(f"network_or_graph: expected a Network or a networkx graph, "
                        f"got {type(network_or_graph).__name__}")
    if anchors is None:
        raise InputError("anchors: expected the anchor nodes of the graph, got None")
    n = len(labels)
    pos = rng.uniform(0.0, size, (n, 3))
    frames = random_rotations(n, rng)

    def network(p):
        return Network(p, pairs, anchors=anchors, sensors=sensors, frames=frames, knows_z=knows_z, labels=labels,
                       directed=directed, **extra)

    net = network(pos)
    placed = known is None or not np.isfinite(known[net.anchors]).all()
    if not placed:
        pos = pos.copy()  # Network froze the array it was given
        pos[net.anchors] = known[net.anchors]
        net = network(pos)
    meas = simulate(net)
    options = {"displacement": {"mode": mode}}

    def rebuild(m):
        results = run_builders(m, options=options)
        return ConstraintSystem([b for r in results.values() for b in r.batches if b.m], n, labels=labels)

    box = pos if placed else np.where(net.anchors[:, None], pos, np.nan)
    v = placement_verdict(meas, rebuild, box, net.anchors, draws=realizations, seed=rng)
    per_draw = [nu == 0 for nu in v.nullities]
    major = sum(per_draw) * 2 >= len(per_draw)
    expected = 3 * int((~net.anchors).sum())
    return GenericReport(
        localizable=v.all_localizable, agreement=sum(x == major for x in per_draw) / len(per_draw),
        verdicts=per_draw, unlocalizable_nodes=list(v.unlocalizable_nodes), varying_nodes=list(v.varying_nodes),
        ranks=[expected - nu for nu in v.nullities], expected_rank=expected, anchors_placed=placed)

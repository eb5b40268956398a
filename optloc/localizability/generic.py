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

from .._utils.checks import as_seed_rng
from ..constraints.displacement import displacement_constraints
from ..data_types import AnchorSpec, ArrayLike, Seed
from ..exceptions import InputError
from ..geometry import random_rotations
from ..measurements import simulate
from ..network import Network
from ..system import ConstraintSystem
from .report import VERDICT_NO, VERDICT_YES
from .verdicts import check_localizability

__all__ = ["generic_localizability", "GenericReport"]


@dataclass
class GenericReport:
    """Verdicts of several random realizations of one graph.

    Attributes
    ----------
    localizable : bool
        Every realization is localizable by its constraints.
    agreement : float
        Fraction of realizations that share the majority verdict.
    verdicts : list of bool
        One per realization.
    unlocalizable_nodes : list
        Free nodes unlocalizable in every realization (generically unlocalizable).
    varying_nodes : list
        Free nodes whose verdict differs between realizations.
    reports : list of LocalizabilityReport
        One per realization.
    """

    localizable: bool
    agreement: float
    verdicts: list
    unlocalizable_nodes: list
    varying_nodes: list
    reports: list = field(default_factory=list)

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {"localizable": self.localizable, "agreement": self.agreement, "verdicts": self.verdicts,
                "unlocalizable_nodes": self.unlocalizable_nodes, "varying_nodes": self.varying_nodes,
                "ranks": [r.rank for r in self.reports], "expected_rank": self.reports[0].expected_rank
                if self.reports else 0}

    def __str__(self) -> str:
        word = VERDICT_YES if self.localizable else VERDICT_NO
        s = (f"generically {word} ({sum(self.verdicts)} of {len(self.verdicts)} realizations localizable, "
             f"agreement {self.agreement:.0%})")
        if self.unlocalizable_nodes:
            s += f"\n  unlocalizable in every realization: {self.unlocalizable_nodes}"
        if self.varying_nodes:
            s += f"\n  verdict varies between realizations: {self.varying_nodes}"
        return s


def generic_localizability(network_or_graph: Network | nx.Graph, sensors: str | list | None = None,
                           anchors: AnchorSpec | None = None, *, realizations: int = 5, seed: Seed = None,
                           knows_z: ArrayLike | None = None, size: float = 100.0, mode: str = "nullspace"
                           ) -> GenericReport:
    """Localizability of generic realizations of a graph with sensor kinds and anchors.

    Parameters
    ----------
    network_or_graph : Network, networkx.Graph or networkx.DiGraph
        A network (its graph, sensors, anchors and Z knowledge are the
        defaults; its positions are ignored) or a graph keyed by labels.
    sensors : str, sequence or mapping, optional
        Sensor kind per node (see :class:`~optloc.network.Network`).
    anchors : iterable of labels or boolean mask
        The anchors (required with a plain graph).
    realizations : int
        Number of random realizations.
    seed : None, int or numpy.random.Generator
        Source of positions and frames.
    knows_z : mapping or sequence, optional
        Nodes that know the global Z axis.
    size : float
        Edge of the cube positions are drawn from.
    mode : {"nullspace", "combinations"}
        Enumeration of the displacement builder.

    Returns
    -------
    GenericReport

    Examples
    --------
    >>> g = nx.complete_graph(6)
    >>> rep = generic_localizability(g, "relative_position", [0, 1, 2, 3], realizations=3, seed=0)
    >>> rep.localizable, rep.agreement
    (True, 1.0)
    """
    if not isinstance(realizations, int) or realizations < 1:
        raise InputError(f"realizations: expected an integer >= 1, got {realizations!r}")
    rng = as_seed_rng(seed)
    if isinstance(network_or_graph, Network):
        net = network_or_graph
        labels, pairs, directed = net.labels, [(net.labels[a], net.labels[b]) for a, b in net.edges.tolist()], \
            net.directed
        sensors = net.sensors if sensors is None else sensors
        anchors = net.anchors if anchors is None else anchors
        knows_z = net.knows_z if knows_z is None else knows_z
    elif isinstance(network_or_graph, nx.Graph):
        labels, pairs, directed = list(network_or_graph.nodes), list(network_or_graph.edges()), \
            network_or_graph.is_directed()
    else:
        raise TypeError(f"network_or_graph: expected a Network or a networkx graph, "
                        f"got {type(network_or_graph).__name__}")
    if anchors is None:
        raise InputError("anchors: expected the anchor nodes of the graph, got None")
    n = len(labels)
    reports = []
    for _ in range(realizations):
        pos = rng.uniform(0.0, size, (n, 3))
        net = Network(pos, pairs, anchors=anchors, sensors=sensors, frames=random_rotations(n, rng),
                      knows_z=knows_z, labels=labels, directed=directed)
        meas = simulate(net, seed=rng)
        batches = displacement_constraints(meas, mode=mode).batches if len(meas) else []
        system = ConstraintSystem(batches, n, labels=labels)
        reports.append(check_localizability(system.anchored(net.anchors), positions=pos, tests=("rank",), network=net))
    verdicts = [r.localizable for r in reports]
    major = sum(verdicts) * 2 >= len(verdicts)
    sets = [set(r.unlocalizable_nodes) for r in reports]
    always = set.intersection(*sets)
    ever = set.union(*sets)
    order = {lab: k for k, lab in enumerate(labels)}
    return GenericReport(
        localizable=all(verdicts), agreement=sum(v == major for v in verdicts) / len(verdicts), verdicts=verdicts,
        unlocalizable_nodes=sorted(always, key=order.get), varying_nodes=sorted(ever - always, key=order.get),
        reports=reports)


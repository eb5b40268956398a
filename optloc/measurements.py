"""Local-frame measurements: records, validation and seeded simulation.

A node measures its neighbours in its own frame ``Sigma_i``; with the
local-to-global rotation ``Q_i`` of fang2020-mixed-measurements eq. (15),
``e_ij = Q_i e_ij^i``.  Measurements are stored per kind as flat arrays so
builders can work on whole batches; the simulator is the only code here that
reads true positions.

Record ids.  Every record has a global id: row ``r`` of table ``kind`` has id
``offsets[kind] + r``, where ``offsets`` runs over :attr:`Measurements.tables`
in order (``offsets[first kind] = 0``, each next kind starts after the
previous table's last row).  That is exactly the position of the record in
:meth:`Measurements.to_records`, and :meth:`Measurements.from_records` builds
the tables in the order of the records it is given (kinds in order of first
appearance, rows in record order), so a saved and reloaded set of
measurements has the same ids.  Constraint builders store these ids as the
provenance of each constraint (:class:`~optloc.constraints.base.ConstraintBatch`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from ._utils.checks import as_float_array, as_seed_rng, check_finite
from ._utils.fields import known_fields, node_id, number, numbers
from .data_types import ArrayLike, Seed
from .exceptions import InputError, MeasurementError
from .network import SENSOR_KINDS, Network

__all__ = ["Measurements", "MeasurementTable", "simulate", "exact_values", "VECTOR_KINDS", "PAIR_KINDS", "EXTRA_KINDS",
           "NOISE_KINDS"]

VECTOR_KINDS = ("relative_position", "bearing")
SCALAR_KINDS = ("distance",)
PAIR_KINDS = ("angle", "ratio")
#: Records that are not a sensor kind of their own: ``z_angle`` (angle between
#: the global Z axis and a ray, at a ``knows_z`` node), ``ray_plane_angle``
#: (arccos of ``b_ij . (b_ik x b_im) / ||b_ik x b_im||``, chen2022 section
#: II-B) and ``gravity`` (the gravity direction in the node's frame, at a
#: ``knows_gravity`` node; wu-gravity-relative-position section 4.2).
EXTRA_KINDS = ("z_angle", "ray_plane_angle", "gravity")
#: Keys accepted in a ``noise`` mapping.
NOISE_KINDS = SENSOR_KINDS + EXTRA_KINDS


@dataclass
class MeasurementTable:
    """All records of one kind, as arrays.

    ``at`` is the measuring node; ``to`` the measured node (``(m,)``) or, for
    angles and ratios, the pair ``(j, k)`` (``(m, 2)``); for ray-plane angles
    ``(ray, k, m)`` (``(m, 3)``); for gravity nothing (``(m, 0)``).  ``value``
    is ``(m, 3)`` for vectors and gravity, ``(m,)`` otherwise; ``sigma`` is per
    record (NaN: not given).  ``source_index`` is the position of each record
    in the ``records`` list it was loaded from (:meth:`Measurements.from_records`),
    -1 for records that were not loaded (simulated, built by hand); None
    given means all -1.
    """

    kind: str
    at: np.ndarray
    to: np.ndarray
    value: np.ndarray
    sigma: np.ndarray
    source_index: np.ndarray | None = None
    _order: np.ndarray | None = field(default=None, repr=False)
    _ptr: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        m = int(np.asarray(self.at).size)
        self.source_index = (np.full(m, -1, np.int64) if self.source_index is None
                             else np.asarray(self.source_index, np.int64).reshape(-1))
        if self.source_index.shape != (m,):
            raise MeasurementError(f"{self.kind}: source_index must have shape ({m},), got {self.source_index.shape}")

    def __len__(self) -> int:
        return int(self.at.size)

    def rows_at(self, i: int, n: int) -> np.ndarray:
        """Row indices of the records measured at node ``i``."""
        if self._ptr is None:
            self._order = np.argsort(self.at, kind="stable")
            self._ptr = np.searchsorted(self.at[self._order], np.arange(n + 1))
        return self._order[self._ptr[i] : self._ptr[i + 1]]


class Measurements:
    """The measurements of a network, grouped by kind.

    Build one with :func:`simulate` or :meth:`from_records`.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> net = random_network(20, seed=0)
    >>> meas = simulate(net, seed=0)
    >>> sorted(meas.kinds) == sorted(set(s for s in net.sensors if s))
    True
    >>> ids = meas.record_ids("angle")  # global record ids (module docstring)
    >>> meas.records_of(ids[:1]) == meas.to_records()[ids[0] : ids[0] + 1]
    True
    """

    def __init__(self, network: Network, tables: Mapping[str, MeasurementTable]) -> None:
        self.network = network
        self.tables = {k: t for k, t in tables.items() if len(t)}
        for t in self.tables.values():
            _validate_table(network, t)
        sizes = [len(t) for t in self.tables.values()]
        self._starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self._cache: dict = {}

    @property
    def kinds(self) -> list[str]:
        """Kinds present."""
        return list(self.tables)

    def __len__(self) -> int:
        return sum(len(t) for t in self.tables.values())

    # ----------------------------------------------------------- record ids
    @property
    def n_records(self) -> int:
        """Number of records (global ids are ``0 .. n_records - 1``)."""
        return int(self._starts[-1])

    @property
    def offsets(self) -> dict:
        """Kind -> global id of the kind's first record (module docstring).

        Examples
        --------
        >>> from optloc.generators import random_network
        >>> meas = simulate(random_network(20, sensors="distance", seed=0), seed=0)
        >>> meas.offsets
        {'distance': 0}
        """
        return {k: int(o) for k, o in zip(self.tables, self._starts[:-1].tolist())}

    def record_ids(self, kind: str) -> np.ndarray:
        """Global ids of the rows of table ``kind`` (empty if the kind is absent).

        Examples
        --------
        >>> from optloc.generators import random_network
        >>> meas = simulate(random_network(20, sensors="distance", seed=0), seed=0)
        >>> bool((meas.record_ids("distance") == np.arange(len(meas))).all()), meas.record_ids("angle").size
        (True, 0)
        """
        if kind not in self.tables:
            return np.empty(0, np.int64)
        return self.offsets[kind] + np.arange(len(self.tables[kind]), dtype=np.int64)

    def locate(self, ids: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Kinds and table rows of global record ids.

        Parameters
        ----------
        ids : array_like of int

        Returns
        -------
        kinds : numpy.ndarray of str
            Kind of each id.
        rows : numpy.ndarray of int
            Row of each id in ``tables[kind]``.

        Raises
        ------
        MeasurementError
            For an id outside ``0 .. n_records - 1``.

        Examples
        --------
        >>> from optloc.generators import random_network
        >>> meas = simulate(random_network(20, sensors="distance", seed=0), seed=0)
        >>> kinds, rows = meas.locate([3])
        >>> kinds.tolist(), rows.tolist()
        (['distance'], [3])
        """
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        if ids.size and (ids.min() < 0 or ids.max() >= self.n_records):
            bad = ids[(ids < 0) | (ids >= self.n_records)][0]
            raise MeasurementError(f"record id {int(bad)} out of range 0..{self.n_records - 1}")
        which = np.searchsorted(self._starts, ids, side="right") - 1
        names = np.array(list(self.tables), dtype=object)
        return (names[which] if ids.size else np.empty(0, object)), ids - self._starts[which]

    def records_of(self, ids: ArrayLike) -> list[dict]:
        """File-style records (as :meth:`to_records` writes them) of global record ids.

        ``records_of(ids)[q] == to_records()[ids[q]]``.

        Examples
        --------
        >>> from optloc.network import Network
        >>> net = Network([[0, 0, 0], [3, 0, 0], [0, 4, 0]], [("a", "b"), ("b", "c"), ("a", "c")],
        ...               anchors=["a"], sensors="distance", labels=["a", "b", "c"], seed=0)
        >>> meas = simulate(net)
        >>> [(r["at"], r["to"], round(r["value"], 9)) for r in meas.records_of([3, 0])]
        [('b', 'c', 5.0), ('a', 'b', 3.0)]
        """
        kinds, rows = self.locate(ids)
        return [self._record(k, self.tables[k], r) for k, r in zip(kinds.tolist(), rows.tolist())]

    def source_indices(self, ids: ArrayLike | None = None) -> np.ndarray:
        """Position in the loaded ``records`` list of each record id (-1: not loaded from records).

        Parameters
        ----------
        ids : array_like of int, optional
            Global record ids (default: all, in id order).

        Examples
        --------
        >>> from optloc.network import Network
        >>> net = Network([[0, 0, 0], [3, 0, 0], [0, 4, 0]], [(0, 1), (1, 2), (0, 2)], anchors=[0],
        ...               sensors=["angle", "distance", None], seed=0)
        >>> recs = simulate(net).to_records()
        >>> [r["kind"] for r in recs]
        ['distance', 'distance', 'angle']
        >>> again = Measurements.from_records(net, [recs[0], recs[2], recs[1]])
        >>> again.kinds, again.source_indices().tolist()
        (['distance', 'angle'], [0, 2, 1])
        """
        src = np.concatenate([t.source_index for t in self.tables.values()]) if self.tables \
            else np.empty(0, np.int64)
        return src if ids is None else src[np.asarray(ids, dtype=np.int64)]

    def with_values(self, ids: ArrayLike, values: Sequence) -> Measurements:
        """A copy with the values of the records ``ids`` replaced (ids, sigmas, structure unchanged).

        The same as editing the records of :meth:`to_records` and reloading
        them, without the round trip; the new values are validated like
        loaded ones (bearings and gravity are renormalized).

        Parameters
        ----------
        ids : array_like of int
            Global record ids.
        values : sequence
            One value per id (a float, or 3 numbers for vectors and gravity).

        Examples
        --------
        >>> from optloc.generators import random_network
        >>> meas = simulate(random_network(20, sensors="distance", seed=0), seed=0)
        >>> float(meas.with_values([2], [9.0]).tables["distance"].value[2])
        9.0
        """
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        kinds, rows = self.locate(ids)
        tables = {k: MeasurementTable(k, t.at, t.to, t.value.copy(), t.sigma, t.source_index)
                  for k, t in self.tables.items()}
        for k, r, v in zip(kinds.tolist(), rows.tolist(), values):
            tables[k].value[r] = v
        return Measurements(self.network, tables)

    def replay(self, positions: ArrayLike, frames: ArrayLike | None = None) -> Measurements:
        """The same records, with exact values at another placement.

        Tables, kinds, ``at``/``to``, row order, ``sigma`` and
        ``source_index`` are kept, so global record ids are the same; the
        values are the noise-free ones of :func:`simulate`'s measurement
        model at ``positions`` and ``frames``.  The new :attr:`network` is
        this one's (same graph, labels, anchors, sensors, ``knows_z``,
        ``knows_gravity``, tetrahedra) with these positions and frames.

        Parameters
        ----------
        positions : array_like, shape (n, 3)
            Global positions of every node (anchors included; they are not
            forced to the network's anchor positions).
        frames : array_like, shape (n, 3, 3), optional
            Local-to-global rotations ``Q_i``; default the network's frames
            (a :class:`~optloc.network.Network` always has one per node:
            given, or drawn at random when omitted).

        Returns
        -------
        Measurements

        Raises
        ------
        InputError
            For a wrong shape, a NaN position or a frame that is not a rotation.
        CollocatedNodesError
            For two nodes at one position.

        Examples
        --------
        >>> from optloc.generators import random_network
        >>> net = random_network(20, sensors="distance", seed=0)
        >>> meas = simulate(net, {"distance": 0.1}, seed=0)
        >>> exact = meas.replay(net.positions)
        >>> bool(np.allclose(exact.tables["distance"].value, simulate(net).tables["distance"].value))
        True
        """
        net = self.network
        pos = as_float_array(positions, "positions", (net.n, 3))
        check_finite(pos, "positions", net.labels)
        q = net.frames if frames is None else frames
        other = _with_placement(net, pos, q)
        tables = {k: MeasurementTable(k, t.at, t.to, exact_values(k, t.at, t.to, other.positions, other.frames),
                                      t.sigma.copy(), t.source_index.copy())
                  for k, t in self.tables.items()}
        return Measurements(other, tables)

    # -------------------------------------------------------------- lookups
    def local(self, i: int) -> dict:
        """What node ``i`` measured, as small dictionaries (cached).

        Keys: ``"vectors"`` (``j -> (3,)`` for relative positions or bearings),
        ``"kind"``, ``"distance"`` (``j -> d``), ``"angle"`` and ``"ratio"``
        (``(j, k) -> value`` with ``j < k``; ratio is ``d_ij / d_ik``), and
        ``"ids"``: the global record id of each of those values, in parallel
        dictionaries with the same keys (``out["ids"]["distance"][j]``).

        Examples
        --------
        >>> from optloc.network import Network
        >>> net = Network([[0, 0, 0], [3, 0, 0], [0, 4, 0]], [(0, 1), (1, 2), (0, 2)], anchors=[0],
        ...               sensors="distance", seed=0)
        >>> loc = simulate(net).local(0)
        >>> {j: round(d, 9) for j, d in loc["distance"].items()}, loc["ids"]["distance"]
        ({1: 3.0, 2: 4.0}, {1: 0, 2: 1})
        """
        if i in self._cache:
            return self._cache[i]
        ids: dict = {"vectors": {}, "distance": {}, "angle": {}, "ratio": {}}
        out: dict = {"vectors": {}, "distance": {}, "angle": {}, "ratio": {}, "kind": None, "ids": ids}
        n = self.network.n
        for (kind, t), off in zip(self.tables.items(), self._starts.tolist()):
            rows = t.rows_at(i, n)
            if not rows.size:
                continue
            rid = (rows + off).tolist()
            if kind in VECTOR_KINDS:
                out["kind"] = kind
                to = t.to[rows].tolist()
                out["vectors"].update(zip(to, t.value[rows]))
                ids["vectors"].update(zip(to, rid))
            elif kind == "distance":
                to = t.to[rows].tolist()
                out["distance"].update(zip(to, t.value[rows].tolist()))
                ids["distance"].update(zip(to, rid))
            elif kind in PAIR_KINDS:
                d, di = out[kind], ids[kind]
                for (j, k), v, r in zip(t.to[rows].tolist(), t.value[rows].tolist(), rid):
                    if j > k:
                        j, k, v = k, j, (1.0 / v if kind == "ratio" else v)
                    d[(j, k)] = v
                    di[(j, k)] = r
        self._cache[i] = out
        return out

    # ------------------------------------------------------------ records
    @classmethod
    def from_records(cls, network: Network, records: Iterable[Mapping]) -> Measurements:
        """Build from file-style records (see the README for the format).

        Tables are made in the order of the records (kinds in order of first
        appearance), so the global record ids (module docstring) of
        ``from_records(net, m.to_records())`` are those of ``m``; each
        table's ``source_index`` keeps the position of its records in
        ``records``.

        Raises
        ------
        MeasurementError
            For an unknown kind, a missing field, a node id that is not in the
            network, a pair that is not an edge, a NaN value, a duplicate.
        """
        buckets: dict[str, list] = {}
        for k, rec in enumerate(records):
            kind, at, to, value, sigma = _read_record(network, rec, f"measurements[{k}]")
            buckets.setdefault(kind, []).append((at, to, value, sigma, k))
        tables = {}
        for kind, rows in buckets.items():
            at = np.array([r[0] for r in rows], dtype=np.int64)
            to = np.array([r[1] for r in rows], dtype=np.int64).reshape(len(rows), *_TO_SHAPE.get(kind, ()))
            value = np.array([r[2] for r in rows], dtype=float)
            sigma = np.array([r[3] for r in rows], dtype=float)
            src = np.array([r[4] for r in rows], dtype=np.int64)
            tables[kind] = MeasurementTable(kind, at, to, value, sigma, src)
        return cls(network, tables)

    def to_records(self) -> list[dict]:
        """File-style records (labels, not indices); record ``q`` of the list has global id ``q``.

        Examples
        --------
        >>> from optloc.generators import random_network
        >>> net = random_network(20, seed=0)
        >>> meas = simulate(net, seed=0)
        >>> again = Measurements.from_records(net, meas.to_records())
        >>> again.offsets == meas.offsets, again.to_records() == meas.to_records()
        (True, True)
        """
        return [self._record(kind, t, r) for kind, t in self.tables.items() for r in range(len(t))]

    def _record(self, kind: str, t: MeasurementTable, r: int) -> dict:
        """Row ``r`` of table ``t`` as a file-style record."""
        lab = self.network.labels
        rec = {"kind": kind, "at": lab[t.at[r]]}
        if kind in PAIR_KINDS:
            rec["between"] = [lab[t.to[r, 0]], lab[t.to[r, 1]]]
        elif kind == "ray_plane_angle":
            rec["ray"], rec["plane"] = lab[t.to[r, 0]], [lab[t.to[r, 1]], lab[t.to[r, 2]]]
        elif kind != "gravity":
            rec["to"] = lab[t.to[r]]
        v = t.value[r]
        rec["value"] = v.tolist() if np.ndim(v) else float(v)
        if np.isfinite(t.sigma[r]):
            rec["sigma"] = float(t.sigma[r])
        return rec


def _with_placement(net: Network, positions: np.ndarray, frames: ArrayLike) -> Network:
    """``net`` with other positions and frames (validated like any network's)."""
    lab = net.labels
    return Network(positions, [(lab[i], lab[j]) for i, j in net.edges.tolist()], anchors=net.anchors,
                   sensors=net.sensors, frames=frames, knows_z=net.knows_z, knows_gravity=net.knows_gravity,
                   tetrahedra=[[lab[v] for v in t] for t in net.tetrahedra.tolist()], labels=lab,
                   directed=net.directed)


_RECORD_FIELDS = {
    "relative_position": ("at", "to", "value"),
    "bearing": ("at", "to", "value"),
    "distance": ("at", "to", "value"),
    "angle": ("at", "between", "value"),
    "ratio": ("at", "between", "value"),
    "z_angle": ("at", "to", "value"),
    "ray_plane_angle": ("at", "ray", "plane", "value"),
    "gravity": ("at", "value"),
}
_TO_SHAPE = {"angle": (2,), "ratio": (2,), "ray_plane_angle": (3,), "gravity": (0,)}
_ANGLE_KINDS = ("angle", "z_angle", "ray_plane_angle")


def _read_record(network: Network, rec, where: str) -> tuple:
    """``(kind, at, to, value, sigma)`` of one file-style record, strictly typed (:mod:`optloc._utils.fields`)."""
    if not isinstance(rec, Mapping) or "kind" not in rec:
        raise MeasurementError(f"{where}: expected an object with a 'kind' field, got {rec!r:.80}")
    kind = rec["kind"]
    if not isinstance(kind, str) or kind not in _RECORD_FIELDS:
        raise MeasurementError(f"{where}.kind: expected one of {sorted(_RECORD_FIELDS)}, got {kind!r:.60}")
    need = _RECORD_FIELDS[kind]
    known_fields(rec, ("kind", "sigma", *need), where, required=need, error=MeasurementError)
    index = network.label_index
    at = node_id(rec["at"], f"{where}.at", index, error=MeasurementError)
    where = f"{kind} at {rec['at']!r:.40}: {where}"
    if kind in PAIR_KINDS:
        to = _id_list(rec["between"], f"{where}.between", 2, index)
    elif kind == "ray_plane_angle":
        to = [node_id(rec["ray"], f"{where}.ray", index, error=MeasurementError),
              *_id_list(rec["plane"], f"{where}.plane", 2, index)]
    elif kind == "gravity":
        to = []
    else:
        to = node_id(rec["to"], f"{where}.to", index, error=MeasurementError)
    shape = (3,) if kind in VECTOR_KINDS or kind == "gravity" else ()
    value = numbers(rec["value"], f"{where}.value", shape, error=MeasurementError)
    sigma = rec.get("sigma")  # None: not given, the consumers' documented default
    if sigma is None:
        sigma = np.nan
    else:
        try:
            sigma = number(sigma, f"{where}.sigma", low=0.0)
        except InputError:  # one message for every way of being wrong
            raise MeasurementError(f"{where}.sigma: expected a finite number >= 0 (0: exact), "
                                   f"got {sigma!r:.60}") from None
    return kind, at, to, value, sigma


def _id_list(value, where: str, width: int, index: Mapping) -> list[int]:
    if not isinstance(value, (list, tuple)) or len(value) != width:
        raise MeasurementError(f"{where}: expected a list of {width} node ids, got {value!r:.60}")
    return [node_id(v, f"{where}[{j}]", index, error=MeasurementError) for j, v in enumerate(value)]


def _validate_table(net: Network, t: MeasurementTable) -> None:
    """Check one table against the network; errors name the record's nodes."""
    lab = net.labels

    def fail(r: int, msg: str) -> None:
        who = f"{t.kind} at {lab[t.at[r]]!r}"
        if t.kind == "ray_plane_angle":
            who += f" ray {lab[t.to[r, 0]]!r} plane [{lab[t.to[r, 1]]!r}, {lab[t.to[r, 2]]!r}]"
        elif t.to.ndim == 2 and t.to.shape[1] == 2:
            who += f" between {lab[t.to[r, 0]]!r} and {lab[t.to[r, 1]]!r}"
        elif t.to.ndim == 1:
            who += f" to {lab[t.to[r]]!r}"
        where = f" (measurements[{int(t.source_index[r])}])" if t.source_index[r] >= 0 else ""  # its place in a file
        raise MeasurementError(f"{who}: {msg}{where}")

    val = t.value.reshape(len(t), -1)
    bad = np.flatnonzero(~np.isfinite(val).all(axis=1))
    if bad.size:
        fail(int(bad[0]), "value is NaN or infinite")
    _check_sensor(net, t, fail)
    adj = net.adjacency
    targets = t.to if t.to.ndim == 2 else t.to[:, None]
    for c in range(targets.shape[1]):
        hit = np.asarray(adj[t.at, targets[:, c]]).ravel()
        bad = np.flatnonzero(hit == 0)
        if bad.size:
            fail(int(bad[0]), f"node {lab[targets[bad[0], c]]!r} is not a neighbour of {lab[t.at[bad[0]]]!r}")
    if targets.shape[1] >= 2:
        srt = np.sort(targets, axis=1)
        bad = np.flatnonzero((srt[:, 1:] == srt[:, :-1]).any(axis=1))
        if bad.size:
            fail(int(bad[0]), "two rays are the same node")
    if t.kind == "ray_plane_angle":  # the plane's order fixes the sign: (k, m) and (m, k) are one record
        key = np.column_stack([t.at, t.to[:, 0], np.sort(t.to[:, 1:], axis=1)])
    else:
        key = np.column_stack([t.at, np.sort(targets, axis=1)])
    _, first, counts = np.unique(key, axis=0, return_index=True, return_counts=True)
    if (counts > 1).any():
        fail(int(first[np.argmax(counts > 1)]), "duplicate measurement (give one record per pair)")
    _check_values(t, fail)


def _check_values(t: MeasurementTable, fail) -> None:
    """Value ranges per kind (and unit bearings)."""
    if t.kind in VECTOR_KINDS or t.kind == "gravity":
        norms = np.linalg.norm(t.value, axis=1)
        bad = np.flatnonzero(norms <= 0)
        if bad.size:
            fail(int(bad[0]), "zero gravity vector" if t.kind == "gravity" else "zero vector (collocated nodes?)")
        if t.kind == "bearing":
            _normalize(t, norms)
    elif t.kind in ("distance", "ratio"):
        bad = np.flatnonzero(t.value <= 0)
        if bad.size:
            fail(int(bad[0]), f"expected a positive value, got {t.value[bad[0]]}")
    elif t.kind in _ANGLE_KINDS:
        bad = np.flatnonzero((t.value < 0) | (t.value > np.pi))
        if bad.size:
            fail(int(bad[0]), f"expected an angle in [0, pi] radians, got {t.value[bad[0]]}")


def _normalize(t: MeasurementTable, norms: np.ndarray) -> None:
    """Unit bearings; rows already of unit length (to rounding) are kept, so a save and reload is exact."""
    off = np.abs(norms - 1.0) > 4 * np.finfo(float).eps
    if off.any():
        t.value = np.where(off[:, None], t.value / norms[:, None], t.value)


def _check_sensor(net: Network, t: MeasurementTable, fail) -> None:
    """A record needs the matching capability at its node."""
    lab = net.labels
    if t.kind == "z_angle" or t.kind == "gravity":
        flag = "knows_z" if t.kind == "z_angle" else "knows_gravity"
        wrong = np.flatnonzero(~getattr(net, flag)[t.at])
        if wrong.size:
            fail(int(wrong[0]), f"node {lab[t.at[wrong[0]]]!r} does not have {flag}")
        return
    if t.kind == "ray_plane_angle":
        return  # any node measuring rays can form it (chen2022 section II-B)
    sensors = np.array([s or "" for s in net.sensors])
    wrong = np.flatnonzero(sensors[t.at] != t.kind)
    if wrong.size:
        a = t.at[wrong[0]]
        fail(int(wrong[0]), f"node {lab[a]!r} has sensor {net.sensors[a]!r}, not {t.kind!r}")


def _pairs_by_node(net: Network, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All ``(at, (j, k))`` with ``j < k`` neighbours of ``at``, vectorized per degree."""
    adj = net.adjacency
    deg = np.diff(adj.indptr)
    ats, pairs = [], []
    for d in np.unique(deg[nodes]):
        if d < 2:
            continue
        group = nodes[deg[nodes] == d]
        a, b = np.triu_indices(d, 1)
        nb = adj.indices[adj.indptr[group][:, None] + np.arange(d)[None, :]]
        ats.append(np.repeat(group, a.size))
        pairs.append(np.stack([nb[:, a], nb[:, b]], axis=-1).reshape(-1, 2))
    if not ats:
        return np.empty(0, np.int64), np.empty((0, 2), np.int64)
    return np.concatenate(ats), np.concatenate(pairs)


def simulate(network: Network, noise: Mapping[str, float] | None = None, seed: Seed = None) -> Measurements:
    """Simulate every node's measurements in its local frame.

    Parameters
    ----------
    network : Network
        Network with known positions.
    noise : mapping, optional
        Standard deviation per kind: ``relative_position`` (length units per
        component, Gaussian), ``distance`` (length, Gaussian), ``bearing``
        (radians: an isotropic Gaussian in the tangent plane of the true
        direction, ``sigma^2 / 2`` per tangent direction, mapped onto the
        sphere by the exponential map, so ``sigma`` is the RMS angular
        error), ``angle`` (radians, Gaussian, clipped to [0, pi]), ``ratio``
        (relative, ``r (1 + N(0, s^2))``), ``z_angle`` and
        ``ray_plane_angle`` (radians, Gaussian, clipped to [0, pi]) and
        ``gravity`` (radians, like ``bearing``).  Missing kinds are noise-free.
    seed : None, int or numpy.random.Generator
        Source of the noise.

    Returns
    -------
    Measurements
        Every record with ``sigma`` set to its kind's noise (0 when noise-free).

    Notes
    -----
    Besides each node's sensor kind: a ``knows_z`` node measures the angle
    between the global Z axis and every ray to a neighbour (``z_angle``); the
    Z-aware vertex of each tetrahedron ``[z, a, b, c]`` measures the angle
    between ray ``c`` and the plane of rays ``a, b`` (``ray_plane_angle``,
    which fixes the orientation of the tetrahedron, chen2022 section II-B);
    a ``knows_gravity`` node measures the gravity direction ``-Q_i^T e_z``
    in its frame (unit length).

    ``simulate`` is three steps: enumerate the records, evaluate their exact
    values (the one measurement model, shared with :meth:`Measurements.replay`
    and the Jacobians of :mod:`optloc.accuracy`) and add noise.  The noise
    is drawn kind by kind in table order (the sensor kinds, then ``z_angle``,
    ``ray_plane_angle``, ``gravity``).  The tangent-plane bearing noise
    replaces a rotation by ``N(0, sigma^2)`` about a random perpendicular
    axis, whose density is singular at zero error (issue 12): its Fisher
    information is unbounded, the Gaussian's is ``2 / sigma^2`` per tangent
    direction.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> net = random_network(30, seed=1)
    >>> len(simulate(net, {"distance": 0.01}, seed=2)) > 0
    True
    """
    noise = dict(noise or {})
    unknown = set(noise) - set(NOISE_KINDS)
    if unknown:
        raise InputError(f"noise: unknown kind {sorted(unknown)[0]!r}; expected keys among {list(NOISE_KINDS)}")
    for k, s in noise.items():
        if not np.isfinite(s) or s < 0:
            raise InputError(f"noise[{k!r}]: expected a finite sigma >= 0, got {s!r}")
    if not network.has_positions():
        unknown = [network.labels[i] for i in np.flatnonzero(~np.isfinite(network.positions).all(axis=1))]
        more = f" and {len(unknown) - 10} more" if len(unknown) > 10 else ""
        names = ", ".join(repr(x) for x in unknown[:10]) + more
        raise InputError(f"simulate: every node needs a known position to simulate measurements; "
                         f"node(s) {names} have none (give their positions, or the measurement records)")
    rng = as_seed_rng(seed)
    tables = {}
    for kind, (at, to) in _enumerate_records(network).items():
        sigma = float(noise.get(kind, 0.0))
        value = _add_noise(kind, exact_values(kind, at, to, network.positions, network.frames), sigma, rng)
        tables[kind] = MeasurementTable(kind, at, to, value, np.full(at.size, sigma))
    return Measurements(network, tables)


def _enumerate_records(net: Network) -> dict:
    """Kind -> ``(at, to)`` of every record :func:`simulate` makes, in table order."""
    adj = net.adjacency
    sensors = np.array([s or "" for s in net.sensors])
    out = {}

    def rays(nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        deg = np.diff(adj.indptr)[nodes]
        at = np.repeat(nodes, deg)
        to = np.concatenate([adj.indices[adj.indptr[i] : adj.indptr[i + 1]] for i in nodes]) if at.size else at
        return at, to.astype(np.int64)

    for kind in SENSOR_KINDS:
        nodes = np.flatnonzero(sensors == kind)
        if nodes.size:
            out[kind] = _pairs_by_node(net, nodes) if kind in PAIR_KINDS else rays(nodes)
    zn = np.flatnonzero(net.knows_z)
    if np.diff(adj.indptr)[zn].sum():
        out["z_angle"] = rays(zn)
    if len(net.tetrahedra):
        tet = np.unique(net.tetrahedra, axis=0)
        out["ray_plane_angle"] = (tet[:, 0], tet[:, [3, 1, 2]])
    gn = np.flatnonzero(net.knows_gravity)
    if gn.size:
        out["gravity"] = (gn, np.empty((gn.size, 0), np.int64))
    return out


def exact_values(kind: str, at: np.ndarray, to: np.ndarray, positions: np.ndarray,
                 frames: np.ndarray) -> np.ndarray:
    """Noise-free values of records of one kind: the measurement model.

    Parameters
    ----------
    kind : str
        One of :data:`NOISE_KINDS`.
    at, to : numpy.ndarray
        As in :class:`MeasurementTable`.
    positions : numpy.ndarray, shape (n, 3)
        Global positions.
    frames : numpy.ndarray, shape (n, 3, 3)
        Local-to-global rotations ``Q_i``; only ``relative_position``,
        ``bearing`` and ``gravity`` read them (the other kinds are invariant
        under a rotation of the measuring node's frame, or, for ``z_angle``
        and ``ray_plane_angle``, are expressed in the global Z).

    Returns
    -------
    numpy.ndarray
        ``(m, 3)`` for ``relative_position``, ``bearing`` and ``gravity``,
        ``(m,)`` otherwise.

    Examples
    --------
    >>> p = np.array([[0.0, 0, 0], [3, 0, 0], [0, 4, 0]])
    >>> q = np.broadcast_to(np.eye(3), (3, 3, 3))
    >>> exact_values("ratio", np.array([0]), np.array([[1, 2]]), p, q).tolist()
    [0.75]
    """
    p, q = positions, frames
    if kind == "gravity":
        return -q[at][:, 2, :].copy()  # Q_i^T (0, 0, -1): minus the third row of Q_i
    if kind in PAIR_KINDS:
        e1, e2 = p[to[:, 0]] - p[at], p[to[:, 1]] - p[at]
        d1, d2 = np.linalg.norm(e1, axis=1), np.linalg.norm(e2, axis=1)
        if kind == "ratio":
            return d1 / d2
        return np.arccos(np.clip(np.einsum("ij,ij->i", e1, e2) / (d1 * d2), -1.0, 1.0))
    if kind == "ray_plane_angle":
        e = p[to] - p[at][:, None, :]
        b = e / np.linalg.norm(e, axis=2, keepdims=True)
        nrm = np.cross(b[:, 1], b[:, 2])
        return np.arccos(np.clip(np.einsum("ij,ij->i", b[:, 0], nrm) / np.linalg.norm(nrm, axis=1), -1.0, 1.0))
    e = p[to] - p[at]
    if kind == "z_angle":
        return np.arccos(np.clip(e[:, 2] / np.linalg.norm(e, axis=1), -1.0, 1.0))
    e_local = np.einsum("nji,nj->ni", q[at], e)  # Q_i^T e_ij
    if kind == "relative_position":
        return e_local
    d = np.linalg.norm(e_local, axis=1)
    if kind == "distance":
        return d
    if kind == "bearing":
        return e_local / d[:, None]
    raise MeasurementError(f"unknown measurement kind {kind!r}; expected one of {list(NOISE_KINDS)}")


def _add_noise(kind: str, value: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """The noise model of :func:`simulate` for one kind (draws in a fixed order)."""
    if kind in ("bearing", "gravity"):
        return _perturb_directions(value, sigma, rng)
    if kind == "relative_position":
        return value + sigma * rng.standard_normal(value.shape)
    if kind == "distance":
        return np.abs(value + sigma * rng.standard_normal(value.size))
    if kind == "ratio":
        return np.abs(value * (1.0 + sigma * rng.standard_normal(value.size)))
    return np.clip(value + sigma * rng.standard_normal(value.size), 0.0, np.pi)  # the angle kinds


def _perturb_directions(g: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Unit vectors moved by an isotropic Gaussian tangent vector (``sigma^2 / 2`` per direction).

    ``v = sigma / sqrt(2) * (I - g g^T) z`` with ``z ~ N(0, I_3)`` is the
    isotropic Gaussian of the tangent plane at ``g``; the result is
    ``exp_g(v) = cos|v| g + sin|v| v / |v|``, at angle ``|v|`` from ``g``,
    so ``E[angle^2] = sigma^2``.
    """
    if sigma == 0 or not g.size:
        return g.copy()
    z = rng.standard_normal(g.shape)
    v = (sigma / np.sqrt(2.0)) * (z - np.einsum("ij,ij->i", z, g)[:, None] * g)
    a = np.linalg.norm(v, axis=1, keepdims=True)
    sinc = np.sinc(a / np.pi)  # sin(a) / a, 1 at a = 0
    out = np.cos(a) * g + sinc * v
    return out / np.linalg.norm(out, axis=1, keepdims=True)

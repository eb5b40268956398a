"""Displacement constraints from mixed local measurements.

fang2020-mixed-measurements section IV-B.  A displacement constraint of node
``i`` is ``sum_j mu_ij e_ij = 0`` (4), i.e. scalar weights
``(-sum_j mu_ij, mu_ij, ...)`` on ``(p_i, p_j, ...)``.

* Case 1 (``i`` measures relative positions): ``mu`` spans the null space of
  the measured ``3 x d`` matrix ``[e_ij^i]`` (30); the rotation ``Q_i`` drops
  out.
* Case 2.1 (``i`` has a relative-position neighbour ``j``): ``i`` reuses the
  constraint ``j`` builds in Case 1 anyway (32)-(33).  It enters the system
  once; ``routes`` records the reuse.
* Case 2.2 (no relative-position neighbour): the ratio-of-distance matrix of
  ``i`` and mutually adjacent neighbours (:func:`~optloc.constraints.ratios.ratio_matrix`),
  then Algorithm 3.

Two enumerations are offered:

``mode="combinations"``
    The papers' sets: every 4-combination of neighbours (C(d, 4) per node,
    with i, j, k, h, l mutual neighbours in Case 2.2), plus, with
    ``coplanar=True``, the 3-combinations that are coplanar (Assumptions 2
    and 3 of the technical details).
``mode="nullspace"`` (default)
    The same information with far fewer constraints: for a relative-position
    node the whole null space of its ``3 x d`` matrix (``d - rank`` rows
    instead of ``C(d, 4)``, orthonormal, so well conditioned); in Case 2.2,
    for each maximal clique of the neighbourhood, an MDS embedding of the
    clique from its ratio matrix and the null space of the embedded relative
    positions.  Every 4-combination constraint lies in the span of these, and
    noise-free they determine the same positions.  Degenerate (coplanar,
    colinear) neighbourhoods need no special branch: the null space simply
    grows.  A clique whose whole ratio matrix is not fixed by the measurements
    falls back to its 4- and 3-combinations.

Builders read only measurements and the graph, never true positions.

Noise and degeneracy (:mod:`~optloc.constraints.degeneracy` has the rules,
keys and measures).  Elements are keyed ``("displacement", i, (j, k, ...))``
(owner, sorted other nodes of the set).  ``"nullspace"`` elements are never
near degenerate (an orthonormal null vector's residual on the true geometry
is at most the measurement error); their thickness only sets the null-space
dimension, and a dimension above the generic one (a coplanar or colinear
neighbourhood) lists the element in ``degenerate``.  In ``"combinations"``
mode Algorithm 3's weights are volume (area) ratios: the measure is
:func:`~optloc.geometry.normalized_volume` of the MDS-embedded ``j, k, h, l`` (non-coplanar
branch) or :func:`~optloc.geometry.normalized_area` of ``j, k, h``
(coplanar branches), against ``max(near_tol, 1.5 sqrt(s))`` with ``s`` the
largest relative sigma of the set's records.

Provenance (``ConstraintBatch.records``): a Case 1 constraint carries the
relative-position records of its owner that formed its measured matrix (all
of them in ``"nullspace"`` mode, the 4 or 3 of the combination otherwise); a
Case 2.1 node adds no constraint of its own (it is served by its lender's
Case 1 constraints, records included); a Case 2.2 constraint carries every
record its set's ratio-of-distance estimate read
(:mod:`~optloc.constraints.ratios`).
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass, field
from itertools import combinations

import numpy as np

from .._utils.checks import choice
from .._utils.cliques import adjacency_sets as _adjacency_sets
from .._utils.cliques import neighbourhood_cliques as _cliques
from ..exceptions import InputError
from ..geometry import DEGENERACY_TOL, normalized_area, null_space_batch
from ..measurements import PAIR_KINDS, VECTOR_KINDS, Measurements
from .algorithm3 import algorithm3, coplanar_constraint
from .base import ConstraintBatch, csr_shared
from .degeneracy import (
    DEFAULT_POLICY,
    NEAR_DEGENERACY_TOL,
    BuilderResult,
    Degeneracy,
    noise_floor,
    relative_sigma,
    repair_weights,
)
from .ratios import ratio_matrix
from .ratios_batch import LocalFacts, embed_batch, ratio_matrices

__all__ = ["displacement_constraints", "DisplacementResult"]

MODES = ("nullspace", "combinations")


@dataclass
class DisplacementResult(BuilderResult):
    """Constraints built from measurements, with how each node was served.

    Attributes
    ----------
    batches : list of ConstraintBatch
        The constraints (each enters once).
    routes : dict
        Node index -> how its constraints came about (``"case 1"``,
        ``"case 2.1 via <label>"``, ``"case 2.2"``, or ``"none: <reason>"``).
    branches : dict
        Algorithm 3 branch counts (``"non-coplanar"``, ``"coplanar"``, ``"colinear"``).
    skipped, weighted, degenerate
        Element keys ``("displacement", i, (j, ...))``, see
        :class:`~optloc.constraints.degeneracy.BuilderResult`.
    """

    routes: dict = field(default_factory=dict)
    branches: dict = field(default_factory=dict)


def displacement_constraints(
    measurements: Measurements,
    *,
    mode: str = "nullspace",
    tol: float = DEGENERACY_TOL,
    case_2_2: str = "always",
    coplanar: bool = True,
    degenerate: str = DEFAULT_POLICY,
    near_tol: float = NEAR_DEGENERACY_TOL,
    skip: Collection | None = None,
) -> DisplacementResult:
    """Build the displacement constraints of every node that measures.

    Parameters
    ----------
    measurements : Measurements
        Local-frame measurements (the builder never reads true positions).
    mode : {"nullspace", "combinations"}
        Enumeration of constraints (see the module docstring).
    tol : float
        Relative thickness below which a neighbourhood is coplanar/colinear.
    case_2_2 : {"always", "auto"}
        ``"auto"`` is the paper's literal rule: a node with a
        relative-position neighbour relies on Case 2.1 only.  That often
        leaves networks with few relative-position nodes unlocalizable (the
        lenders' constraints alone do not pin their neighbours), so the
        default ``"always"`` also builds the node's own Case 2.2 constraints
        wherever its neighbourhood's measurements allow.
    coplanar : bool
        In ``"combinations"`` mode, also add the relaxed coplanar 4-node
        constraints.
    degenerate : {"weight", "skip", "raise"}
        What to do with near-degenerate elements (module docstring of
        :mod:`~optloc.constraints.degeneracy`); only ``"combinations"`` mode
        has any.  Default ``"weight"``.
    near_tol : float
        Near-degeneracy threshold before the noise floor (default 0.02).
    skip : collection of keys, optional
        Elements ``("displacement", i, (j, ...))`` to leave out whatever the
        data (e.g. a previous result's ``skipped``, to replay its construction).

    Returns
    -------
    DisplacementResult

    Raises
    ------
    DegenerateGeometryError
        With ``degenerate="raise"``, for a near-degenerate element (named by labels).

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> from optloc.measurements import simulate
    >>> net = random_network(40, seed=0, localizable=False)
    >>> res = displacement_constraints(simulate(net, seed=0))
    >>> res.n_constraints > 0
    True
    >>> noisy = simulate(net, {"distance": 0.1, "angle": 0.01}, seed=0)
    >>> comb = displacement_constraints(noisy, mode="combinations", degenerate="skip")
    >>> again = displacement_constraints(noisy, mode="combinations", degenerate="skip", skip=comb.skipped)
    >>> again.n_constraints == comb.n_constraints and again.skipped == comb.skipped
    True
    """
    choice(mode, "mode", MODES)
    choice(case_2_2, "case_2_2", ("auto", "always"))
    if not (0 < tol < 1):
        raise InputError(f"tol: expected a value in (0, 1), got {tol!r}")
    net = measurements.network
    deg = Degeneracy(degenerate, near_tol, skip=skip, labels=net.labels, builder="displacement_constraints")
    out = DisplacementResult()
    rp = measurements.tables.get("relative_position")
    r_nodes = np.unique(rp.at) if rp is not None else np.empty(0, np.int64)
    if rp is not None:
        out.batches += _case1(measurements, r_nodes, mode, tol, coplanar, deg)
        for i in r_nodes.tolist():
            out.routes[i] = "case 1"
    measured_by_r = _measured_by(rp, net.n)
    measures = _measures(measurements)
    measures[r_nodes] = False
    others = np.flatnonzero(measures).tolist()
    case22 = []
    for i in others:
        lenders = measured_by_r.get(i, [])
        if lenders:
            out.routes[i] = f"case 2.1 via {net.labels[lenders[0]]!r}"
            if case_2_2 == "auto":
                continue
        case22.append(i)
    rows: dict = {}
    if mode == "nullspace":
        out.batches += _case22_batched(measurements, case22, tol, out.routes, deg)
    else:
        for i in case22:
            n_before = sum(len(v) for v in rows.values())
            reason = _case22(measurements, i, tol, near_tol, coplanar, rows, out.branches, deg)
            built = sum(len(v) for v in rows.values()) - n_before
            if i not in out.routes:
                out.routes[i] = "case 2.2" if built else f"none: {reason}"
    for (src, _), items in rows.items():
        nodes = np.array([t[0] for t in items])
        weights = np.array([t[1] for t in items])
        owner = np.array([t[2] for t in items])
        recs = [t[3] for t in items]
        ptr = np.concatenate([[0], np.cumsum([r.size for r in recs])]).astype(np.int64)
        batch = ConstraintBatch(nodes, weights=weights, source=src, owner=owner, check=False,
                                records=(ptr, np.concatenate(recs).astype(np.int64)))
        out.batches.append(_repaired(batch, [t[4] for t in items], deg))
    out.batches = [b for b in out.batches if b.m]
    for i in range(net.n):
        out.routes.setdefault(i, "none: no measurements")
    return deg.finish(out)


def _key(owner: int, others) -> tuple:
    """Element key of a displacement set (module docstring)."""
    return ("displacement", int(owner), tuple(sorted(int(v) for v in others)))


def _repaired(batch: ConstraintBatch, keys: list, deg: Degeneracy) -> ConstraintBatch:
    """``batch`` with rounding-level zero-sum defects projected away and unusable rows dropped (recorded)."""
    w, bad = repair_weights(batch.weights)
    batch.weights = w
    if bad.any():
        deg.invalid(sorted({keys[c] for c in np.flatnonzero(bad).tolist()}))
        batch = batch.select(~bad)
    batch.validate(labels=deg.labels)
    return batch


def _measures(meas: Measurements) -> np.ndarray:
    """Mask of the nodes with sensor records (vectors, distances, angles or ratios)."""
    out = np.zeros(meas.network.n, bool)
    for kind, t in meas.tables.items():
        if kind in VECTOR_KINDS or kind == "distance" or kind in PAIR_KINDS:
            out[t.at] = True
    return out


def _measured_by(rp, n: int) -> dict:
    """Node -> relative-position nodes that measured it."""
    out: dict = {}
    if rp is None:
        return out
    for a, b in zip(rp.at.tolist(), rp.to.tolist()):
        out.setdefault(b, []).append(a)
    return out


# ------------------------------------------------------------------ Case 1
def _case1(meas: Measurements, nodes: np.ndarray, mode: str, tol: float, coplanar: bool, deg: Degeneracy) -> list:
    """Case 1, vectorized over relative-position nodes of equal degree."""
    t = meas.tables["relative_position"]
    n = meas.network.n
    first_id = meas.offsets["relative_position"]
    rows_of = [t.rows_at(i, n) for i in nodes.tolist()]
    deg_of = np.array([r.size for r in rows_of])
    batches = []
    for d in np.unique(deg_of):
        group = np.flatnonzero(deg_of == d)
        rows = np.stack([rows_of[g] for g in group])  # (b, d)
        owner = nodes[group]
        nbrs = t.to[rows]  # (b, d)
        e = np.transpose(t.value[rows], (0, 2, 1))  # (b, 3, d)
        if mode == "nullspace":
            subsets = [np.arange(d)]
        else:
            subsets = [np.array(c) for c in combinations(range(d), 4)]
            if coplanar:
                subsets += [np.array(c) for c in combinations(range(d), 3)]
        by_size: dict = {}
        for sub in subsets:
            by_size.setdefault(sub.size, []).append(sub)
        for size, subs in by_size.items():
            idx = np.stack(subs)  # (c, size)
            mats = e[:, :, idx].transpose(0, 2, 1, 3).reshape(-1, 3, size)  # (b*c, 3, size)
            mat_nodes = nbrs[:, idx].reshape(-1, size)  # (b*c, size)
            mat_owner = np.repeat(owner, len(subs))
            keys = [_key(o, m) for o, m in zip(mat_owner.tolist(), mat_nodes.tolist())] if deg.skip else None
            basis, mask = null_space_batch(mats, tol)
            if keys is not None:
                mask &= ~deg.forced_mask(keys)[:, None]
            # a null space above the generic size: the neighbourhood is exactly coplanar or colinear
            extra = mask.sum(axis=1) > max(size - 3, 0)
            deg.degenerate += [_key(o, m) for o, m in zip(mat_owner[extra].tolist(), mat_nodes[extra].tolist())]
            which, col = np.nonzero(mask)
            if not which.size:
                continue
            mu = basis[which, :, col]  # (q, size)
            node_rows = which // len(subs)
            sub_rows = which % len(subs)
            nb = nbrs[node_rows[:, None], idx[sub_rows]]
            w = np.concatenate([-mu.sum(axis=1, keepdims=True), mu], axis=1)
            all_nodes = np.concatenate([owner[node_rows][:, None], nb], axis=1)
            src = "relative_position/" + ("nullspace" if mode == "nullspace" else f"combination{size}")
            # the records that formed each matrix (one list per matrix, shared by its null vectors)
            mat, row = np.unique(which, return_inverse=True)
            rec = np.sort(first_id + rows[(mat // len(subs))[:, None], idx[mat % len(subs)]], axis=1)
            ptr = np.arange(rec.shape[0] + 1, dtype=np.int64) * size
            batch = ConstraintBatch(all_nodes, weights=w, source=src, owner=owner[node_rows], check=False,
                                    records=(ptr, rec.ravel().astype(np.int64), row.reshape(-1)))
            batches.append(_repaired(batch, _RowKeys(all_nodes), deg))
    return batches


class _RowKeys:
    """Lazy ``keys[c]`` of constraint rows ``[owner, others...]`` (only read when a row is dropped)."""

    def __init__(self, nodes: np.ndarray) -> None:
        self.nodes = nodes

    def __getitem__(self, c: int) -> tuple:
        row = self.nodes[c].tolist()
        return _key(row[0], row[1:])


# ---------------------------------------------------------------- Case 2.2
def _neighbour_cliques(net, adj_sets, i) -> tuple[list, str]:
    nbrs = net.neighbors(i).tolist()
    if len(nbrs) < 3:
        return [], f"{len(nbrs)} neighbours (need at least 3, or 4 off a plane)"
    cliques = [c for c in _cliques(adj_sets, nbrs) if len(c) >= 3]
    return cliques, "" if cliques else "no three mutually adjacent neighbours"


def _case22(meas, i, tol, near_tol, coplanar, rows, branches, deg) -> str:
    """Combinations mode: Algorithm 3 per 5-clique (and 4-node coplanar constraints)."""
    if "adj_sets" not in meas._cache:
        meas._cache["adj_sets"] = _adjacency_sets(meas.network)
    cliques, reason = _neighbour_cliques(meas.network, meas._cache["adj_sets"], i)
    before = sum(len(v) for v in rows.values())
    for clique in cliques:
        _clique_combinations(meas, i, clique, tol, near_tol, coplanar, rows, branches, deg)
    if cliques and sum(len(v) for v in rows.values()) == before:
        return "measurements do not fix the neighbourhood's ratio-of-distance matrix"
    return reason


#: Upper bound on triples held at once by the batched Case 2.2 (memory ~ 100 MB).
_BATCH_TRIPLES = 2_000_000


def _case22_batched(meas, nodes, tol, routes, deg) -> list:
    """Nullspace mode of Case 2.2, batched over all cliques of equal size.

    A clique whose ratio matrix the measurements do not fix falls back to its
    sets of ``i`` plus 4 and plus 3 clique members (processed the same way);
    a clique left out by ``skip=`` does not fall back (the replay must build
    what the original built).
    """
    net = meas.network
    adj_sets = _adjacency_sets(net)
    facts = LocalFacts(meas)
    reasons: dict = {}
    first: dict = {}
    for i in nodes:
        cliques, reasons[i] = _neighbour_cliques(net, adj_sets, i)
        for c in cliques:
            first.setdefault(len(c) + 1, []).append([i, *c])
    batches, failed = _nullspace_sets(facts, first, tol, deg)
    fallback: dict = {}
    seen = set()
    for row in failed:
        i, clique = row[0], row[1:]
        for size in (4, 3):
            if len(clique) > size:
                for sub in combinations(clique, size):
                    key = (i, *sub)
                    if key not in seen:
                        seen.add(key)
                        fallback.setdefault(size + 1, []).append(list(key))
    more, _ = _nullspace_sets(facts, fallback, tol, deg)
    batches += more
    built = set()
    for b in batches:
        built.update(np.unique(b.owner).tolist())
    for i in nodes:
        if i in built:
            routes[i] = f"{routes[i]} and case 2.2" if i in routes else "case 2.2"
        elif i not in routes:
            routes[i] = "none: " + (reasons[i]
                                    or "measurements do not fix the neighbourhood's ratio-of-distance matrix")
    return batches


def _nullspace_sets(facts, sets_by_size: dict, tol: float, deg: Degeneracy) -> tuple[list, list]:
    """Constraints from the null spaces of embedded sets; also the undetermined sets."""
    batches, failed = [], []
    for s, rows in sets_by_size.items():
        arr = np.asarray(rows, dtype=np.int64)
        if deg.skip:
            arr = arr[~deg.forced_mask([_key(r[0], r[1:]) for r in arr.tolist()])]
        step = max(1, _BATCH_TRIPLES // max(1, s * (s - 1) * (s - 2) // 2))
        for start in range(0, len(arr), step):
            chunk = arr[start : start + step]
            d2, ok, (rptr, ridx) = ratio_matrices(facts, chunk, return_records=True)
            failed += chunk[~ok].tolist()
            if not ok.any():
                continue
            good_rows = np.flatnonzero(ok)
            good = chunk[ok]
            q = embed_batch(d2[ok])
            e = np.transpose(q[:, 1:] - q[:, :1], (0, 2, 1))  # (b, 3, s - 1)
            basis, mask = null_space_batch(e, tol)
            extra = mask.sum(axis=1) > max(s - 4, 0)  # coplanar / colinear set: a degenerate branch
            deg.degenerate += [_key(r[0], r[1:]) for r in good[extra].tolist()]
            which, col = np.nonzero(mask)
            if not which.size:
                continue
            mu = basis[which, :, col]
            w = np.concatenate([-mu.sum(axis=1, keepdims=True), mu], axis=1)
            batch = ConstraintBatch(good[which], weights=w, source="mixed/nullspace", owner=good[which, 0],
                                    check=False, records=csr_shared(rptr, ridx, good_rows[which]))
            batches.append(_repaired(batch, _RowKeys(good[which]), deg))
    return batches, failed


def _add(rows, src, nodes, w, owner, records, key) -> None:
    # Degenerate branches give zero weights (e.g. the colinear constraint (29)
    # leaves i and l out); dropping those nodes lets equal constraints reached
    # by different routes be recognized as one.  The records stay those of the
    # whole set: its joint estimate fixed the weights that remain.
    w = np.asarray(w, float)
    keep = np.abs(w) > 1e-14 * np.abs(w).max()
    nodes = [v for v, k in zip(nodes, keep) if k]
    rows.setdefault((src, len(nodes)), []).append((nodes, w[keep], owner, records, key))


def _set_threshold(meas, recs, near_tol: float) -> float:
    """Near-degeneracy threshold of a set: ``near_tol`` raised by the noise floor of its records."""
    sig = relative_sigma(meas)[recs]
    return max(near_tol, noise_floor(float(sig.max()) if sig.size else 0.0, "sqrt"))


def _clique_combinations(meas, i, clique, tol, near_tol, coplanar, rows, branches, deg) -> None:
    for four in combinations(clique, 4):
        key = _key(i, four)
        if deg.forced(key):
            continue
        nodes = [i, *four]
        d2, recs = ratio_matrix(meas, nodes, return_records=True)
        if d2 is None:
            continue
        w, branch, nu = algorithm3(d2, tol, labels=deg.name(nodes), return_measure=True)
        if branch == "colinear":
            deg.degenerate.append(key)
        else:
            if branch == "coplanar":
                deg.degenerate.append(key)
            # weights are volume (non-coplanar) or area (coplanar) ratios: amplified by 1 / measure
            factor = deg.judge(key, nu, _set_threshold(meas, recs, near_tol), nodes,
                               f"Algorithm 3 set of node {meas.network.labels[i]!r} ({branch} branch)")
            if factor is None:
                continue
            w = w * factor
        branches[branch] = branches.get(branch, 0) + 1
        _add(rows, f"mixed/algorithm3-{branch}", nodes, w, i, recs, key)
    if not coplanar:
        return
    for three in combinations(clique, 3):
        key = _key(i, three)
        if deg.forced(key):
            continue
        nodes = [i, *three]
        d2, recs = ratio_matrix(meas, nodes, return_records=True)
        if d2 is None:
            continue
        w, branch = coplanar_constraint(d2, tol, labels=deg.name(nodes))
        if w is None:
            continue
        deg.degenerate.append(key)
        if branch == "coplanar":
            factor = deg.judge(key, normalized_area(d2, (1, 2, 3)), _set_threshold(meas, recs, near_tol), nodes,
                               f"coplanar 4-node set of node {meas.network.labels[i]!r}")
            if factor is None:
                continue
            w = w * factor
        branches[branch + "-4node"] = branches.get(branch + "-4node", 0) + 1
        _add(rows, f"mixed/coplanar-{branch}", nodes, w, i, recs, key)

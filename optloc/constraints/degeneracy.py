"""How the builders judge, report and treat degenerate elements, noisy or not.

Every builder works on *elements* (a displacement neighbourhood or node set,
a tetrahedron, a gravity node's x-y or z part) and names each by a hashable
key:

* displacement: ``("displacement", i, (j, k, ...))`` -- owner ``i`` and the
  sorted other nodes of the set (a Case 1 node's whole neighbourhood in
  ``"nullspace"`` mode, a 4- or 3-combination in ``"combinations"`` mode, a
  Case 2.2 clique or fallback subset);
* tetrahedral: ``("tetrahedron", t)`` -- ``t`` indexes ``network.tetrahedra``;
* gravity: ``("gravity", i, "xy")`` and ``("gravity", i, "z")`` (``skip=``
  also takes ``("gravity", i)`` for both).

Node numbers in keys are internal indices (``0 .. n - 1``), so keys compare
across measurements of one network; messages always use the file's labels.

Degeneracy is judged by scale-free measures in ``[0, 1]`` (0: degenerate,
1: regular), with two thresholds:

``tol`` (default :data:`~optloc.geometry.DEGENERACY_TOL` = 1e-6)
    *Exactly* degenerate: a measure at rounding level.  Elements that have an
    exact degenerate branch take it (the enlarged null space of a coplanar
    neighbourhood, Algorithm 3's coplanar and colinear constraints, all
    in-neighbours on the vertical...) and are listed in ``degenerate``; they
    keep noise-free networks such as fang2020 Fig. 4 localizable.  Elements
    without such a branch (a coplanar tetrahedron) are handled like near
    degenerate ones below, except that ``"weight"`` cannot keep them (their
    constraint is meaningless) and skips them.
``near_tol`` (default :data:`NEAR_DEGENERACY_TOL` = 0.02), raised by the noise
    *Near* degenerate: the element's weights are ratios of a small volume,
    area or length, so measurement errors are amplified by about ``1 /
    measure``.  The threshold actually used is ``max(near_tol, noise
    floor)``, where the floor is what an exactly degenerate element reads
    under the element's own record sigmas (:func:`noise_floor`): a flat
    tetrahedron's Cayley-Menger volume from distances with relative error
    ``s`` reads ``0.75 sqrt(s)`` (median over random flat sets), so the floor
    of a distance-based measure is ``1.5 sqrt(s)``; measures linear in the
    errors (angle-based volumes, horizontal extents) use ``3 s``.

What ``degenerate=`` does with a near-degenerate element:

``"weight"`` (default)
    Keep it, rows scaled by ``min(1, measure / threshold)`` (listed in
    ``weighted`` with the factor); the structure (which rows exist) is the
    same as at a generic placement, so a structural replay agrees.
``"skip"``
    Drop it; listed in ``skipped``; one :class:`DegenerateGeometryWarning`
    per builder call counts them.
``"raise"``
    :class:`DegenerateGeometryError` naming the element by labels.

Orthonormal null-space elements (``"nullspace"`` displacement constraints,
``"nullspace"`` gravity weights, the tetrahedral null space of ``S``) are
never near degenerate: a unit null vector ``mu`` of the measured matrix
``E + N`` leaves the residual ``mu^T E = -mu^T N`` on the true geometry, at
most the measurement error whatever the thickness, so they are kept at full
weight; their thickness only decides the null-space dimension (``tol``).

Repair.  A builder's output never fails :meth:`ConstraintBatch.validate`:
weights whose sum is off by rounding (at most :data:`REPAIR_TOL` of the
largest weight) are projected onto the sum-zero subspace; anything else
(non-finite, all zero, off by more) is dropped, listed in ``skipped`` and
counted in the warning.
"""

from __future__ import annotations

import warnings
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field

import numpy as np

from .._utils.checks import choice
from ..exceptions import DegenerateGeometryError, DegenerateGeometryWarning, InputError
from ..measurements import Measurements

__all__ = ["DEGENERATE_POLICIES", "DEFAULT_POLICY", "NEAR_DEGENERACY_TOL", "REPAIR_TOL", "BuilderResult",
           "Degeneracy", "noise_floor", "relative_sigma", "repair_weights", "repair_blocks"]

#: Values of the builders' ``degenerate`` option.
DEGENERATE_POLICIES = ("raise", "skip", "weight")
#: The builders' default: noisy data never fail on near-degenerate elements, and the structure is kept.
DEFAULT_POLICY = "weight"
#: Measure below which an element is near degenerate (before the noise floor).  4.4 % of uniformly random
#: tetrahedra fall below it (2.2 % below 0.01, 11 % below 0.05); chen2022 Fig. 2's flat tetrahedron
#: (6, 2, 3, 4) reads 0.086 by its unit rays, 0.062 by volume, and stays above at 0.01 rad noise.
NEAR_DEGENERACY_TOL = 0.02
#: Largest relative zero-sum defect that :func:`repair_weights` treats as rounding.
REPAIR_TOL = 1e-6


@dataclass
class BuilderResult:
    """Constraints of a builder with what it skipped, down-weighted and built from exact degeneracies.

    Iterating (``for b in result``), ``len``, indexing and ``+`` with a list
    go over ``batches``, so code written for a list of batches keeps working.

    Attributes
    ----------
    batches : list of ConstraintBatch
    skipped : list
        Element keys (module docstring) left out: by ``skip=``, by
        ``degenerate="skip"`` (or ``"weight"`` for exactly degenerate
        elements without a degenerate branch), or as invalid.
    weighted : dict
        Element key -> row factor applied by ``degenerate="weight"``.
    degenerate : list
        Element keys that took an exact degenerate branch (their constraints
        hold only if the degeneracy is exact).
    """

    batches: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    weighted: dict = field(default_factory=dict)
    degenerate: list = field(default_factory=list)

    @property
    def n_constraints(self) -> int:
        """Total number of constraints."""
        return sum(b.m for b in self.batches)

    def __iter__(self):
        return iter(self.batches)

    def __len__(self) -> int:
        return len(self.batches)

    def __getitem__(self, i):
        return self.batches[i]

    def __add__(self, other) -> list:
        return self.batches + list(other)

    def __radd__(self, other) -> list:  # ``batches_list + result`` as with the old list
        return list(other) + self.batches


class Degeneracy:
    """The bookkeeping of one builder call: policy, forced skips, and what happened to each element.

    Parameters
    ----------
    policy : {"raise", "skip", "weight"}
    near_tol : float
        :data:`NEAR_DEGENERACY_TOL` by default.
    skip : collection of keys, optional
        Elements to leave out whatever the data.
    labels : sequence
        Node labels, for messages.
    builder : str
        Name in warnings.

    Examples
    --------
    >>> d = Degeneracy("skip", 0.02, skip=[("tetrahedron", 1)], labels=["a", "b"], builder="demo")
    >>> d.forced(("tetrahedron", 1)), d.judge(("tetrahedron", 0), 0.5, 0.02, [0, 1], "tetrahedron")
    (True, 1.0)
    >>> d.judge(("tetrahedron", 2), 0.001, 0.02, [0, 1], "tetrahedron") is None, d.skipped
    (True, [('tetrahedron', 1), ('tetrahedron', 2)])
    """

    def __init__(self, policy: str, near_tol: float, *, skip: Collection | None = None, labels: Sequence = (),
                 builder: str = "builder") -> None:
        choice(policy, "degenerate", DEGENERATE_POLICIES)
        if not (0 < near_tol < 1):
            raise InputError(f"near_tol: expected a value in (0, 1), got {near_tol!r}")
        self.policy, self.near_tol, self.labels, self.builder = policy, float(near_tol), labels, builder
        self.skip = _skip_set(skip)
        self.skipped: list = []
        self.weighted: dict = {}
        self.degenerate: list = []
        self.by_policy: set = set()  # skipped as (near) degenerate
        self.by_repair: set = set()  # skipped as invalid output

    def forced(self, key: tuple) -> bool:
        """True (and recorded) when ``skip=`` names ``key``."""
        if self.skip and (key in self.skip or (key[0] == "gravity" and key[:2] in self.skip)):
            self.skipped.append(key)
            return True
        return False

    def forced_mask(self, keys: Sequence[tuple]) -> np.ndarray:
        """Vectorized :meth:`forced` (all False, and fast, without ``skip=``)."""
        if not self.skip:
            return np.zeros(len(keys), bool)
        return np.array([self.forced(k) for k in keys], dtype=bool)

    def name(self, nodes: Sequence[int]) -> list:
        """Labels of internal node indices."""
        return [self.labels[v] for v in nodes]

    def judge(self, key: tuple, measure: float, threshold: float, nodes: Sequence[int], what: str,
              exact: bool = False) -> float | None:
        """Row factor for an element with degeneracy ``measure`` (None: skip it).

        ``threshold`` is the near-degeneracy threshold in use (``near_tol``
        raised by the noise floor); ``exact`` marks an exactly degenerate
        element without a degenerate branch, which ``"weight"`` skips.
        """
        if measure >= threshold and not exact:
            return 1.0
        if self.policy == "raise":
            state = "degenerate" if exact else "near-degenerate"
            raise DegenerateGeometryError(
                f"{what} (nodes {self.name(nodes)}) is {state}: degeneracy measure {measure:.3g} below "
                f"{threshold:.3g} (0 = degenerate, 1 = regular); its constraint would amplify measurement "
                f"errors about {1 / max(measure, 1e-300):.3g}-fold.  Use degenerate='weight' (down-weight) or "
                f"'skip' (drop)", key, self.name(nodes), measure)
        if self.policy == "skip" or exact:
            self.skipped.append(key)
            self.by_policy.add(key)
            return None
        factor = max(measure, 0.0) / threshold
        self.weighted[key] = factor
        return factor

    def invalid(self, keys: Sequence[tuple]) -> None:
        """Record elements dropped because their weights could not be repaired."""
        self.skipped += list(keys)
        self.by_repair.update(keys)

    def finish(self, result: BuilderResult) -> BuilderResult:
        """Copy the records into ``result`` and warn once with the counts."""
        # an element reached twice (overlapping cliques) is listed once, in first-seen order
        result.skipped += [k for k in dict.fromkeys(self.skipped) if k not in set(result.skipped)]
        result.weighted.update(self.weighted)
        result.degenerate += [k for k in dict.fromkeys(self.degenerate) if k not in set(result.degenerate)]
        if self.by_policy or self.by_repair:
            parts = []
            if self.by_policy:
                parts.append(f"{len(self.by_policy)} degenerate or near-degenerate element(s) skipped "
                             f"(degenerate={self.policy!r})")
            if self.by_repair:
                parts.append(f"{len(self.by_repair)} element(s) with unusable weights dropped")
            warnings.warn(f"{self.builder}: " + "; ".join(parts) + "; their keys are in the result's `skipped`",
                          DegenerateGeometryWarning, stacklevel=3)
        return result


def _skip_set(skip) -> frozenset:
    if skip is None:
        return frozenset()
    if isinstance(skip, (str, bytes)) or not isinstance(skip, Collection):
        raise InputError("skip: expected a collection of element keys (tuples)")
    out = set()
    for k in skip:
        if not isinstance(k, tuple) or not k:
            raise InputError(f"skip: expected element keys (tuples such as ('tetrahedron', 0)), got {k!r}")
        out.add(tuple(tuple(x) if isinstance(x, list) else x for x in k))
    return frozenset(out)


def relative_sigma(measurements: Measurements) -> np.ndarray:
    """Relative standard error of every record, by global id (0 where unknown).

    Angles (radians), ratios and bearings are relative already; distances
    and relative positions are divided by their length.  Cached on the
    measurements.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> from optloc.measurements import simulate
    >>> meas = simulate(random_network(20, sensors="angle", seed=0), {"angle": 0.01}, seed=0)
    >>> float(relative_sigma(meas).max())
    0.01
    """
    cache = measurements._cache
    if "relative_sigma" not in cache:
        parts = []
        for kind, t in measurements.tables.items():
            s = np.nan_to_num(np.asarray(t.sigma, float), nan=0.0)
            if kind == "distance":
                s = s / np.abs(t.value)
            elif kind == "relative_position":
                s = s / np.linalg.norm(t.value, axis=1)
            parts.append(np.where(np.isfinite(s), s, 0.0))
        cache["relative_sigma"] = np.concatenate(parts) if parts else np.zeros(0)
    return cache["relative_sigma"]


def noise_floor(sigma: np.ndarray | float, kind: str) -> np.ndarray | float:
    """What an exactly degenerate element's measure reads under relative noise ``sigma``.

    ``kind="sqrt"``: measures from Cayley-Menger determinants of distances
    (``1.5 sqrt(sigma)``: twice the median 0.75 sqrt(sigma) of flat sets);
    ``kind="linear"``: measures linear in the errors (``3 sigma``).

    Examples
    --------
    >>> round(noise_floor(1e-4, "sqrt"), 6), noise_floor(0.01, "linear")
    (0.015, 0.03)
    """
    s = np.asarray(sigma, float)
    out = 1.5 * np.sqrt(s) if kind == "sqrt" else 3.0 * s
    return float(out) if out.ndim == 0 else out


def repair_weights(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project scalar weights ``(m, k)`` onto ``sum = 0`` where the defect is rounding; mask of the others.

    Examples
    --------
    >>> w, bad = repair_weights(np.array([[1.0, -1.0 + 1e-12], [1.0, -0.5]]))
    >>> float(abs(w[0].sum())) < 1e-15, bad.tolist()
    (True, [False, True])
    """
    w = np.asarray(w, float)
    if not w.size:
        return w, np.zeros(w.shape[0], bool)
    scale = np.abs(w).max(axis=1)
    total = w.sum(axis=1)
    bad = ~np.isfinite(w).all(axis=1) | (scale == 0) | ~(np.abs(total) <= REPAIR_TOL * scale)
    return w - (total / w.shape[1])[:, None], bad


def repair_blocks(b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`repair_weights` for blocks ``(m, k, r, 3)``: subtract the mean block where the defect is rounding.

    Examples
    --------
    >>> blocks, bad = repair_blocks(np.array([[[[1.0, 0, 0]], [[-1.0, 0, 0]]]]))
    >>> bad.tolist()
    [False]
    """
    b = np.asarray(b, float)
    if not b.size:
        return b, np.zeros(b.shape[0], bool)
    m, k = b.shape[:2]
    flat = b.reshape(m, k, -1)
    scale = np.abs(flat).max(axis=(1, 2))
    total = flat.sum(axis=1)
    bad = ~np.isfinite(flat).all(axis=(1, 2)) | (scale == 0) | ~(np.abs(total).max(axis=1) <= REPAIR_TOL * scale)
    return b - (total / k).reshape(m, 1, *b.shape[2:]), bad

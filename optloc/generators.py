"""Random and paper networks (every random choice from ``seed``)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from scipy.spatial import cKDTree

from ._utils.checks import as_seed_rng
from .data_types import Seed
from .exceptions import InputError
from .geometry import random_rotations
from .measurements import simulate
from .network import SENSOR_KINDS, Network
from .system import ConstraintSystem

__all__ = ["random_network", "random_geometric_edges", "corrupt_constraints", "DENSIFY_ATTEMPTS"]

#: Densifications :func:`random_network` tries before it gives up on a localizable network.
DENSIFY_ATTEMPTS = 6


def random_geometric_edges(points: np.ndarray, degree: float, min_degree: int = 0) -> np.ndarray:
    """Edges of the geometric graph whose radius gives about ``degree`` neighbours.

    The radius comes from the volume of the points' bounding box and is then
    adjusted from the realized mean degree (boundary nodes have fewer
    neighbours).  Each node is also joined to its ``min_degree`` nearest
    points, so boundary nodes are not left with too few neighbours.
    """
    n = len(points)
    tree = cKDTree(points)
    vol = float(np.prod(np.ptp(points, axis=0)))
    r = (3.0 * degree * vol / (4.0 * np.pi * max(n - 1, 1))) ** (1.0 / 3.0)
    for _ in range(3):
        pairs = tree.query_pairs(r, output_type="ndarray")
        mean = 2.0 * len(pairs) / n
        if mean <= 0:
            r *= 2.0
            continue
        r *= (degree / mean) ** (1.0 / 3.0)
    pairs = tree.query_pairs(r, output_type="ndarray")
    if min_degree > 0:
        _, nn = tree.query(points, k=min(min_degree, n - 1) + 1)
        knn = np.stack([np.repeat(np.arange(n), nn.shape[1] - 1), nn[:, 1:].ravel()], axis=1)
        pairs = np.unique(np.sort(np.concatenate([pairs.reshape(-1, 2), knn]), axis=1), axis=0)
    return pairs


def random_network(
    n_free: int,
    *,
    n_anchors: int = 4,
    degree: float = 10.0,
    min_degree: int = 6,
    sensors: str | Mapping[str, float] = "mixed",
    seed: Seed = None,
    size: float = 100.0,
    localizable: bool = True,
    radius: float | None = None,
    gravity: float = 0.0,
) -> Network:
    """A random geometric network in a cube with random local frames.

    By default the network is one that its own checker calls localizable:
    when the displacement constraints of its noise-free measurements leave a
    free node unlocated, the graph is densified (``degree`` times 1.25 and
    ``min_degree + 2``, same positions, anchors, sensor kinds and frames)
    and checked again, up to :data:`DENSIFY_ATTEMPTS` times; the mean degree
    of the result can therefore exceed ``degree`` (mixed sensors need about
    18-20).  Each attempt costs one noise-free build and one sparse
    factorization (about 50 s in all at 10^4 free nodes on 2 cores).  Pass
    ``localizable=False`` for the plain random geometric graph (e.g. to
    study unlocalizable networks).

    Parameters
    ----------
    n_free : int
        Number of free nodes.
    n_anchors : int
        Number of anchors (at least 4: displacement constraints are invariant
        under every affine map, so anchors must not be coplanar).  Anchors are
        the nodes nearest to the cube's corners, so they are spread out and
        not coplanar.
    degree : float
        Target mean degree.
    min_degree : int
        Every node is joined to at least its ``min_degree`` nearest nodes.
    sensors : str or mapping
        ``"mixed"`` (the five kinds in equal shares), one kind for all nodes,
        or a mapping kind -> share.
    seed : None, int or numpy.random.Generator
        Source of positions, sensor kinds and frames.
    size : float
        Edge length of the cube.
    localizable : bool
        Densify until every free node is localizable (see above).
    radius : float, optional
        Join every pair closer than ``radius`` (the unit-disk graph), plus
        each node's ``min_degree`` nearest, instead of aiming at ``degree``;
        densification then grows the radius by 1.25^(1/3) per attempt.
    gravity : float
        Share of the nodes that know the gravity direction in their frame
        (``knows_gravity``; the simulator gives them a ``gravity`` record).

    Returns
    -------
    Network

    Raises
    ------
    InputError
        Bad sizes or shares, or ``localizable`` set and no densification
        within :data:`DENSIFY_ATTEMPTS` gave a localizable network.

    Examples
    --------
    >>> net = random_network(50, seed=0)
    >>> net.n, int(net.anchors.sum())
    (54, 4)
    >>> sparse = random_network(100, seed=0, localizable=False)  # the plain geometric graph
    >>> len(sparse.edges) < len(random_network(100, seed=0).edges)
    True
    >>> disk = random_network(30, seed=1, radius=40.0, min_degree=0, localizable=False, gravity=0.5)
    >>> e = disk.edges
    >>> bool((np.linalg.norm(disk.positions[e[:, 0]] - disk.positions[e[:, 1]], axis=1) < 40.0).all())
    True
    >>> int(disk.knows_gravity.sum())
    17
    """
    if n_free < 1:
        raise InputError(f"n_free: expected at least 1, got {n_free}")
    if n_anchors < 4:
        raise InputError(f"n_anchors: expected at least 4 non-coplanar anchors, got {n_anchors}")
    if radius is not None and not (np.isfinite(radius) and radius > 0):
        raise InputError(f"radius: expected a positive number, got {radius!r}")
    if not 0.0 <= gravity <= 1.0:
        raise InputError(f"gravity: expected a share in [0, 1], got {gravity!r}")
    rng = as_seed_rng(seed)
    n = n_free + n_anchors
    pos = rng.uniform(0.0, size, (n, 3))
    # first the four corners of a regular tetrahedron, then the other four
    corners = size * np.array([[0, 0, 0], [1, 1, 0], [1, 0, 1], [0, 1, 1],
                               [1, 1, 1], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    targets = np.concatenate([corners, rng.uniform(0, size, (max(n_anchors - 8, 0), 3))])[:n_anchors]
    anchors = np.zeros(n, bool)
    for t in targets:
        d = np.linalg.norm(pos - t, axis=1)
        d[anchors] = np.inf
        anchors[int(np.argmin(d))] = True
    kinds = _sensor_kinds(sensors, n, rng)
    frames = random_rotations(n, rng)
    knows_g = np.zeros(n, bool)
    if gravity > 0:  # no draw otherwise: a caller's generator stream is unchanged by the default
        knows_g[rng.permutation(n)[: int(round(gravity * n))]] = True
    for attempt in range(DENSIFY_ATTEMPTS + 1):
        if radius is None:
            edges = random_geometric_edges(pos, degree * 1.25**attempt, min_degree + 2 * attempt)
        else:
            edges = _disk_edges(pos, radius * 1.25 ** (attempt / 3), min_degree + 2 * attempt)
        net = Network(pos, edges, anchors=anchors, sensors=kinds, frames=frames, knows_gravity=knows_g)
        if not localizable or _localizable(net):
            return net
    raise InputError(f"random_network: no localizable network within {DENSIFY_ATTEMPTS} densifications "
                     f"(mean degree up to {degree * 1.25**DENSIFY_ATTEMPTS:.0f}); pass more anchors, a larger "
                     f"degree, or localizable=False")


def _disk_edges(points: np.ndarray, radius: float, min_degree: int) -> np.ndarray:
    """Pairs closer than ``radius``, plus each point's ``min_degree`` nearest."""
    n = len(points)
    tree = cKDTree(points)
    pairs = tree.query_pairs(radius, output_type="ndarray").reshape(-1, 2)
    if min_degree > 0 and n > 1:
        _, nn = tree.query(points, k=min(min_degree, n - 1) + 1)
        knn = np.stack([np.repeat(np.arange(n), nn.shape[1] - 1), nn[:, 1:].ravel()], axis=1)
        pairs = np.unique(np.sort(np.concatenate([pairs, knn]), axis=1), axis=0)
    return pairs


def _localizable(net: Network) -> bool:
    """Do the noise-free displacement constraints of ``net`` pass the closed form's nonsingularity test?

    One sparse factorization of ``M_ff`` (a suspect factor counts as
    unlocalizable: the cost of a false alarm is one more densification).
    """
    from .constraints.displacement import displacement_constraints
    from .linalg.factor import factor_spd
    from .linalg.tolerances import RANK_RTOL

    batches = [b for b in displacement_constraints(simulate(net)).batches if b.m]
    if not batches:
        return False
    part = ConstraintSystem(batches, net.n).anchored(net.anchors).partition
    return not factor_spd(part.M_ff if part.K_ff is None else part.K_ff).suspect(RANK_RTOL)
def _sensor_kinds(sensors, n: int, rng: np.random.Generator) -> list:
    if isinstance(sensors, str) and sensors != "mixed":
        if sensors not in SENSOR_KINDS:
            raise InputError(f"sensors: expected 'mixed', a kind in {list(SENSOR_KINDS)} or a mapping, got {sensors!r}")
        return [sensors] * n
    shares = dict.fromkeys(SENSOR_KINDS, 1.0) if sensors == "mixed" else dict(sensors)
    bad = set(shares) - set(SENSOR_KINDS)
    if bad:
        raise InputError(f"sensors: unknown kind {sorted(bad)[0]!r}")
    kinds = list(shares)
    p = np.array([shares[k] for k in kinds], float)
    if (p < 0).any() or p.sum() <= 0:
        raise InputError("sensors: shares must be non-negative and not all zero")
    return [kinds[c] for c in rng.choice(len(kinds), size=n, p=p / p.sum())]


def corrupt_constraints(system: ConstraintSystem, fraction: float, *, size: float = 0.3, seed: Seed = None
                        ) -> ConstraintSystem:
    """A copy of a scalar-weight system with gross errors in a share of its constraints.

    In each chosen constraint, ``size * max|w|`` moves from one weight to
    another, so the weights still sum to zero (a valid constraint) but the
    true positions leave a residual ``size * max|w| * (p_j - p_k)``: an
    outlier of the size of the network where noise leaves a small residual.
    Used to test robust losses.

    Parameters
    ----------
    system : ConstraintSystem
        Scalar-weight constraints.
    fraction : float
        Probability that a constraint is corrupted, in ``[0, 1]``.
    size : float
        Moved weight as a multiple of the constraint's largest weight.
    seed : int, numpy.random.Generator or None

    Returns
    -------
    ConstraintSystem

    Examples
    --------
    >>> from optloc import ConstraintSystem, displacement_constraints, simulate
    >>> net = random_network(30, seed=0)
    >>> s = ConstraintSystem(displacement_constraints(simulate(net, seed=1)).batches, net.n)
    >>> bad = corrupt_constraints(s, 1.0, seed=2)
    >>> bad.n_constraints == s.n_constraints, bool(abs(bad.residuals(net.positions)).max() > 1)
    (True, True)
    """
    from .constraints.base import ConstraintBatch
    from .system import ConstraintSystem

    if not system.is_scalar:
        raise InputError("corrupt_constraints: expected scalar-weight constraints, got block constraints")
    if not 0.0 <= float(fraction) <= 1.0:
        raise InputError(f"fraction: expected a value in [0, 1], got {fraction!r}")
    rng = as_seed_rng(seed)
    out = []
    for b in system.batches:
        w = b.weights.copy()
        rows = np.flatnonzero(rng.random(b.m) < fraction)
        j = rng.integers(b.k, size=rows.size)
        k = (j + 1 + rng.integers(b.k - 1, size=rows.size)) % b.k  # a second, different slot
        delta = size * np.abs(w[rows]).max(axis=1)
        w[rows, j] += delta
        w[rows, k] -= delta
        out.append(ConstraintBatch(b.nodes, weights=w, source=b.source, owner=b.owner))
    return ConstraintSystem(out, system.n, labels=system.labels, dedupe=False)

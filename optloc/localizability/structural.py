"""The verdict noise cannot flip: exact rank tests at random placements of the same records.

Under noise every row of a displacement constraint still sums to zero, but
noisy rows are no longer consistent with one another, so the directions that
exact rows leave free (for instance the affine motions left by three
anchors) are weakly penalized instead of free: ``M_ff`` is merely
ill-conditioned and no threshold on it can tell "badly conditioned" from
"not localizable".  Localizability is a property of the graph, the sensor
kinds, the anchors, the records measured and the construction of the
constraints, not of the noise; so it is decided where the noise is absent:

1. draw a placement: anchors at their given positions, free nodes uniform in
   the box of the anchors and the known or estimated positions (each side at
   least :data:`MIN_ASPECT` of the longest), local frames uniform on SO(3);
   with constraint rows given directly in the problem, the placement is
   projected onto their solution set;
2. evaluate the very same records there, without noise
   (:meth:`~optloc.measurements.Measurements.replay`);
3. rebuild the constraints with the same builders, options and skipped
   elements (the ``rebuild`` callable, e.g.
   :meth:`optloc.pipeline.Assembly.rebuild`), and run the exact rank test
   (:func:`~optloc.linalg.nullspace.rf_nullspace`).

A free node is localizable when it is localizable in every draw (generic
properties hold for almost every placement, so the draws agree unless a
placement is unlucky; their agreement is reported).  Exact coplanar or
colinear arrangements in the data are exactly what a random placement does
not reproduce: networks localizable only through them are told apart by the
caller, which keeps the test at the data when the data are exact
(:func:`is_exact`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse.linalg as spla

from .._utils.checks import as_seed_rng
from ..data_types import Seed
from ..exceptions import InputError
from ..geometry import random_rotations
from ..linalg.nullspace import rf_nullspace
from ..linalg.tolerances import NODE_TOL, RANK_RTOL
from ..measurements import Measurements
from ..system import ConstraintSystem
from .report import LocalizabilityReport, TestResult

__all__ = ["PlacementVerdict", "placement_verdict", "random_placement", "is_exact", "apply_placement_verdict", "DRAWS",
           "MIN_ASPECT"]

#: Random placements per verdict (a node is localizable only if it is in every one).
DRAWS = 3
#: Each side of the box free nodes are drawn in is at least this share of its longest side,
#: so coplanar anchors do not confine the free nodes to their plane.
MIN_ASPECT = 0.5
#: Relative residual above which a placement is not in the solution set of the user's rows.
USER_ROWS_RTOL = 1e-8


@dataclass
class PlacementVerdict:
    """Exact rank tests of the same construction at random placements.

    Attributes
    ----------
    free : numpy.ndarray
        Free node indices.
    localizable : numpy.ndarray of bool
        Per free node: localizable by the linear constraints in every draw.
    nullities : list of int
        ``dim Null(R_f)`` per draw.
    unlocalizable_nodes : list
        Labels of the free nodes unlocalizable in some draw.
    varying_nodes : list
        Labels of the free nodes whose verdict differs between draws.
    freedom : dict
        Label -> largest freedom over the draws (1..3).
    rank, expected_rank : int
        Of ``R_f`` in the draw with the largest nullity.
    complete : bool
        Every null-space search completed.
    user_rows : str
        ``"none"``, ``"inside"`` (placements drawn in the solution set of the
        constraints given directly) or ``"outside"`` (that set is empty or
        could not be reached: those rows are outside the guarantee).
    placements : list of (positions, frames)
        The draws, for replays (e.g. the measurement-Jacobian verdict).
    """

    free: np.ndarray
    localizable: np.ndarray
    nullities: list
    unlocalizable_nodes: list
    varying_nodes: list
    freedom: dict
    rank: int
    expected_rank: int
    complete: bool
    user_rows: str = "none"
    placements: list = field(default_factory=list, repr=False)

    @property
    def all_localizable(self) -> bool:
        """Every free node localizable in every draw."""
        return bool(self.localizable.all()) and self.complete

    def unlocalizable_mask(self, n: int) -> np.ndarray:
        """Boolean mask of length ``n`` of the free nodes unlocalizable in some draw."""
        mask = np.zeros(n, bool)
        mask[self.free[~self.localizable]] = True
        return mask

    @property
    def draws(self) -> int:
        """Number of placements."""
        return len(self.nullities)

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {"localizable": self.all_localizable, "draws": self.draws, "nullities": list(self.nullities),
                "unlocalizable_nodes": list(self.unlocalizable_nodes), "varying_nodes": list(self.varying_nodes),
                "user_rows": self.user_rows, "complete": self.complete}


def is_exact(measurements: Measurements | None) -> bool:
    """Are the measurements exact (every record's sigma is 0)?

    A record without a sigma (NaN) counts as noisy: real data are.  No
    measurements at all (constraints given directly) count as exact.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> from optloc.measurements import simulate
    >>> net = random_network(20, sensors="distance", seed=0, localizable=False)
    >>> is_exact(simulate(net, seed=0)), is_exact(simulate(net, {"distance": 0.01}, seed=0))
    (True, False)
    """
    if measurements is None:
        return True
    return all(bool((t.sigma == 0).all()) for t in measurements.tables.values())


def random_placement(positions: np.ndarray, anchors: np.ndarray, rng: np.random.Generator, *,
                     user_rows: ConstraintSystem | None = None) -> tuple[np.ndarray, np.ndarray, bool]:
    """A random placement of the free nodes around fixed anchors.

    Parameters
    ----------
    positions : numpy.ndarray, shape (n, 3)
        Anchor positions in the anchor rows; other rows known or estimated
        positions, or NaN: only their box is used.
    anchors : numpy.ndarray of bool, shape (n,)
    rng : numpy.random.Generator
    user_rows : ConstraintSystem, optional
        Constraints given directly: the placement is projected (least
        squares, minimum change) onto their solution set with the anchors fixed.

    Returns
    -------
    positions : numpy.ndarray, shape (n, 3)
    frames : numpy.ndarray, shape (n, 3, 3)
        Uniform on SO(3).
    inside : bool
        The placement satisfies ``user_rows`` (True without user rows).

    Examples
    --------
    >>> pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [np.nan] * 3])
    >>> p, q, inside = random_placement(pos, np.array([1, 1, 1, 0], bool), np.random.default_rng(0))
    >>> bool(np.allclose(p[:3], pos[:3])), bool(p[3, 2] != 0), q.shape
    (True, True, (4, 3, 3))
    """
    n = positions.shape[0]
    known = positions[np.isfinite(positions).all(axis=1)]
    if known.size:
        lo, hi = known.min(axis=0), known.max(axis=0)
    else:
        lo, hi = np.zeros(3), np.ones(3)
    side = hi - lo
    longest = float(side.max()) if side.max() > 0 else 1.0
    pad = np.maximum(MIN_ASPECT * longest - side, 0.0) / 2
    lo, hi = lo - pad, hi + pad
    out = rng.uniform(lo, hi, (n, 3))
    out[anchors] = positions[anchors]
    inside = True
    if user_rows is not None and user_rows.n_rows:
        out, inside = _project(user_rows, anchors, out)
    return out, random_rotations(n, rng), inside


def _project(rows: ConstraintSystem, anchors: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, bool]:
    """Smallest change of the free coordinates that satisfies ``rows`` (LSQR from zero: minimum norm)."""
    free_cols = np.repeat(~anchors, 3)
    r = rows.R.tocsc()
    rf = r[:, free_cols]
    rhs = -(r @ p.reshape(-1))
    d = spla.lsqr(rf, rhs, atol=1e-14, btol=1e-14, iter_lim=20 * rf.shape[1] + 100)[0]
    x = p.reshape(-1).copy()
    x[free_cols] += d
    scale = float(np.abs(r).sum(axis=1).max()) * max(float(np.abs(p).max()), 1.0)
    inside = float(np.abs(r @ x).max()) <= USER_ROWS_RTOL * scale
    return x.reshape(-1, 3), inside


def placement_verdict(measurements: Measurements | None, rebuild: Callable[[Measurements | None], ConstraintSystem],
                      positions: np.ndarray, anchors: np.ndarray, *, user_rows: ConstraintSystem | None = None,
                      draws: int = DRAWS, seed: Seed = 0, rank_tolerance: float = RANK_RTOL,
                      node_tolerance: float = NODE_TOL) -> PlacementVerdict:
    """Localizability of the same records and construction at random placements (module docstring).

    Parameters
    ----------
    measurements : Measurements or None
        The records (their values are not used).  None: constraints given
        directly only.
    rebuild : callable
        ``rebuild(measurements) -> ConstraintSystem``: the same builders, options
        and skipped elements, applied to other values of the same records,
        plus the user's rows.
    positions : numpy.ndarray, shape (n, 3)
        Anchor positions (anchor rows), and known or estimated positions
        elsewhere (NaN allowed) for the box.
    anchors : numpy.ndarray of bool
    user_rows : ConstraintSystem, optional
        The constraints given directly (placements are drawn in their solution set).
    draws : int
        Number of placements (:data:`DRAWS`).
    seed : None, int or numpy.random.Generator
        Source of the placements (default 0: the verdict is reproducible).
    rank_tolerance, node_tolerance : float
        As in :func:`~optloc.localizability.check_localizability`.

    Returns
    -------
    PlacementVerdict

    Examples
    --------
    Three anchors leave the affine motions off their plane free, noise or not:

    >>> from optloc.constraints import displacement_constraints
    >>> from optloc.generators import random_network
    >>> from optloc.measurements import simulate
    >>> net = random_network(30, seed=1, sensors="relative_position")
    >>> meas = simulate(net, {"relative_position": 0.1}, seed=2)
    >>> def rebuild(m):
    ...     return ConstraintSystem(displacement_constraints(m).batches, net.n)
    >>> v = placement_verdict(meas, rebuild, net.positions, net.anchors)
    >>> v.all_localizable, v.nullities
    (True, [0, 0, 0])
    >>> three = net.anchors.copy(); three[np.flatnonzero(three)[0]] = False
    >>> placement_verdict(meas, rebuild, net.positions, three).all_localizable
    False
    """
    if not isinstance(draws, int) or draws < 1:
        raise InputError(f"draws: expected an integer >= 1, got {draws!r}")
    rng = as_seed_rng(seed)
    anchors = np.asarray(anchors, bool)
    free = np.flatnonzero(~anchors)
    moved_in = np.zeros(free.size, np.int64)  # draws in which each free node moves
    freedom_max = np.zeros(free.size, np.int64)
    nullities, placements, complete, inside_all = [], [], True, True
    worst = None
    labels = None
    for _ in range(draws):
        p, q, inside = random_placement(positions, anchors, rng, user_rows=user_rows)
        inside_all &= inside
        replayed = None if measurements is None else measurements.replay(p, q)
        system = rebuild(replayed)
        labels = system.labels
        ns = rf_nullspace(system.anchored(anchors, p[anchors]), rank_tolerance=rank_tolerance)
        fr = ns.freedom(node_tolerance)
        moved_in += fr > 0
        freedom_max = np.maximum(freedom_max, fr)
        nullities.append(int(ns.nullity))
        complete &= ns.complete
        placements.append((p, q))
        if worst is None or ns.nullity > worst.nullity:
            worst = ns
    ok = moved_in == 0
    varying = (moved_in > 0) & (moved_in < draws)
    return PlacementVerdict(
        free=free, localizable=ok, nullities=nullities,
        unlocalizable_nodes=[labels[i] for i in free[~ok]],
        varying_nodes=[labels[i] for i in free[varying]],
        freedom={labels[i]: int(f) for i, f in zip(free[~ok], freedom_max[~ok])},
        rank=worst.rank, expected_rank=worst.expected_rank, complete=complete,
        user_rows="none" if user_rows is None or not user_rows.n_rows else ("inside" if inside_all else "outside"),
        placements=placements)


def apply_placement_verdict(report: LocalizabilityReport, verdict: PlacementVerdict, *,
                            exact_only: Sequence = ()) -> LocalizabilityReport:
    """Make a report of noisy data follow the placement verdict (the rank at the data becomes a figure).

    Parameters
    ----------
    report : LocalizabilityReport
        The check at the data (:func:`~optloc.localizability.check_localizability`).
    verdict : PlacementVerdict
    exact_only : sequence of labels
        Free nodes localizable at the true geometry but not at random placements.

    Returns
    -------
    LocalizabilityReport
        ``report``, changed in place: verdict, nodes, freedom, rank and nullity
        from ``verdict``; the test at the data kept as ``"rank_at_data"``.

    Examples
    --------
    >>> from optloc.pipeline import check_problem
    >>> from optloc.io import Problem
    >>> from optloc.generators import random_network
    >>> rep = check_problem(Problem(random_network(30, seed=0), noise={"distance": 0.01}), tests=["rank"])
    >>> rep.basis, rep.localizable, "rank_at_data" in rep.tests
    ('random placements', True, True)
    """
    at_data = report.tests.pop("rank", None)
    if at_data is not None:
        at_data.note = ("noisy rows are inconsistent, so the rank at the data does not decide: "
                        "directions that exact rows leave free are only weakly penalized")
        at_data.name = "rank_Rf_at_data"
        report.tests["rank_at_data"] = at_data
    report.tests["rank"] = TestResult(
        "rank_Rf_random_placements", verdict.all_localizable,
        {"draws": verdict.draws, "nullities": verdict.nullities, "rank": verdict.rank,
         "expected_rank": verdict.expected_rank, "user_rows": verdict.user_rows},
        "fang2020 Theorem 1; chen2022 Theorem 1, Lemma 4 (at noise-free random placements)",
        "" if verdict.all_localizable else f"{len(verdict.unlocalizable_nodes)} free node(s) move with the null space "
        "at a random placement", list(verdict.unlocalizable_nodes))
    report.localizable = verdict.all_localizable
    report.unlocalizable_nodes = list(verdict.unlocalizable_nodes)
    report.freedom = dict(verdict.freedom)
    report.rank, report.expected_rank = verdict.rank, verdict.expected_rank
    report.nullity = max(verdict.nullities)
    report.complete = verdict.complete
    report.basis = "random placements"
    report.exact_only_nodes = list(exact_only)
    report.notes.append(f"noisy measurements: the verdict is the exact rank test of the same records and "
                        f"construction at {verdict.draws} noise-free random placements")
    if verdict.varying_nodes:
        report.notes.append(f"the placements disagree on {len(verdict.varying_nodes)} node(s); they are counted "
                            "unlocalizable")
    if verdict.user_rows == "outside":
        report.notes.append("the constraints given directly have no solution with these anchors at a placement: "
                            "they are outside the guarantee of this verdict")
    return report

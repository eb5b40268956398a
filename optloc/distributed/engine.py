"""Partitioned execution of ADMM, the gradient law and two-level CG: in-process or on MPI.

The free nodes are split into ``P`` partitions (:func:`partition_nodes`).
Partition ``p`` owns its nodes and holds every constraint touching one of
them (constraints across a cut are held by both sides and computed
redundantly, so one exchange per round suffices); the other free members of
those constraints are its **halo**.  :class:`Part` exposes one round::

    round(halo values) -> (local residual partials, outgoing values per partition)

with explicit index lists: ``recv[q]`` (positions in the halo of the nodes
``q`` owns) and ``send[q]`` (positions among the owned nodes of those
``q``'s halo holds), both in increasing global node order.  Under it, the
in-process transport (:class:`InProcessTransport`) routes the values in
memory and sums the partials in partition order; the MPI transport does
``Isend``/``Irecv`` of the halo buffers and one ``Allreduce``.  Both run the
same kernels, so the iterates agree up to summation order.

ADMM rounds are the iterations of :func:`~optloc.distributed.admm.solve_admm`
(fixed ``rho``); its residuals are reported one round late, because the
multiplier update needs the neighbours' new values, so the run stops one
round after the convergence it reports and returns that converged
iterate.  Both methods stop on the error bound of every iterative method
(:mod:`optloc.distributed.base`), evaluated at the values a round starts
from and returned with them; its ``lambda_lower`` is computed centrally, once,
by rank 0 and broadcast (``Transport.computed_once``), unless it is given
(``bounds``: the computation does not scale to 10^6 nodes,
``benchmarks/ENGINE_SCALE.md``).

Each rank checkpoints its state every ``checkpoint_every`` rounds (two
alternating files per rank, written atomically, stamped with fingerprints of
the problem and the partition, and with the method and its settings);
``resume=True`` restarts all partitions from the latest round every rank has
saved.  Whether a checkpoint set can be resumed from is decided collectively
before any rank waits on another: each rank reads and checks its own files,
one ``allgather`` shares the verdicts, and every rank then raises the same
:class:`~optloc.exceptions.CheckpointError` or resumes from the same round.
A failed checkpoint write is shared the same way.

The command line is ``[mpiexec -n P] optloc solve FILE --method admm|gradient
--engine mpi|inprocess`` (:mod:`optloc.cli`); tests simulate rank failures
with a transport of their own (the ``transport`` argument).
"""

from __future__ import annotations

import hashlib
import os
import time
import warnings
import zipfile
from collections.abc import Callable, Mapping, Sequence
from os import PathLike
from pathlib import Path
from typing import Any, Protocol

import networkx as nx
import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike

from .._utils.checks import choice
from ..exceptions import CheckpointError, InputError, OptlocWarning, RankFailure, SolverError
from ..solvers.closed_form import solve_closed_form
from ..solvers.result import INACCURATE, MAX_ITERATIONS, OPTIMAL, Solution
from ..system import AnchoredSystem
from ._schedules import LocalGradient
from .admm import default_rho
from .base import DEFAULT_TOLERANCE
from .blocks import ConstraintBlock
from .coarse import DEFAULT_PART_SIZE, DEFAULT_THRESHOLD, CoarseSpace, coarse_space
from .engine_cg import CGPart
from .spectral import SpectralBounds, anchor_extent, checked_bounds, relative_error_bound

__all__ = ["partition_nodes", "coupling_graph", "Part", "InProcessTransport", "solve_partitioned", "mpi_rank",
           "mpi_allgather", "RankFailure"]


def coupling_graph(anchored: AnchoredSystem) -> sp.csr_matrix:
    """Free-node graph (free nodes in increasing order): two are joined when a constraint touches both.

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> from optloc.system import ConstraintSystem
    >>> b = ConstraintBatch([[0, 1, 2], [2, 3, 4]], weights=[[1., -2, 1]] * 2)
    >>> coupling_graph(ConstraintSystem([b], 5).anchored([0, 4])).toarray().astype(int).tolist()
    [[0, 1, 0], [1, 0, 1], [0, 1, 0]]
    """
    system = anchored.system
    rows, cols, off = [], [], 0
    for b in system.batches:
        rows.append(np.repeat(np.arange(off, off + b.m), b.k))
        cols.append(b.nodes.ravel())
        off += b.m
    inc = sp.csr_matrix((np.ones(sum(r.size for r in rows)), (np.concatenate(rows), np.concatenate(cols))),
                        shape=(off, system.n))
    inc = inc[:, anchored.free]
    g = (inc.T @ inc).tocsr()
    g.setdiag(0)
    g.eliminate_zeros()
    return g


def partition_nodes(anchored: AnchoredSystem, n_parts: int, *, seed: int | np.random.Generator | None = 0
                    ) -> np.ndarray:
    """Partition label per node (anchors get -1): balanced, few cut constraint couplings.

    METIS (``pymetis``, multilevel k-way) when installed; otherwise recursive
    Kernighan-Lin bisection of networkx (balanced halves, slower above ~1e4
    nodes).

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> from optloc.system import ConstraintSystem
    >>> b = ConstraintBatch([[0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4, 5]], weights=[[1., -2, 1]] * 4)
    >>> labels = partition_nodes(ConstraintSystem([b], 6).anchored([0, 5]), 2)
    >>> labels[[0, 5]].tolist(), sorted(np.bincount(labels[1:5]).tolist())
    ([-1, -1], [2, 2])
    """
    free = anchored.free
    n_parts = int(n_parts)
    if not 1 <= n_parts <= max(free.size, 1):
        raise InputError(f"n_parts: expected 1..{free.size} (the free nodes), got {n_parts}")
    g = coupling_graph(anchored)
    labels = np.zeros(free.size, np.int64)
    if n_parts > 1:
        try:
            import pymetis
        except ImportError:
            pymetis = None
        if pymetis is not None:
            adj = pymetis.CSRAdjacency(g.indptr, g.indices) if hasattr(pymetis, "CSRAdjacency") else None
            res = pymetis.part_graph(n_parts, adjacency=adj) if adj is not None else \
                pymetis.part_graph(n_parts, xadj=g.indptr, adjncy=g.indices)
            labels = np.asarray(res[1], np.int64)
        else:
            labels = _kl_recursive(nx.from_scipy_sparse_array(g), n_parts, seed)
    out = np.full(anchored.n, -1, np.int64)
    out[free] = labels
    return out


def _kl_recursive(graph: nx.Graph, n_parts: int, seed) -> np.ndarray:
    labels = np.zeros(graph.number_of_nodes(), np.int64)

    def split(nodes, first, count):
        if count == 1:
            labels[list(nodes)] = first
            return
        left, right = nx.algorithms.community.kernighan_lin_bisection(graph.subgraph(nodes), seed=seed)
        left, right = sorted(left), sorted(right)
        cut = len(nodes) * (count // 2) // count  # sizes proportional to the partitions below
        both = left + right
        split(both[:cut], first, count // 2)
        split(both[cut:], first + count // 2, count - count // 2)

    split(list(graph.nodes), 0, n_parts)
    return labels


class Part:
    """One partition's state and kernels (see module docstring).

    ``labels`` is the partition of every node (-1 for anchors), ``rank`` this
    partition, ``method`` ``"admm"`` or ``"gradient"``.
    """

    def __init__(self, anchored: AnchoredSystem, labels: np.ndarray, rank: int, method: str, rho: float,
                 step: float) -> None:
        system = anchored.system
        self.rank, self.method, self.rho, self.step = rank, method, rho, step
        self.own = np.flatnonzero(labels == rank)
        own_mask = labels == rank
        held = [np.flatnonzero(own_mask[b.nodes].any(axis=1)) for b in system.batches]
        members = np.unique(np.concatenate([system.batches[i].nodes[r].ravel() for i, r in enumerate(held)]
                                           + [np.zeros(0, np.int64)]))
        self.halo = members[(labels[members] >= 0) & ~own_mask[members]]
        self.n_own, self.n_halo = self.own.size, self.halo.size
        lidx = np.full(system.n, -1)
        lidx[np.concatenate([self.own, self.halo])] = np.arange(self.n_own + self.n_halo)
        pa_full = np.zeros((system.n, 3))
        pa_full[anchored.anchors] = anchored.require_positions("solve_partitioned")
        self.blocks = [ConstraintBlock(system.batches[i].select(r), lidx, pa_full) for i, r in enumerate(held)
                       if r.size]
        fi = np.concatenate([bt.fi.ravel() for bt in self.blocks]) if self.blocks else np.zeros(0, int)
        nloc = self.n_own + self.n_halo
        self.slots = np.where(fi >= 0, fi, nloc)
        self.bounds = np.cumsum([0] + [bt.fi.size for bt in self.blocks])
        cols = np.flatnonzero((fi >= 0) & (fi < self.n_own))
        self.own_slots = cols
        self.gather = sp.csr_matrix((np.ones(cols.size), (fi[cols], cols)), shape=(self.n_own, fi.size))
        self.copies = np.asarray(self.gather.sum(axis=1)).ravel()
        hl = labels[self.halo]
        self.recv = {int(q): np.flatnonzero(hl == q) for q in np.unique(hl)}
        self.send = {}
        for q in self.recv:  # own nodes in constraints that also touch a node of q
            rows = [np.flatnonzero((labels[bt_nodes] == q).any(axis=1)) for bt_nodes in
                    (system.batches[i].nodes[r] for i, r in enumerate(held))]
            touched = np.concatenate([system.batches[i].nodes[r][rr].ravel()
                                      for (i, r), rr in zip(enumerate(held), rows)])
            self.send[q] = np.flatnonzero(np.isin(self.own, touched))
        for bt in self.blocks:
            bt.factor(rho)

    # ------------------------------------------------------------ state
    def init_state(self, x0_own: np.ndarray) -> None:
        self.x = np.concatenate([x0_own, np.zeros((self.n_halo, 3))])
        self.x_prev = x0_own.copy()
        self.z = np.zeros((self.slots.size, 3))
        self.u = np.zeros_like(self.z)
        self.round_index = 0

    def outgoing(self) -> dict:
        """Values for each neighbour partition from the current owned estimates."""
        return {q: self.x[idx] for q, idx in self.send.items()}

    def checkpoint_shapes(self) -> dict:
        """Float fields of :meth:`state` and their shapes (what a checkpoint to resume from must hold)."""
        return {"x": (self.n_own, 3), "x_prev": (self.n_own, 3), "z": (self.slots.size, 3),
                "u": (self.slots.size, 3)}

    def state(self) -> dict:
        return {"x": self.x[:self.n_own], "x_prev": self.x_prev, "z": self.z, "u": self.u,
                "round": np.array(self.round_index)}

    def load(self, st: Mapping[str, np.ndarray]) -> None:
        self.x = np.concatenate([st["x"], np.zeros((self.n_halo, 3))])
        self.x_prev, self.z, self.u = st["x_prev"], st["z"], st["u"]
        self.round_index = int(st["round"])

    # ------------------------------------------------------------ round
    def round(self, halo: np.ndarray) -> tuple[np.ndarray, dict]:
        """One round: halo values in, residual partials and outgoing values out."""
        self.x[self.n_own:] = halo
        xs = np.concatenate([self.x, np.zeros((1, 3))])[self.slots]
        if self.method == "admm":
            partials = self._admm(xs)
        else:
            partials = self._gradient(xs)
        self.round_index += 1
        return partials, self.outgoing()

    def _admm(self, xs: np.ndarray) -> np.ndarray:
        own = self.own_slots
        if self.round_index:  # finish iteration k: multiplier and residuals of z^k, x^k
            self.u += self.z - xs
        d = self.x[:self.n_own] - self.x_prev
        partials = np.array([_sq(self.z[own] - xs[own]), self.rho**2 * np.einsum("i,ij,ij->", self.copies, d, d),
                             _sq(self.z[own]), _sq(xs[own]), _sq(self.u[own]), _sq(self._grad(xs))])
        v = xs - self.u
        for bt, lo, hi in zip(self.blocks, self.bounds[:-1], self.bounds[1:]):
            self.z[lo:hi] = bt.prox(v[lo:hi].reshape(bt.fi.shape + (3,)), self.rho).reshape(-1, 3)
        self.x_prev = self.x[:self.n_own].copy()
        self.x[:self.n_own] = (self.gather @ (self.z + self.u)) / self.copies[:, None]
        return partials

    def _grad(self, xs: np.ndarray) -> np.ndarray:
        """``M_ff x + M_fa p_a`` on the owned nodes at the round's values ``xs`` (the error bound's residual)."""
        g_slots = np.empty_like(xs)
        for bt, lo, hi in zip(self.blocks, self.bounds[:-1], self.bounds[1:]):
            zb = xs[lo:hi].reshape(bt.fi.shape + (3,))
            g_slots[lo:hi] = bt.adjoint(bt.apply(zb) + bt.b).reshape(-1, 3)
        return self.gather @ g_slots

    def _gradient(self, xs: np.ndarray) -> np.ndarray:
        g = self._grad(xs)
        self.x_prev = self.x[:self.n_own].copy()
        self.x[:self.n_own] -= self.step * g
        return np.array([_sq(g)])


def _sq(a: np.ndarray) -> float:
    return float(np.einsum("ij,ij->", a, a))


# ---------------------------------------------------------------- checkpoints
_RUN_KEYS = ("problem", "partition", "n_parts", "method", "rho", "step")


def _run_stamp(anchored: AnchoredSystem, labels: np.ndarray, n_parts: int, method: str, rho: float,
               step: float) -> dict:
    """What a checkpoint must match to be resumed: fingerprints of the problem and partition, and the settings."""
    h = hashlib.sha256(np.int64(anchored.n).tobytes())
    for b in anchored.system.batches:
        for a in (b.nodes, b.weights if b.is_scalar else b.blocks):
            a = np.ascontiguousarray(a, dtype=np.float64 if a.dtype.kind == "f" else np.int64)
            h.update(f"{a.dtype}{a.shape}".encode())
            h.update(a.tobytes())
    h.update(np.ascontiguousarray(anchored.anchors, np.int64).tobytes())
    h.update(np.ascontiguousarray(anchored.require_positions("solve_partitioned"), np.float64).tobytes())
    partition = hashlib.sha256(np.ascontiguousarray(labels, np.int64).tobytes()).hexdigest()
    return {"problem": h.hexdigest(), "partition": partition, "n_parts": int(n_parts), "method": method,
            "rho": float(rho), "step": float(step)}


def _checkpoint_path(directory: Path, rank: int, gen: int) -> Path:
    return directory / f"rank{rank}_gen{gen}.npz"


def _save(directory: Path, rank: int, every: int, st: dict, stamp: dict) -> None:
    gen = (int(st["round"]) // every) % 2
    tmp = directory / f".rank{rank}_gen{gen}.tmp.npz"
    np.savez(tmp, **st, **stamp, rank=np.array(rank))
    os.replace(tmp, _checkpoint_path(directory, rank, gen))  # atomic: a failed write leaves the previous file


def _mismatch(path: Path, rank: int, data: Mapping[str, np.ndarray], stamp: dict, shapes: dict) -> str | None:
    """Why the checkpoint ``data`` read from ``path`` cannot restart partition ``rank`` of this run (None: it can)."""
    missing = [k for k in (*shapes, "round") + _RUN_KEYS + ("rank",) if k not in data]
    if missing:
        return f"{path}: not a checkpoint of this engine (no field {', '.join(missing)})"
    if int(data["rank"]) != rank:
        return f"{path}: holds the state of rank {int(data['rank'])}, not of rank {rank}"
    if int(data["n_parts"]) != stamp["n_parts"]:
        return (f"{path}: written by a run on {int(data['n_parts'])} partitions (ranks); this run has "
                f"{stamp['n_parts']}")
    if str(data["problem"]) != stamp["problem"]:
        return f"{path}: written for another problem (its constraints, anchors or anchor positions differ)"
    if str(data["partition"]) != stamp["partition"]:
        return f"{path}: written for another partition of the nodes"
    if str(data["method"]) != stamp["method"]:
        return f"{path}: written by method {str(data['method'])!r}, not {stamp['method']!r}"
    for key in ("rho", "step"):
        if float(data[key]) != stamp[key]:
            return f"{path}: written with {key} = {float(data[key]):.17g}; this run has {key} = {stamp[key]:.17g}"
    for key, shape in shapes.items():
        if data[key].shape != shape or data[key].dtype.kind != "f":
            return f"{path}: field {key!r} is {data[key].dtype} {data[key].shape}, expected float {shape}"
        if not np.isfinite(data[key]).all():
            return f"{path}: field {key!r} holds non-finite values"
    if data["round"].shape != () or data["round"].dtype.kind not in "iu" or int(data["round"]) < 0:
        return f"{path}: field 'round' is not a round number"
    return None


def _read_checkpoints(directory: Path, part: Part, stamp: dict) -> tuple[list[str], dict[int, dict]]:
    """This partition's checkpoints: the problems found (never raised) and the usable states by round."""
    shapes = part.checkpoint_shapes()
    errors, states = [], {}
    for gen in (0, 1):
        path = _checkpoint_path(directory, part.rank, gen)
        # Any failure is recorded, not raised: every rank must reach the collective decision, or the others
        # would wait on it forever.
        try:
            if not path.exists():
                continue
            if not zipfile.is_zipfile(path):
                errors.append(f"rank {part.rank}: {path}: not a checkpoint (.npz) file")
                continue
            with np.load(path, allow_pickle=False) as f:
                data = {k: f[k] for k in f.files}
            why = _mismatch(path, part.rank, data, stamp, shapes)
        except Exception as exc:  # truncated or foreign file, permissions, malformed fields
            why = f"{path}: unreadable checkpoint ({type(exc).__name__}: {' '.join(str(exc).split())})"
        if why is None:
            states[int(data["round"])] = data
        else:
            errors.append(f"rank {part.rank}: {why}")
    return errors, states


def _stray_ranks(directory: Path, n_parts: int) -> list[str]:
    """Checkpoints of partitions this run does not have (written by a run on more ranks)."""
    try:
        names = [p.name for p in directory.glob("rank*_gen*.npz")]
    except OSError as exc:
        return [f"{directory}: cannot list the checkpoints ({exc})"]
    ranks = {int(r) for r in (n[4:n.index("_")] for n in names) if r.isdigit()}
    return [f"{directory}: holds checkpoints of rank {r}, but this run has {n_parts} partitions (ranks)"
            for r in sorted(ranks - set(range(n_parts)))[:1]]


def _agree(transport: Transport, errors: list[str], what: str) -> None:
    """Raise the same :class:`CheckpointError` on every rank if any rank met a problem (one ``allgather``)."""
    every = [e for lst in transport.allgather(errors) for e in lst]
    if every:
        more = f" (and {len(every) - 1} more problem(s))" if len(every) > 1 else ""
        raise CheckpointError(f"{what}: {every[0]}{more}")


def _resume(parts: Sequence[Part], transport: Transport, directory: Path, stamp: dict) -> int | None:
    """Load every partition's state from the latest round all ranks saved (None: nothing saved anywhere)."""
    read = {p.rank: _read_checkpoints(directory, p, stamp) for p in parts}
    errors = [e for errs, _ in read.values() for e in errs]
    if 0 in read:
        errors += _stray_ranks(directory, stamp["n_parts"])
    _agree(transport, errors, "resume")
    rounds = dict(r for lst in transport.allgather([(k, sorted(st)) for k, (_, st) in read.items()]) for r in lst)
    empty = sorted(k for k, r in rounds.items() if not r)
    if len(empty) == len(rounds):
        warnings.warn(f"resume: no checkpoint in {directory}; starting from round 0", OptlocWarning, stacklevel=3)
        return None
    if empty:
        raise CheckpointError(f"resume: {directory} has no checkpoint of rank(s) {', '.join(map(str, empty))} "
                              f"(it has some of the other ranks)")
    common = set.intersection(*(set(r) for r in rounds.values()))
    if not common:
        saved = "; ".join(f"rank {k}: {', '.join(map(str, r))}" for k, r in sorted(rounds.items()))
        raise CheckpointError(f"resume: {directory}: no round saved by every rank ({saved})")
    rnd = max(common)
    for p in parts:
        p.load(read[p.rank][1][rnd])
    return rnd


def _checkpoint(parts: Sequence[Part], transport: Transport, directory: Path, every: int, stamp: dict) -> None:
    errors = []
    for p in parts:
        try:
            _save(directory, p.rank, every, p.state(), stamp)
        except OSError as exc:
            errors.append(f"rank {p.rank}: cannot write a checkpoint in {directory} ({exc})")
    _agree(transport, errors, "checkpoint")


# ---------------------------------------------------------------- transports
class Transport(Protocol):
    """What the round loop of :func:`solve_partitioned` needs of a transport."""

    #: ``"inprocess"`` or ``"mpi"``.
    name: str

    def partitions(self, n_parts: int | None) -> tuple[int, list[int]]:
        """The number of partitions and those this process runs."""

    def run_round(self, parts: Sequence[Part], outgoing: list) -> tuple[np.ndarray, list, float]:
        """One round of ``parts``: the summed partials, their outgoing values, seconds spent exchanging."""

    def allgather(self, obj: Any) -> list:
        """Every process's ``obj`` in rank order (the collective decisions)."""

    def computed_once(self, fn: Callable[[], Any]) -> Any:
        """``fn()`` evaluated by one process only; every process returns its value or raises its exception."""


class InProcessTransport:
    """All partitions in this process; partials summed in partition order.

    Examples
    --------
    >>> InProcessTransport().partitions(3)
    (3, [0, 1, 2])
    """

    name = "inprocess"

    def partitions(self, n_parts: int | None) -> tuple[int, list[int]]:
        """``n_parts`` (default 2) partitions, all run here."""
        n = 2 if n_parts is None else int(n_parts)
        return n, list(range(n))

    def run_round(self, parts: Sequence[Part], outgoing: list) -> tuple[np.ndarray, list, float]:
        """One round of every partition: route ``outgoing`` into the halos, sum the partials."""
        partials, new_out = [], []
        for p in parts:
            halo = np.empty((p.n_halo, 3))
            for q, idx in p.recv.items():
                halo[idx] = outgoing[q][p.rank]
            loc, out = p.round(halo)
            partials.append(loc)
            new_out.append(out)
        return np.sum(partials, axis=0), new_out, 0.0

    def allgather(self, obj: Any) -> list:
        """``[obj]``: this process is every rank."""
        return [obj]

    def computed_once(self, fn: Callable[[], Any]) -> Any:
        """``fn()``: this process is every rank."""
        return fn()


def solve_partitioned(anchored: AnchoredSystem, *, method: str = "admm", engine: str = "inprocess",
                      n_parts: int | None = None, rho: float | None = None, step: float | None = None,
                      tolerance: float = DEFAULT_TOLERANCE, max_iterations: int = 100_000,
                      labels: ArrayLike | None = None,
                      checkpoint_dir: str | PathLike | None = None, checkpoint_every: int = 0,
                      resume: bool = False, check: bool = False, initial: ArrayLike | None = None,
                      comm: Any = None, seed: int | np.random.Generator | None = 0,
                      transport: Transport | None = None, bounds: SpectralBounds | None = None,
                      part_size: int = DEFAULT_PART_SIZE, threshold: float = DEFAULT_THRESHOLD) -> Solution:
    """Run ADMM, the gradient law or two-level CG partitioned, in-process or on MPI (one partition per rank).

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints, anchors and anchor positions; under MPI every rank
        passes the same (SPMD).
    method : {"admm", "gradient", "cg"}
        ADMM as :func:`~optloc.distributed.admm.solve_admm` (fixed ``rho``),
        the sampled gradient law ``x <- x - step (M_ff x + M_fa p_a)``, or
        two-level CG as ``solve_cg(preconditioner="two_level")``, a step a
        round (:mod:`optloc.distributed.engine_cg`; stops on its recursive
        residual, then checks the true one: ``inaccurate`` if that fails).
    engine : {"inprocess", "mpi"}
    n_parts : int, optional
        Partitions (in-process; default 2).  Under MPI, the number of ranks.
    rho : float, optional
        ADMM penalty (default as ``solve_admm``).
    step : float, optional
        Gradient step; default ``1 / b_G`` (Gershgorin bound of ``M_ff``).
    tolerance : float
        On the relative error bound ``||M_ff x + M_fa p_a|| / (lambda_lower
        extent)`` of every iterative method (:mod:`optloc.distributed.base`):
        each partition adds the squared residual of its nodes to the round's
        sum-reduction; ``lambda_lower`` is computed once, centrally, by the
        first rank and broadcast to the others
        (:func:`~optloc.distributed.spectral.checked_bounds`, which also
        refuses a singular ``M_ff``; see ``bounds``).
    max_iterations : int
        Round budget.
    labels : array_like, optional
        Partition label per node (default :func:`partition_nodes`).
    checkpoint_dir : path, optional
        Where each rank writes its state every ``checkpoint_every`` rounds.
    checkpoint_every : int
        Rounds between checkpoints (0: none; needs ``checkpoint_dir``).
    resume : bool
        Start from the latest round all ranks have checkpointed in
        ``checkpoint_dir`` (an empty or missing directory: from round 0,
        with an :class:`~optloc.exceptions.OptlocWarning`).  An unreadable
        file, an incomplete set, or one written for another problem,
        partition, method, ``rho``/``step`` or number of partitions is a
        :class:`~optloc.exceptions.CheckpointError` naming the rank and
        file, raised on every rank.
    check : bool
        Refuse a non-localizable system first by the closed form's verdict
        (a centralized factorization, on every rank under MPI; off by
        default).  The engine itself does not test ``M_ff``.
    initial : array_like, optional
        ``(n, 3)`` start (default zeros).
    comm : mpi4py communicator, optional
    seed : None, int or Generator
        Partitioner seed (networkx fallback).
    transport : Transport, optional
        The transport to run on instead of the one ``engine`` names (its
        ``name`` must be ``engine``); tests pass one that simulates a rank
        failure.
    part_size, threshold : int, float
        ``cg``: the coarse space's parts and eigenvalue threshold
        (:func:`~optloc.distributed.coarse.coarse_space`; a checkpoint's
        stamp keeps them as ``rho`` = threshold, ``step`` = part size).
    bounds : SpectralBounds, optional
        Spectral bounds of ``M_ff`` from an earlier
        :func:`~optloc.distributed.spectral.checked_bounds` (or given by
        hand): the error bound then uses ``bounds.lower`` and nothing
        spectral is computed.  Without them, the first rank computes them: a
        sparse factorization of ``M_ff`` whose time and memory grow faster
        than the partitions' (2.8 GiB and 2-3.5 minutes at 10^5 free nodes of
        ``benchmarks/bench_engine.py``; ``benchmarks/ENGINE_SCALE.md``).

    Returns
    -------
    Solution
        ``method`` is ``"admm:inprocess"``, ``"gradient:mpi"``...;
        ``info``: rounds, ``n_parts``, ``cut_halo`` (halo sizes), ``resumed_from``,
        ``round_time`` and ``exchange_time`` (seconds, this rank), ``round_cpu_time``
        (this process's CPU seconds in the rounds, which a shared machine does not inflate), ``setup_time``
        (seconds by stage: ``labels``, ``rho_step``, ``bounds``, ``parts``).

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> from optloc.system import ConstraintSystem
    >>> b = ConstraintBatch([[0, 1, 2], [1, 2, 3], [2, 3, 4]], weights=[[1., -2, 1]] * 3)
    >>> sol = solve_partitioned(ConstraintSystem([b], 5).anchored([0, 4], [[0, 0, 0], [4, 8, 12]]), n_parts=2)
    >>> sol.method, sol.status, np.round(sol.positions[2], 6).tolist()
    ('admm:inprocess', 'optimal', [2.0, 4.0, 6.0])
    """
    t0 = time.perf_counter()
    method = choice(method, "method", ("admm", "gradient", "cg"))
    engine = choice(engine, "engine", ("inprocess", "mpi"))
    system, free, anchors = anchored.system, anchored.free, anchored.anchors  # not anchored.partition: M_ff
    pa = anchored.require_positions("solve_partitioned")
    ckdir, checkpoint_every = _checkpoint_settings(checkpoint_dir, checkpoint_every, resume)
    if check:
        solve_closed_form(anchored)  # raises NotLocalizableError, naming the nodes
    transport = _transport(engine, transport, comm)
    n_parts, ranks = transport.partitions(n_parts)
    setup = {}
    ts = time.perf_counter()
    lab = partition_nodes(anchored, n_parts, seed=seed) if labels is None else np.asarray(labels)
    mask = anchored.mask
    if lab.shape != (system.n,) or (lab[~mask] < 0).any() or (lab[~mask] >= n_parts).any():
        raise InputError(f"labels: expected one partition 0..{n_parts - 1} per free node")
    setup["labels"], ts = time.perf_counter() - ts, time.perf_counter()
    if method == "cg":  # its settings, where the stamp of a checkpoint keeps rho and step
        rho, step = float(threshold), float(part_size)
    if rho is None:
        fidx = np.full(system.n, -1)
        fidx[free] = np.arange(free.size)
        pa_full = np.zeros((system.n, 3))
        pa_full[anchors] = pa
        rho = default_rho([ConstraintBlock(b, fidx, pa_full) for b in system.batches])
    step = 1.0 / _gershgorin(anchored) if step is None else float(step)
    setup["rho_step"], ts = time.perf_counter() - ts, time.perf_counter()
    # the error bound's lambda_lower: one centralized spectral computation, by one rank (module docstring)
    if bounds is None:
        lam_lower = transport.computed_once(lambda: checked_bounds(anchored)).lower
    else:
        lam_lower = checked_bounds(anchored, bounds=bounds).lower
    extent = anchor_extent(anchored)
    setup["bounds"], ts = time.perf_counter() - ts, time.perf_counter()
    parts, coarse = _make_parts(anchored, lab, ranks, method, float(rho), step)
    setup["parts"] = time.perf_counter() - ts
    x0 = np.zeros((system.n, 3)) if initial is None else np.asarray(initial, float)
    for p in parts:
        p.init_state(x0[p.own])
    stamp = {} if ckdir is None else _run_stamp(anchored, lab, n_parts, method, float(rho), step)
    resumed = _resume(parts, transport, ckdir, stamp) if resume else None
    if checkpoint_every:
        _make_directory(ckdir, transport, ranks[0])
    status, reason, x_final_from_prev, bound = MAX_ITERATIONS, "", False, float("inf")
    rnd = start_round = parts[0].round_index  # a run resumed at its budget does no round
    t_round = t_ex = t_cpu = 0.0
    outgoing = [p.outgoing() for p in parts]
    for rnd in range(start_round + 1, max_iterations + 1):
        ta, ca = time.perf_counter(), time.process_time()
        total, outgoing, exchange = transport.run_round(parts, outgoing)
        if method == "cg":  # the step ends after the reduction: coarse solve, update, the next y to send
            for p in parts:
                p.reduced(total)
            outgoing = [p.outgoing() for p in parts]
        t_round += time.perf_counter() - ta
        t_cpu += time.process_time() - ca
        t_ex += exchange
        if checkpoint_every and rnd % checkpoint_every == 0:
            _checkpoint(parts, transport, ckdir, checkpoint_every, stamp)
        bound = _bound(method, total, lam_lower, extent)
        if not np.isfinite(total).all():
            raise SolverError(f"partitioned {method}: non-finite residual at round {rnd} (step or rho too large?)")
        if bound <= tolerance:  # the bound is of the values the round started from: return those
            status, x_final_from_prev = OPTIMAL, True
            reason = f"error bound {bound:.3g} <= tolerance {tolerance:g} at iteration {rnd - 1}"
            break
    positions = _collect(parts, transport, system.n, x_final_from_prev)
    positions[anchors] = pa
    halos = [p.n_halo for p in parts]
    parts.clear()  # their state (about 1 GiB per 10^6 slots) is not held through the final evaluations
    status, reason, bound = _final_bound(method, status, reason, anchored, positions, lam_lower, extent, tolerance,
                                         rnd, max_iterations, bound)
    res = _residual_norm(system, positions)
    info = {"rounds": rnd, "n_parts": n_parts, "engine": engine, "rho": float(rho), "step": step,
            "cut_halo": halos, "resumed_from": resumed, "round_time": t_round, "round_cpu_time": t_cpu,
            "exchange_time": t_ex, "lambda_lower": lam_lower, "extent": extent,
            "setup_time": setup}
    if coarse is not None:
        info.update(coarse_dim=coarse.dim, coarse_parts=coarse.n_parts, part_size=int(part_size),
                    threshold=float(threshold))
    return Solution(positions=positions, free=free, labels=system.labels, method=f"{method}:{engine}",
                    status=status, residual_norm=res, solve_time=time.perf_counter() - t0,
                    iterations=rnd - (1 if x_final_from_prev else 0), stop_reason=reason, info=info,
                    error_bound=bound)


def _make_parts(anchored: AnchoredSystem, labels: np.ndarray, ranks: list[int], method: str, rho: float,
                step: float) -> tuple[list, CoarseSpace | None]:
    """This process's partitions; for ``cg`` also the coarse space (``rho`` = threshold, ``step`` = part size)."""
    if method != "cg":
        return [Part(anchored, labels, r, method, rho, step) for r in ranks], None
    # replicated on every rank, as the spectral bound is (the METIS parts are deterministic)
    coarse = coarse_space(anchored, part_size=int(step), threshold=rho)
    return [CGPart(anchored, labels, r, coarse) for r in ranks], coarse


def _final_bound(method: str, status: str, reason: str, anchored: AnchoredSystem, positions: np.ndarray,
                 lam_lower: float, extent: float, tolerance: float, rnd: int, max_iterations: int,
                 bound: float) -> tuple[str, str, float]:
    """Status, reason and bound of the estimate returned: recomputed unless the round's bound was exact."""
    if status == OPTIMAL and method != "cg":
        return status, reason, bound
    bound = relative_error_bound(float(np.linalg.norm(LocalGradient(anchored)(positions[anchored.free]))),
                                 lam_lower, extent)
    if status == OPTIMAL:  # CG's bound was of its recursive residual
        if bound <= tolerance:
            return status, reason, bound
        return INACCURATE, (f"the recursive residual passed tolerance {tolerance:g} at iteration {rnd - 1} but "
                            f"the true error bound is {bound:.3g} (rounding floor?)"), bound
    status = OPTIMAL if bound <= tolerance else MAX_ITERATIONS
    reason = f"reached max_iterations={max_iterations} with error bound {bound:.3g} vs tolerance {tolerance:g}"
    return status, reason, bound


def _gershgorin(anchored: AnchoredSystem) -> float:
    """``||M_ff||_inf`` (the default step's Gershgorin bound; 1 with no free node).

    For a scalar system from ``K_ff``, formed as
    :meth:`~optloc.system.ConstraintSystem.partition` does (the same values),
    without ``anchored.partition``: that also forms ``K_fa``, ``M = K (x) I_3``,
    ``M_ff`` and ``M_fa`` (three times the nonzeros of ``K`` each; 2 GiB kept,
    3 GiB at its peak, at 10^6 free nodes of ``benchmarks/bench_engine.py``).
    """
    free = anchored.free
    if not free.size:
        return 1.0
    system = anchored.system
    if not system.is_scalar:
        return float(abs(anchored.partition.M_ff).sum(axis=1).max())
    c = system.C
    k = (c.T @ c).tocsr()  # as ConstraintSystem.K, not cached: 0.4 GiB at 10^6 free nodes, unused afterwards
    return float(abs(k.tocsc()[free][:, free].tocsc()).sum(axis=1).max())


def _residual_norm(system: Any, positions: np.ndarray) -> float:
    """``||R p||`` (:meth:`~optloc.system.ConstraintSystem.residuals`); for a scalar system from ``C`` alone.

    ``R = C (x) I_3`` holds three times the nonzeros of ``C``; row ``3 c + d``
    of ``R p`` is row ``c``, coordinate ``d`` of ``C P`` with the same terms
    in the same order, so the values are the same.
    """
    if not system.is_scalar:
        return float(np.linalg.norm(system.residuals(positions)))
    return float(np.linalg.norm((system.C @ positions).ravel()))


def _checkpoint_settings(checkpoint_dir: str | PathLike | None, every: int, resume: bool) -> tuple[Path | None, int]:
    ckdir = None if checkpoint_dir is None else Path(checkpoint_dir)
    every = int(every)
    if every < 0:
        raise InputError(f"checkpoint_every: expected 0 (none) or a positive number of rounds, got {every}")
    if every and ckdir is None:
        raise InputError("checkpoint_every: needs checkpoint_dir")
    if resume and ckdir is None:
        raise InputError("resume: needs checkpoint_dir")
    return ckdir, every


def _transport(engine: str, transport: Transport | None, comm: Any) -> Transport:
    if transport is None:
        if engine == "inprocess":
            return InProcessTransport()
        from ._transport_mpi import MPITransport

        return MPITransport(comm)
    if transport.name != engine:
        raise InputError(f"transport: a {transport.name!r} transport, but engine={engine!r}")
    return transport


def _make_directory(directory: Path, transport: Transport, rank: int) -> None:
    try:
        directory.mkdir(parents=True, exist_ok=True)
        errors = []
    except OSError as exc:
        errors = [f"rank {rank}: cannot create {directory} ({exc})"]
    _agree(transport, errors, "checkpoint")


def _bound(method: str, total: np.ndarray, lam_lower: float, extent: float) -> float:
    """Relative error bound at the round's starting values (``||M_ff x + M_fa p_a||`` is the last partial)."""
    return relative_error_bound(float(np.sqrt(total[{"gradient": 0, "admm": 5}.get(method, -1)])), lam_lower,
                                extent)


def _collect(parts: Sequence[Part], transport: Transport, n: int, from_prev: bool) -> np.ndarray:
    pieces = [(p.own, p.x_prev if from_prev else p.x[:p.n_own]) for p in parts]
    pieces = [piece for lst in transport.allgather(pieces) for piece in lst]
    out = np.full((n, 3), np.nan)
    for own, x in pieces:
        out[own] = x
    return out


def mpi_rank() -> int:
    """This process's rank in ``MPI.COMM_WORLD`` (an :class:`OptlocError` naming the extra without mpi4py)."""
    from . import _transport_mpi  # imported here: mpi4py is an optional extra

    return int(_transport_mpi.comm_world().Get_rank())


def mpi_allgather(obj: Any) -> list:
    """Every rank's ``obj`` in rank order, on every rank of ``MPI.COMM_WORLD`` (a collective: all ranks call it).

    Examples
    --------
    >>> mpi_allgather("ok")  # doctest: +SKIP
    ['ok', 'ok']
    """
    from . import _transport_mpi

    return list(_transport_mpi.comm_world().allgather(obj))


if __name__ == "__main__":  # pragma: no cover - the engine's former command line, merged into `optloc solve`
    import sys

    print("optloc: error: `python -m optloc.distributed.engine` is gone: run `[mpiexec -n P] optloc solve FILE "
          "--method admm|gradient --engine mpi|inprocess` (with --checkpoint-dir, --checkpoint-every, --resume, "
          "--out)", file=sys.stderr)
    raise SystemExit(2)

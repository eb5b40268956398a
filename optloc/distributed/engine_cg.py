"""One partition of the two-level CG in the partitioned engine (``solve_partitioned(method="cg")``).

The engine's round is one halo exchange then one sum-reduction
(:mod:`optloc.distributed.engine`); a step of
:class:`~optloc.distributed.cg.TwoLevelCG` is one product then one
reduction, so a step fits one round:

* before the round, each partition has sent ``y = D^{-1} r`` of the nodes
  its neighbours' rows need;
* in the round (:meth:`CGPart.round`) it forms ``M y`` on its own rows and
  the partials ``[Z^T r, Z^T M y, r^T y, y^T M y, ||r||^2]`` (its own rows'
  shares); the reduction sums them;
* after it (:meth:`CGPart.reduced`) every partition solves the coarse
  system with the same sums (the factor of ``E = Z^T M Z`` is on every
  rank), finishes the CG step on its own rows and computes the next ``y``.

Round 1 is the A-DEF2 start: the exchange carries the initial estimate, the
reduction ``Z^T r0``, and the coarse correction follows.

Setup is replicated, as the engine's spectral bound is: every rank builds
the same coarse space from the whole system (:func:`coarse_space`, METIS
parts of ``part_size`` nodes, independent of the rank partition) and keeps
its own rows of ``Z`` and ``M Z``.  The stopping measure is the error bound
of the recursive residual; the engine checks the true one at the end.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ..system import AnchoredSystem
from .cg import block_jacobi
from .coarse import CoarseSpace

__all__ = ["CGPart"]


class CGPart:
    """One partition's rows of the two-level CG (same interface as the engine's ``Part``).

    ``labels`` is the partition of every node (-1 for anchors), ``rank`` this partition.
    """

    def __init__(self, anchored: AnchoredSystem, labels: np.ndarray, rank: int, coarse: CoarseSpace) -> None:
        part, system = anchored.partition, anchored.system
        self.rank, self.cs = rank, coarse
        self.scalar = system.is_scalar
        b = 1 if self.scalar else 3
        free = anchored.free
        fidx = np.full(system.n, -1)
        fidx[free] = np.arange(free.size)
        self.own = np.flatnonzero(labels == rank)
        own_f = fidx[self.own]
        unk = (b * own_f[:, None] + np.arange(b)).ravel()
        a = (part.K_ff if self.scalar else part.M_ff).tocsr()[unk]
        pa = anchored.require_positions("solve_partitioned")
        rhs = -(part.K_fa @ pa) if self.scalar else -(part.M_fa @ pa.reshape(-1)).reshape(-1, 3)
        # halo: free nodes outside the partition that the own rows of M_ff read
        cols_f = np.unique(a.indices // b)
        halo_f = np.setdiff1d(cols_f, own_f)
        self.halo = free[halo_f]
        self.n_own, self.n_halo = self.own.size, self.halo.size
        local = np.full(free.size, -1)
        local[np.concatenate([own_f, halo_f])] = np.arange(self.n_own + self.n_halo)
        col_unk = b * local[a.indices // b] + a.indices % b
        self.a = type(a)((a.data, col_unk, a.indptr), shape=(a.shape[0], b * (self.n_own + self.n_halo)))
        self.rhs = self._form(rhs[own_f])
        self.z, self.mz = coarse.basis[unk], coarse.product[unk]
        inv = block_jacobi(anchored)[own_f]
        self.smooth = (lambda r: inv[:, None] * r) if self.scalar else \
            (lambda r: np.einsum("nij,nj->ni", inv, r.reshape(-1, 3)).reshape(-1, 1))
        hl = labels[self.halo]
        self.recv = {int(q): np.flatnonzero(hl == q) for q in np.unique(hl)}
        # M_ff is symmetric: q's halo holds exactly the own nodes whose rows read a node of q
        rows_node = np.repeat(np.arange(a.shape[0]) // b, np.diff(a.indptr))
        reads = labels[free[a.indices // b]]
        self.send = {q: np.unique(rows_node[reads == q]) for q in self.recv}

    def _form(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, float).reshape(-1, 3) if self.scalar else np.asarray(x, float).reshape(-1, 1)

    # ------------------------------------------------------------ state
    @property
    def x(self) -> np.ndarray:
        """Own estimates, ``(n_own, 3)`` (what the engine collects)."""
        return self._x.reshape(-1, 3)

    def init_state(self, x0_own: np.ndarray) -> None:
        self._x = self._form(x0_own).copy()
        self.x_prev = self.x.copy()
        self.r = np.zeros_like(self._x)
        self.p = self.s = np.zeros_like(self._x)
        self.gamma = self.alpha = 0.0
        self.first = True
        self.round_index = 0

    def outgoing(self) -> dict:
        """Round 1: the initial estimates; later: ``y = D^{-1} r`` of the own nodes each neighbour reads."""
        v = (self._x if self.round_index == 0 else self.smooth(self.r)).reshape(-1, 3)
        return {q: v[idx] for q, idx in self.send.items()}

    def state(self) -> dict:
        """What a checkpoint holds (every array ``(n_own, 3)``, as :meth:`checkpoint_shapes` says)."""
        st = {k: getattr(self, k).reshape(-1, 3) for k in ("r", "p", "s")}
        return {"x": self.x, "x_prev": self.x_prev, **st,
                "scalars": np.array([self.gamma, self.alpha, float(self.first)]), "round": np.array(self.round_index)}

    def checkpoint_shapes(self) -> dict:
        """Float fields of :meth:`state` and their shapes (what a checkpoint to resume from must hold)."""
        return {**{k: (self.n_own, 3) for k in ("x", "x_prev", "r", "p", "s")}, "scalars": (3,)}

    def load(self, st: Mapping[str, np.ndarray]) -> None:
        self._x, self.r, self.p, self.s = (self._form(st[k]) for k in ("x", "r", "p", "s"))
        self.x_prev = np.array(st["x_prev"], float)
        self.gamma, self.alpha, first = (float(v) for v in st["scalars"])
        self.first = bool(first)
        self.round_index = int(st["round"])

    # ------------------------------------------------------------ round
    def round(self, halo: np.ndarray) -> tuple[np.ndarray, dict]:
        """The product on the own rows and this partition's shares of the step's sums."""
        if self.round_index == 0:
            v = np.concatenate([self._x, self._form(halo)])
            self.r = self.rhs - self.a @ v
            self.round_index += 1
            zeros = np.zeros(self.z.shape[1] * self.r.shape[1])
            return np.concatenate([(self.z.T @ self.r).ravel(), zeros, [0.0, 0.0, _sq(self.r)]]), {}
        self.y = self.smooth(self.r)
        self.my = self.a @ np.concatenate([self.y, self._form(halo)])
        self.round_index += 1
        return np.concatenate([(self.z.T @ self.r).ravel(), (self.z.T @ self.my).ravel(),
                               [np.vdot(self.r, self.y), np.vdot(self.my, self.y), _sq(self.r)]]), {}

    def reduced(self, total: np.ndarray) -> None:
        """Finish the round with the summed partials: coarse solve, the CG step, the next residual."""
        cols = self.r.shape[1]
        k = self.cs.dim * cols
        ztr, ztmy = total[:k].reshape(-1, cols), total[k:2 * k].reshape(-1, cols)
        self.x_prev = self.x.copy()
        if self.round_index == 1:  # the A-DEF2 start: x0 + Z E^{-1} Z^T r0
            c = self.cs.solve(ztr)
            self._x = self._x + self.z @ c
            self.r = self.r - self.mz @ c
            return
        g = ztr - ztmy
        c = self.cs.solve(g)
        u = self.y + self.z @ c
        w = self.my + self.mz @ c
        gamma = float(total[2 * k] + np.vdot(ztr, c))
        delta = float(total[2 * k + 1] + 2.0 * np.vdot(c, ztmy) + np.vdot(c, g))
        if self.first:
            self.p, self.s, alpha = u, w, gamma / delta if delta > 0 else 0.0
            self.first = False
        else:
            beta = gamma / self.gamma if self.gamma > 0 else 0.0
            denom = delta - beta * gamma / self.alpha if self.alpha else 0.0
            self.p, self.s = u + beta * self.p, w + beta * self.s
            alpha = gamma / denom if denom > 0 else 0.0  # exactly converged: no step
        self._x = self._x + alpha * self.p
        self.r = self.r - alpha * self.s
        self.gamma, self.alpha = gamma, alpha


def _sq(a: np.ndarray) -> float:
    return float(np.vdot(a, a))

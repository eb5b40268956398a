"""Sequential localization: fang2020-mixed-measurements Algorithm 4.

Every node is *localized* (anchors, and free nodes that have fixed their
estimate) or *unlocalized*.  In synchronous rounds each unlocalized free node
looks at the constraints it is in whose other members are localized and, when
they pin its three coordinates, fixes its estimate and switches mode; then it
sends its position to the members of its constraints.  The laws (47)/(48)
converge to ``p_i* = sum_j mu_ij p_j* / sum_j mu_ij`` (60) and (61); this
module computes that limit directly instead of integrating the law.

Two rules are offered:

``rule="single"`` (the paper's literal Algorithm 4, lines 8-16)
    The first constraint whose other members are all localized and whose
    block ``W_i`` has full rank (``sum_j mu_ij != 0`` for the node's own
    constraint (47), ``mu_ji != 0`` for a neighbour's (48)) gives ``p_i``.
    A four-node (coplanar) constraint is (62), a three-node (colinear) one
    (64), both built by the displacement builders (Algorithm 2/3 branches).
``rule="eliminate"`` (default)
    All constraints containing ``i`` are used together, the unlocalized
    co-members being eliminated: ``p_i`` minimizes
    ``min_{p_U} ||W_i p_i + W_L p_L + W_U p_U||`` over those constraints (the
    projection onto the left null space of ``W_U``).  Every 4-combination
    constraint of the paper lies in the span of the null-space constraints,
    so this reaches at least the nodes ``"single"`` reaches on a
    ``mode="combinations"`` system, and works on the compact
    ``mode="nullspace"`` systems too.

Noise-free, both give the exact positions, hence agree with the closed form.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
from numpy.typing import ArrayLike

from .._utils.checks import as_float_array, choice
from ..exceptions import InputError
from ..linalg.tolerances import SEQUENTIAL_RANK_RTOL
from ..solvers.result import OPTIMAL, PARTIAL, Solution
from ..system import AnchoredSystem, ConstraintSystem

__all__ = ["sequential_localization"]

RULES = ("eliminate", "single")


def sequential_localization(
    anchored: AnchoredSystem,
    *,
    rule: str = "eliminate",
    rank_tolerance: float = SEQUENTIAL_RANK_RTOL,
    truth: ArrayLike | None = None,
    max_iterations: int | None = None,
) -> Solution:
    """Localize free nodes one after another from localized neighbours (Algorithm 4).

    Parameters
    ----------
    anchored : AnchoredSystem
        The constraints, anchors and anchor positions (any constraints:
        displacement, tetrahedral, gravity; the anchors are localized from
        the start).
    rule : {"eliminate", "single"}
        How a node uses its constraints (see the module docstring).
    rank_tolerance : float
        Relative rank tolerance of the full-rank test
        (:data:`~optloc.linalg.tolerances.SEQUENTIAL_RANK_RTOL`).
    truth : array_like, optional
        ``(n, 3)`` true positions; adds the error after each round.
    max_iterations : int, optional
        Stop after this many rounds (default: until no node can move).

    Returns
    -------
    Solution
        ``method`` is ``"sequential:<rule>"``.  ``positions`` hold NaN for nodes never reached, listed in
        ``unlocalizable`` (status ``"partial"``).  ``info["order"]`` lists
        ``(label, round, how)`` in the order nodes were localized, ``how``
        naming the equation used; ``info["messages"]`` and ``info["rounds"]``
        count the position messages (one per localized node and co-member of
        one of its constraints, relays through the constraint owner included)
        and the rounds.  ``history`` holds the estimates after each round.

    References
    ----------
    fang2020-mixed-measurements Algorithm 4, eqs. (47), (48), (60)-(64).

    Examples
    --------
    >>> from optloc.constraints import ConstraintBatch
    >>> b = ConstraintBatch([[0, 1, 2], [1, 2, 3]], weights=[[1.0, -2.0, 1.0], [1.0, -2.0, 1.0]])
    >>> system = ConstraintSystem([b], 4)
    >>> sol = sequential_localization(system.anchored([0, 1], [[0, 0, 0], [1, 1, 1]]), rule="single")
    >>> sol.positions[3].tolist(), sol.info["order"]
    ([3.0, 3.0, 3.0], [(2, 1, '(64)'), (3, 2, '(64)')])
    """
    t0 = time.perf_counter()
    choice(rule, "rule", RULES)
    if not (0 < rank_tolerance < 1):
        raise InputError(f"rank_tolerance: expected a value in (0, 1), got {rank_tolerance!r}")
    system, part = anchored.system, anchored.partition
    anchored.require_positions("sequential_localization")
    pos = anchored.full_positions()
    truth_arr = None if truth is None else as_float_array(truth, "truth", (system.n, 3))
    inc = _Incidence(system)
    localized = np.zeros(system.n, bool)
    localized[part.anchors] = True
    order, history, errors = [], [pos.copy()], []
    messages = inc.announce(part.anchors, localized)
    candidates = inc.comembers(part.anchors) & ~localized
    rounds = 0
    while candidates.any() and (max_iterations is None or rounds < max_iterations):
        rounds += 1
        new = []
        for i in np.flatnonzero(candidates).tolist():
            found = inc.locate(i, pos, localized, rule, rank_tolerance)
            if found is not None:
                new.append((i, *found))
        if not new:
            break
        for i, p, how in new:  # synchronous: all use the estimates of the previous round
            pos[i] = p
            order.append((system.labels[i], rounds, how))
        idx = np.array([t[0] for t in new])
        localized[idx] = True
        messages += inc.announce(idx, localized)
        candidates = inc.comembers(idx) & ~localized
        history.append(pos.copy())
        if truth_arr is not None:
            errors.append(_error(pos, truth_arr, part.free))
    unreached = [system.labels[i] for i in part.free if not localized[i]]
    info = {"order": order, "rounds": rounds, "messages": int(messages), "rule": rule,
            "n_localized": int(localized[part.free].sum())}
    if truth_arr is not None:
        info["errors"] = errors
    return Solution(
        positions=pos, free=part.free, labels=system.labels, method=f"sequential:{rule}",
        status=PARTIAL if unreached else OPTIMAL,
        residual_norm=float(np.linalg.norm(system.residuals(np.nan_to_num(pos)))) if system.n_rows else 0.0,
        solve_time=time.perf_counter() - t0, iterations=rounds,
        stop_reason="every free node localized" if not unreached else
        f"no unlocalized node has enough localized neighbours ({len(unreached)} never reached)",
        unlocalizable=unreached, info=info, history=history,
    )


def _error(pos, truth, free) -> float:
    d = pos[free] - truth[free]
    ok = np.isfinite(d).all(axis=1)
    return float(np.linalg.norm(d[ok]))


class _Incidence:
    """Constraint/node incidence: scalar constraints by rows of ``C``, block ones by rows of ``G``."""

    def __init__(self, system: ConstraintSystem) -> None:
        self.n = system.n
        self.scalar = system.is_scalar
        if self.scalar:
            a = system.C.tocsr()  # one row per constraint, one column per node
        else:
            a = system.R.tocsr()  # rows of every constraint, three columns per node
        self.a = a
        self.a_csc = a.tocsc()
        b = 1 if self.scalar else 3
        # constraint id of each row and its member nodes / owner
        cid, owner, size = [], [], []
        base = 0
        for bt in system.batches if self.scalar else _scalar_first(system.batches):
            rr = 1 if self.scalar else bt.r
            cid.append(np.repeat(np.arange(base, base + bt.m), rr))
            owner.append(np.where(bt.owner >= 0, bt.owner, bt.nodes[:, 0]))  # as NeighbourStructure
            size.append(np.full(bt.m, bt.k))
            base += bt.m
        self.row_cid = np.concatenate(cid) if cid else np.zeros(0, np.int64)
        self.owner = np.concatenate(owner) if owner else np.zeros(0, np.int64)
        self.size = np.concatenate(size) if size else np.zeros(0, np.int64)
        node_of_col = np.repeat(np.arange(self.n), b)
        coo = a.tocoo()
        cn = sp.coo_matrix((np.ones(coo.nnz), (self.row_cid[coo.row], node_of_col[coo.col])),
                           shape=(base, self.n)).tocsr()
        cn.data[:] = 1.0
        self.cn = cn  # constraint x node incidence
        self.nc = cn.T.tocsr()
        self.b = b

    def comembers(self, nodes) -> np.ndarray:
        """Mask of nodes sharing a constraint with one of ``nodes``."""
        v = np.zeros(self.n)
        v[np.asarray(nodes, int)] = 1.0
        return (self.nc @ (self.cn @ v)) > 0

    def announce(self, nodes, localized) -> int:
        """Messages for ``nodes`` telling their position to unlocalized co-members.

        A position reaches a co-member through the constraint's owner: one
        message to the owner (unless the sender owns it) and one from the
        owner to each unlocalized member other than the sender.
        """
        nodes = np.asarray(nodes, int)
        if nodes.size == 0:
            return 0
        total = 0
        sub = self.nc[nodes]
        for k, s in enumerate(nodes.tolist()):
            cs = sub.indices[sub.indptr[k]:sub.indptr[k + 1]]
            for c in cs.tolist():
                members = self.cn.indices[self.cn.indptr[c]:self.cn.indptr[c + 1]]
                waiting = int(np.sum(~localized[members]))
                if waiting:
                    total += waiting + (0 if self.owner[c] == s else 1)
        return total

    def locate(self, i, pos, localized, rule, rtol):
        b = self.b
        cols = np.arange(b * i, b * i + b)
        rows = np.unique(self.a_csc[:, cols].indices)
        if rows.size == 0:
            return None
        if rule == "single":
            return self._single(i, rows, pos, localized, rtol)
        sub = self.a[rows]
        used = np.unique(sub.indices // b)
        blk = sub[:, _cols(used, b)].toarray()  # rows of the constraints containing i, their nodes only
        node = np.repeat(used, b)
        scale = np.abs(blk).max()
        mine = node == i
        unknown = ~mine & ~localized[node]
        known = ~mine & localized[node]
        if not known.any():
            return None
        w_i = blk[:, mine]
        w_u = blk[:, unknown]
        if unknown.any():  # project onto the left null space of W_U (eliminates p_U)
            q, r, _ = la.qr(w_u, mode="economic", pivoting=True)
            d = np.abs(np.diag(r))
            q = q[:, : int(np.sum(d > rtol * max(scale, d.max(initial=0.0))))]
        else:
            q = np.zeros((blk.shape[0], 0))
        kn = np.unique(node[known])
        rhs_known = blk[:, known] @ _stack(pos, kn, b)
        a_i = w_i - q @ (q.T @ w_i)
        sv = la.svdvals(a_i)
        if sv.size < b or sv.min() <= rtol * scale:
            return None
        p = -la.lstsq(a_i, rhs_known - q @ (q.T @ rhs_known))[0]
        return p.reshape(3), (f"least squares over {np.unique(self.row_cid[rows]).size} constraints, "
                              f"{kn.size} localized co-members")

    def _single(self, i, rows, pos, localized, rtol):
        b = self.b
        cids = np.unique(self.row_cid[rows])
        own = cids[self.owner[cids] == i]
        for c in np.concatenate([own, cids[self.owner[cids] != i]]).tolist():
            members = self.cn.indices[self.cn.indptr[c]:self.cn.indptr[c + 1]]
            others = members[members != i]
            if not localized[others].all():
                continue
            lo, hi = np.searchsorted(self.row_cid, [c, c + 1])
            blk = self.a[lo:hi][:, _cols(members, b)].toarray()
            at = int(np.flatnonzero(members == i)[0])
            w_i = blk[:, b * at:b * at + b]
            scale = np.abs(blk).max()
            sv = la.svdvals(w_i)
            if sv.size < b or sv.min() <= rtol * scale:
                continue
            rest = np.ones(blk.shape[1], bool)
            rest[b * at:b * at + b] = False
            rhs = blk[:, rest] @ _stack(pos, others, b)
            p = -la.lstsq(w_i, rhs)[0]
            return p.reshape(3), _equation(int(self.size[c]), int(self.owner[c]) == i)
        return None


def _scalar_first(batches):
    # ConstraintSystem.R stacks C (x) I_3 (scalar batches, one row per
    # constraint and axis, axis fastest) above G (block batches).
    return [b for b in batches if b.is_scalar] + [b for b in batches if not b.is_scalar]


def _cols(nodes, b) -> np.ndarray:
    return (b * np.asarray(nodes, int)[:, None] + np.arange(b)).ravel()


def _stack(pos, nodes, b) -> np.ndarray:
    p = pos[np.asarray(nodes, int)]
    return p if b == 1 else p.reshape(-1, 1)


def _equation(k: int, own: bool) -> str:
    if k == 5:
        return "(47)" if own else "(48)"
    return {4: "(62)", 3: "(64)"}.get(k, f"{k}-node constraint")

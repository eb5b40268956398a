"""A start for bearing and angle networks: frames first, by rotation synchronization.

The linear estimate of a noisy bearing or angle network can be tens of units
off (the frames enter its constraints as unknowns tied only through the
bearings, so the system is soft), too far for the maximum-likelihood
refinement (:func:`~optloc.accuracy.refine.refine`) to recover.  This module
estimates the local frames first, then the positions given the frames,
after the "rotation averaging then translation" pipeline of structure from
motion (Martinec and Pajdla, CVPR 2007; Singer, "Angular synchronization by
eigenvectors", ACHA 30(1), 2011) and the bearing-only network localization
it implies (parallel rigidity: positions from known global directions):

1. **Local directions.**  Every node ``i`` with bearing records has unit
   vectors ``b_ij = Q_i^T (p_j - p_i) / |p_j - p_i|`` in its own frame
   (``relative_position`` records count as bearings, normalized).  A node
   with angle records gets them from the Gram matrix of its neighbours,
   ``G_jk = cos(angle_jik)``, by its rank-3 eigendecomposition: the same
   unit vectors in an arbitrary frame, up to O(3) (a reflection is possible).
2. **Relative frames.**  Two nodes ``i, j`` that measure each other and a
   common neighbour ``k`` see the line ``ij`` and the normal of the plane
   ``ijk``: ``u_i = b_ij``, ``n_i = b_ij x b_ik`` in ``i``'s frame and
   ``u_j = -b_ji``, ``n_j = (-b_ji) x b_jk`` in ``j``'s (the same global
   vectors, up to the length of ``n``).  ``R_ij = Q_i^T Q_j`` is the
   weighted Wahba fit of ``u_i = R u_j``, ``n_i = R n_j`` over all the
   triangles of the edge (triangles with an angle below
   :data:`SIN_MIN` at ``i`` or ``j`` are skipped).  Where a node's frame
   may be reflected (angle nodes), the reflected fit ``-R'`` (``n``
   changes sign under a reflection) competes, and the edge is kept only when
   one of the two clearly fits better and the other is implausible
   (:data:`MIRROR_MARGIN`, :data:`MIRROR_CHI2`; at least two triangles).
3. **Synchronization.**  Per connected component of the edges, the frames
   are the three lowest eigenvectors of the connection Laplacian (as
   :func:`optloc.accuracy.stitch._synchronize` does for patches, degree
   normalized), rounded to SO(3) (all frames proper: the global sign that
   makes most determinants positive, then each block projected with a
   determinant correction) or to O(3).  (Rounds of block averaging,
   ``Q_i^T <- proj(sum_j w_ij R_ij Q_j^T)``, after the eigenvectors moved
   the start's RMSE by about 1e-6 units on the bearing and angle networks
   of 1,000 nodes at 0.01 rad: there are none.)
4. **Rigid bodies.**  The directions ``g_ij = Q_i b_ij`` fix positions only
   where the graph is parallel rigid.  Per component, bodies are grown from a
   seed pair by triangulation (a node joins with two non-parallel directions
   to the body, :data:`DIRECTION_SPREAD`); nodes in no body of four or more
   are left out.
5. **Positions.**  Weighted linear least squares on ``(I - g g^T)(p_j -
   p_i) = 0`` over the direction records within a body (weights ``1 /
   (sigma d)^2``, ``d`` the edge length of the previous solve; sparse, one
   :func:`~optloc.linalg.factor.splu_spd` factorization per solve).  The
   frames of a component are known up to one global orthogonal ``G``: a
   body's positions are first the lowest eigenvector of its system with one
   node pinned (scale and sign free), and the first body with
   :data:`ANCHORS_MIN` anchors not on a line gives ``G`` by its similarity
   to them; then the directions are turned by ``G`` and every body with two
   anchors or more is solved with the anchors fixed, reweighted
   :data:`POSITION_ROUNDS` times.  Bodies with fewer are posed on the
   ``reference`` positions when given (a similarity), else left out.

Noise-free, every node the method places is exact (to roundoff).  Nodes it
cannot place (in no body, or in a body without anchors to pose it) are NaN:
:func:`~optloc.accuracy.refine.refine` initializes them from their neighbours.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.linalg import orthogonal_procrustes
from scipy.sparse.csgraph import connected_components

from ..exceptions import InputError
from ..linalg.factor import splu_spd
from ..measurements import Measurements
from .fisher import table_sigmas
from .stitch import lowest_connection_eigenvectors

__all__ = ["frame_start", "local_directions", "relative_frames", "synchronize_frames", "DIRECTION_KINDS",
           "SIN_MIN", "MIRROR_MARGIN", "POSITION_ROUNDS"]

#: Kinds whose records give local unit vectors (angles through their Gram matrix).
DIRECTION_KINDS = ("bearing", "relative_position", "angle")
#: Triangles whose angle at ``i`` or ``j`` has a sine below this are skipped (their plane is ill-defined).
SIN_MIN = 0.15
#: A relative frame that may include a reflection is kept when the worse candidate's misfit exceeds the better's
#: by this factor.
MIRROR_MARGIN = 4.0
#: ... and the worse candidate's chi-square exceeds this many times its 4-sigma limit, in units of the median
#: misfit per degree of freedom of all such edges (so that noise cannot make it look implausible).
MIRROR_CHI2 = 10.0
#: Anchored, reweighted position solves.
POSITION_ROUNDS = 3
#: The rank-3 embedding of a node's angles is used when its third eigenvalue is at least this fraction of the
#: first (neighbours not all near one plane through the node).
GRAM_FLATNESS = 0.02
#: A node is placed when the sum of the projectors ``I - g g^T`` of its directions has its smallest eigenvalue
#: above this (two directions at 8 degrees or more).
DIRECTION_SPREAD = 0.01
#: Anchors in a component, not on a line, that fix its global orthogonal transform.
ANCHORS_MIN = 3
#: Inverse iterations for the unanchored positions (lowest eigenvector).
INVERSE_ITERATIONS = 30




def _lookup(keys: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Index of each ``q`` in the sorted ``keys``, -1 where absent."""
    if not keys.size:
        return np.full(q.shape, -1)
    idx = np.minimum(np.searchsorted(keys, q), keys.size - 1)
    return np.where(keys[idx] == q, idx, -1)


def _vector_records(meas: Measurements) -> tuple[list, list, list, list]:
    """Unit vectors (and their angular variances) of the bearing and relative-position records."""
    ats, tos, vecs, var = [], [], [], []
    for kind in ("bearing", "relative_position"):
        t = meas.tables.get(kind)
        if t is None or not len(t):
            continue
        v = np.asarray(t.value, float)
        norm = np.linalg.norm(v, axis=1)
        ok = (norm > 0) & np.isfinite(norm) & (t.at != t.to)
        if kind == "bearing":
            s = table_sigmas(t, 1.0)
        else:  # a length sigma per component: the angular sigma of the direction
            s = table_sigmas(t, float(np.median(norm[ok])) if ok.any() else 1.0)
            s = s / np.where(ok, norm, 1.0)
        ats.append(t.at[ok])
        tos.append(t.to[ok])
        vecs.append(v[ok] / norm[ok, None])
        var.append(s[ok] ** 2)
    return ats, tos, vecs, var


def _complete_gram(nb: np.ndarray, pairs: np.ndarray, cosines: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Neighbours of one node whose angles are all known, and their Gram matrix (greedy pruning)."""
    d = nb.size
    pos = np.searchsorted(nb, pairs)
    g = np.full((d, d), np.nan)
    g[pos[:, 0], pos[:, 1]] = cosines
    g[pos[:, 1], pos[:, 0]] = cosines
    np.fill_diagonal(g, 1.0)
    keep = np.ones(d, bool)
    while keep.sum() >= 3:
        miss = np.isnan(g[np.ix_(keep, keep)]).sum(axis=1)
        if not miss.any():
            break
        keep[np.flatnonzero(keep)[int(np.argmax(miss))]] = False
    return nb[keep], g[np.ix_(keep, keep)]


def _angle_directions(meas: Measurements, skip: np.ndarray) -> tuple[list, list, list, list]:
    """Unit vectors of each angle-measuring node's neighbours in an arbitrary frame (rank-3 Gram embedding)."""
    t = meas.tables.get("angle")
    if t is None or not len(t):
        return [], [], [], []
    n = meas.network.n
    s = table_sigmas(t, 1.0)
    ok = np.isfinite(t.value) & (t.to[:, 0] != t.to[:, 1]) & (t.to != t.at[:, None]).all(axis=1) & ~skip[t.at]
    at, to, val, s = t.at[ok], np.sort(t.to[ok], axis=1), t.value[ok], s[ok]
    order = np.argsort(at, kind="stable")
    at, to, val, s = at[order], to[order], val[order], s[order]
    ptr = np.searchsorted(at, np.arange(n + 1))
    groups: dict[int, list] = {}
    for i in np.flatnonzero(np.diff(ptr) >= 3).tolist():
        sl = slice(ptr[i], ptr[i + 1])
        nb = np.unique(to[sl])
        nodes, g = _complete_gram(nb, to[sl], np.cos(val[sl]))
        if nodes.size >= 4:
            groups.setdefault(nodes.size, []).append((i, nodes, g, float(np.median(s[sl]))))
    ats, tos, vecs, var = [], [], [], []
    for d, items in groups.items():
        w, v = np.linalg.eigh(np.stack([g for _, _, g, _ in items]))  # ascending
        good = w[:, -3] >= GRAM_FLATNESS * w[:, -1]
        x = v[:, :, -3:] * np.sqrt(np.maximum(w[:, None, -3:], 0.0))
        x /= np.maximum(np.linalg.norm(x, axis=2, keepdims=True), 1e-300)
        for (i, nodes, _, sg), xi, gd in zip(items, x, good):
            if gd:
                ats.append(np.full(d, i))
                tos.append(nodes)
                vecs.append(xi)
                var.append(np.full(d, sg**2))
    return ats, tos, vecs, var


def local_directions(measurements: Measurements) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                             np.ndarray]:
    """Unit vectors ``b_ij`` of the direction records, each in its node's frame (module docstring, step 1).

    Parameters
    ----------
    measurements : Measurements
        With bearing, relative-position or angle records (others are ignored).

    Returns
    -------
    at, to : numpy.ndarray of int, shape (m,)
        Measuring and measured node, sorted by ``at * n + to``, one row per pair.
    vector : numpy.ndarray, shape (m, 3)
        ``b_ij`` (the inverse-variance mean of a pair's records, normalized).
    variance : numpy.ndarray, shape (m,)
        Its angular variance (radians squared).
    proper : numpy.ndarray of bool, shape (n,)
        Nodes whose frame is a rotation (bearings); angle nodes' frames may be reflected.

    Raises
    ------
    InputError
        No bearing, relative-position or angle records.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> from optloc.measurements import simulate
    >>> net = random_network(20, degree=10, sensors="bearing", seed=0, localizable=False)
    >>> at, to, b, var, proper = local_directions(simulate(net))
    >>> g = np.einsum("mij,mj->mi", net.frames[at], b)  # Q_i b_ij
    >>> e = net.positions[to] - net.positions[at]
    >>> bool(np.allclose(g, e / np.linalg.norm(e, axis=1, keepdims=True)))
    True
    """
    if not any(k in measurements.tables and len(measurements.tables[k]) for k in DIRECTION_KINDS):
        raise InputError("frame_start: the measurements have no bearing, relative_position or angle records")
    n = measurements.network.n
    ats, tos, vecs, var = _vector_records(measurements)
    proper = np.zeros(n, bool)
    for a in ats:
        proper[a] = True
    a2, t2, v2, s2 = _angle_directions(measurements, proper)
    ats, tos, vecs, var = ats + a2, tos + t2, vecs + v2, var + s2
    if not ats:
        return np.empty(0, np.int64), np.empty(0, np.int64), np.empty((0, 3)), np.empty(0), proper
    at, to, vec, vr = (np.concatenate(ats).astype(np.int64), np.concatenate(tos).astype(np.int64),
                       np.concatenate(vecs), np.concatenate(var))
    key, inv = np.unique(at * n + to, return_inverse=True)
    w = 1.0 / vr
    mean = np.stack([np.bincount(inv, w * vec[:, c], minlength=key.size) for c in range(3)], axis=1)
    wsum = np.bincount(inv, w, minlength=key.size)
    norm = np.linalg.norm(mean, axis=1)
    keep = norm > 0
    mean = mean[keep] / norm[keep, None]
    return key[keep] // n, key[keep] % n, mean, 1.0 / wsum[keep], proper


def _wahba(b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations maximizing ``tr(R^T B)`` for a stack of ``B`` and the maxima."""
    u, s, vt = np.linalg.svd(b)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    s = s.copy()
    s[:, 2] *= d
    u = u.copy()
    u[:, :, 2] *= d[:, None]
    return u @ vt, s.sum(axis=1)


def relative_frames(at: np.ndarray, to: np.ndarray, vector: np.ndarray, variance: np.ndarray, proper: np.ndarray,
                    n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Edges ``(i, j)``, ``i < j``, with their relative frames ``R_ij = Q_i^T Q_j`` and weights (step 2).

    Parameters
    ----------
    at, to, vector, variance, proper
        As returned by :func:`local_directions`.
    n : int
        Number of nodes.

    Returns
    -------
    i, j : numpy.ndarray of int
    r : numpy.ndarray, shape (e, 3, 3)
        Orthogonal; a rotation unless ``i`` or ``j`` is not ``proper``.
    weight : numpy.ndarray
        The edge's information (inverse variance, radians).
    """
    key = at * n + to
    rij = np.flatnonzero(at < to)
    rji = _lookup(key, to[rij] * n + at[rij])
    rij, rji = rij[rji >= 0], rji[rji >= 0]
    i, j = at[rij], to[rij]
    ptr = np.searchsorted(at, np.arange(n + 1))
    deg = ptr[i + 1] - ptr[i]
    edge = np.repeat(np.arange(i.size), deg)
    rik = ptr[i][edge] + (np.arange(edge.size) - np.repeat(np.cumsum(deg) - deg, deg))
    k = to[rik]
    rjk = _lookup(key, j[edge] * n + k)
    ok = (rjk >= 0) & (k != j[edge])
    edge, rik, rjk = edge[ok], rik[ok], rjk[ok]
    bij, bji = vector[rij][edge], vector[rji][edge]
    ni, nj = np.cross(bij, vector[rik]), np.cross(-bji, vector[rjk])
    si, sj = np.linalg.norm(ni, axis=1), np.linalg.norm(nj, axis=1)
    good = (si > SIN_MIN) & (sj > SIN_MIN)
    edge, ni, nj = edge[good], ni[good] / si[good, None], nj[good] / sj[good, None]
    vi = variance[rij][edge] + variance[rik[good]]
    vj = variance[rji][edge] + variance[rjk[good]]
    wt = 1.0 / (vi / si[good] ** 2 + vj / sj[good] ** 2)
    ne = i.size
    tri = np.bincount(edge, minlength=ne)
    wn = np.bincount(edge, wt, minlength=ne)
    bn = np.stack([np.bincount(edge, wt * (ni[:, a] * nj[:, c]), minlength=ne) for a in range(3) for c in range(3)],
                  axis=1).reshape(ne, 3, 3)
    wu = 1.0 / (variance[rij] + variance[rji])
    bu = wu[:, None, None] * (vector[rij][:, :, None] * -vector[rji][:, None, :])
    r, score = _wahba(bu + bn)
    total = wu + wn
    use = tri >= 1
    mirror = ~(proper[i] & proper[j])
    if mirror.any():
        r2, score2 = _wahba(bn[mirror] - bu[mirror])
        miss, miss2 = total[mirror] - score[mirror], total[mirror] - score2
        flip = miss2 < miss
        sub = r[mirror]
        sub[flip] = -r2[flip]
        r[mirror] = sub
        best, other = 2.0 * np.minimum(miss, miss2), 2.0 * np.maximum(miss, miss2)  # chi-squares
        t2 = tri[mirror]
        dof = np.maximum(2 * t2 - 1, 1)  # the line and each normal: two each, less the rotation's three
        # the misfit per degree of freedom typical of these edges calibrates the (approximate) weights
        fits = t2 >= 2
        unit = float(np.median(best[fits] / dof[fits])) if fits.any() else 0.0
        unit = max(unit, 1e-12 * float(np.median(total[mirror])))
        clear = fits & (other > MIRROR_MARGIN * best) & (other > MIRROR_CHI2 * unit * (dof + 4.0 * np.sqrt(2 * dof)))
        use[np.flatnonzero(mirror)[~clear]] = False
    weight = 1.0 / (1.0 / wu + 1.0 / np.maximum(wn, 1e-300))
    return i[use], j[use], r[use], weight[use]


def _round(x: np.ndarray, proper: bool) -> np.ndarray:
    """Nearest orthogonal (``proper``: rotation) matrices of a stack."""
    u, _, vt = np.linalg.svd(x)
    if proper:
        d = np.sign(np.linalg.det(u @ vt))
        u = u.copy()
        u[:, :, 2] *= np.where(d == 0, 1.0, d)[:, None]
    return u @ vt


def synchronize_frames(n: int, i: np.ndarray, j: np.ndarray, r: np.ndarray, w: np.ndarray, *,
                       proper: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Frames ``Q`` (local to a common frame, per component) from relative frames ``R_ij ~ Q_i^T Q_j`` (step 3).

    Parameters
    ----------
    n : int
        Number of nodes.
    i, j, r, w
        Edges, relative frames and weights (:func:`relative_frames`).
    proper : bool
        Round to SO(3) (every frame a rotation) rather than O(3).

    Returns
    -------
    frames : numpy.ndarray, shape (n, 3, 3)
        NaN for nodes on no edge.  Each component is in its own common frame.
    component : numpy.ndarray of int, shape (n,)
        Component label, -1 for nodes on no edge.

    Examples
    --------
    >>> from scipy.spatial.transform import Rotation
    >>> q = Rotation.random(4, random_state=1).as_matrix()
    >>> a, b = np.array([0, 1, 2, 0]), np.array([1, 2, 3, 3])
    >>> f, comp = synchronize_frames(4, a, b, q[a].transpose(0, 2, 1) @ q[b], np.ones(4))
    >>> g = f[0] @ q[0].T  # the common frame's rotation
    >>> bool(np.allclose(f, g @ q))
    True
    """
    frames = np.full((n, 3, 3), np.nan)
    comp = np.full(n, -1)
    if not i.size:
        return frames, comp
    graph = sp.csr_matrix((np.ones(i.size), (i, j)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    on = np.zeros(n, bool)
    on[i] = on[j] = True
    labels = np.unique(label[on])
    for c, lab in enumerate(labels.tolist()):
        nodes = np.flatnonzero(label == lab)
        comp[nodes] = c
        loc = np.full(n, -1)
        loc[nodes] = np.arange(nodes.size)
        sel = (label[i] == lab)
        a, b, rr, ww = loc[i[sel]], loc[j[sel]], r[sel], w[sel]
        frames[nodes] = _spectral(nodes.size, a, b, rr, ww, proper).transpose(0, 2, 1)
    return frames, comp


def _spectral(m: int, a: np.ndarray, b: np.ndarray, r: np.ndarray, w: np.ndarray, proper: bool) -> np.ndarray:
    """Blocks ``X_i ~ Q_i^T`` from the three lowest eigenvectors of the connection Laplacian."""
    if m == 1:
        return np.eye(3)[None]
    w = w / np.median(w)  # exact records weigh ~1e18: scale-free weights keep the arithmetic in range
    deg = np.bincount(a, w, minlength=m) + np.bincount(b, w, minlength=m)
    r3 = np.arange(3)
    rows_ab = (3 * a[:, None, None] + r3[:, None] + 0 * r3).reshape(-1)
    cols_ab = (3 * b[:, None, None] + 0 * r3[:, None] + r3).reshape(-1)
    vals = (w[:, None, None] * r).reshape(-1)  # block (a, b) = w R_ab and, by swapping the indices, (b, a) = w R_ab^T
    h = sp.csr_matrix((np.concatenate([vals, vals]), (np.concatenate([rows_ab, cols_ab]),
                                                         np.concatenate([cols_ab, rows_ab]))), shape=(3 * m,) * 2)
    d3 = np.repeat(deg, 3)
    lap = sp.diags(d3) - h
    vec = lowest_connection_eigenvectors(lap, d3)
    if vec is None:  # ARPACK failed on a component too large for LAPACK: no frames for it
        return np.full((m, 3, 3), np.nan)
    x = vec.reshape(m, 3, 3)
    if proper and np.sum(np.linalg.det(x) < 0) > m / 2:
        x = -x
    return _round(x, proper)


class _Directions:
    """Normal equations of ``(I - g g^T)(p_j - p_i) = 0`` over direction records, weighted."""

    def __init__(self, n: int, at: np.ndarray, to: np.ndarray, g: np.ndarray, weight: np.ndarray):
        self.n, self.at, self.to = n, at, to
        proj = np.eye(3) - g[:, :, None] * g[:, None, :]
        self.proj = proj
        self.set_weight(weight)

    def set_weight(self, weight: np.ndarray) -> None:
        blk = weight[:, None, None] * self.proj
        r3 = np.arange(3)
        ri = 3 * self.at[:, None, None] + r3[:, None] + 0 * r3
        rj = 3 * self.to[:, None, None] + r3[:, None] + 0 * r3
        ci = 3 * self.at[:, None, None] + 0 * r3[:, None] + r3
        cj = 3 * self.to[:, None, None] + 0 * r3[:, None] + r3
        rows = np.concatenate([ri, rj, ri, rj]).reshape(-1)
        cols = np.concatenate([ci, cj, cj, ci]).reshape(-1)
        vals = np.concatenate([blk, blk, -blk, -blk]).reshape(-1)
        self.k = sp.csr_matrix((vals, (rows, cols)), shape=(3 * self.n,) * 2)

    def reduced(self, unk: np.ndarray) -> tuple[sp.csc_matrix, np.ndarray]:
        idx = (3 * unk[:, None] + np.arange(3)).ravel()
        a = self.k[idx][:, idx].tocsc()
        shift = 1e-13 * max(float(a.diagonal().max()), 1e-300)
        return (a + sp.diags(np.full(idx.size, shift))).tocsc(), idx

    def unanchored(self, nodes: np.ndarray) -> np.ndarray:
        """Positions of ``nodes`` up to scale and sign, ``nodes[0]`` at the origin: the lowest eigenvector."""
        a, idx = self.reduced(nodes[1:])
        lu = splu_spd(a)
        x = np.random.default_rng(0).standard_normal(idx.size)
        x /= np.linalg.norm(x)
        for _ in range(INVERSE_ITERATIONS):
            y = lu.solve(x)
            y /= np.linalg.norm(y)
            if y @ x < 0:
                y = -y
            done = np.linalg.norm(y - x) < 1e-13
            x = y
            if done:
                break
        pos = np.full((self.n, 3), np.nan)
        pos[nodes[0]] = 0.0
        pos[nodes[1:]] = x.reshape(-1, 3)
        return pos

    def anchored(self, unk: np.ndarray, fixed: np.ndarray, fixed_pos: np.ndarray) -> np.ndarray:
        """Least-squares positions of ``unk`` with ``fixed`` nodes at ``fixed_pos``."""
        pos = np.full((self.n, 3), np.nan)
        pos[fixed] = fixed_pos
        if not unk.size:
            return pos
        a, idx = self.reduced(unk)
        fidx = (3 * fixed[:, None] + np.arange(3)).ravel()
        rhs = -(self.k[idx][:, fidx] @ np.asarray(fixed_pos, float).ravel())
        pos[unk] = splu_spd(a).solve(rhs).reshape(-1, 3)
        return pos


def _similarity(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Orthogonal ``O``, scale ``s`` and shift ``t`` with ``y ~ s O x + t``."""
    mx, my = x.mean(axis=0), y.mean(axis=0)
    a, b = x - mx, y - my
    o = orthogonal_procrustes(a, b)[0].T  # b ~ a o^T, reflections allowed
    s = float(np.sum(b * (a @ o.T)) / max(np.sum(a * a), 1e-300))
    return o, s, my - s * (o @ mx)


def _line(x: np.ndarray) -> bool:
    sv = np.linalg.svd(x - x.mean(axis=0), compute_uv=False)
    return sv.size < 2 or sv[1] <= 0.05 * sv[0]


def _spread(n: int, at: np.ndarray, to: np.ndarray, g: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Per node, the smallest eigenvalue of the sum of ``I - g g^T`` over its records whose other end is in ``ends``."""
    acc = np.zeros((n, 3, 3))
    proj = np.eye(3) - g[:, :, None] * g[:, None, :]
    a, t = ends[to], ends[at]
    np.add.at(acc, at[a], proj[a])
    np.add.at(acc, to[t], proj[t])
    return np.linalg.eigvalsh(acc)[:, 0]


def _bodies(n: int, at: np.ndarray, to: np.ndarray, g: np.ndarray) -> list:
    """Sets of nodes whose relative positions the directions fix up to a translation and a scale.

    Each body grows from a seed pair (a record between the two nodes of most
    records not yet in a body) by adding, round by round, every node with
    :data:`DIRECTION_SPREAD` spread directions to the body (two non-parallel
    records, a triangulation): a sufficient test of parallel rigidity.  Bodies
    are disjoint, largest first; bodies of fewer than four nodes are dropped.
    """
    free = np.ones(n, bool)
    deg = np.bincount(at, minlength=n) + np.bincount(to, minlength=n)
    out = []
    while True:
        cand = free[at] & free[to]
        if not cand.any():
            break
        r = np.flatnonzero(cand)[int(np.argmax((deg[at] + deg[to])[cand]))]
        body = np.zeros(n, bool)
        body[[at[r], to[r]]] = True
        while True:
            new = free & ~body & (_spread(n, at, to, g, body) > DIRECTION_SPREAD)
            if not new.any():
                break
            body |= new
        free &= ~body
        if body.sum() >= 4:
            out.append(np.flatnonzero(body))
    out.sort(key=lambda b: -b.size)
    return out


def _lengths(x: np.ndarray, at: np.ndarray, to: np.ndarray) -> np.ndarray:
    """Squared lengths of the records' edges at positions ``x`` (the median where not given)."""
    with np.errstate(invalid="ignore"):
        d2 = np.sum((x[to] - x[at]) ** 2, axis=1)
    ok = np.isfinite(d2) & (d2 > 0)
    return np.where(ok, d2, np.median(d2[ok]) if ok.any() else 1.0)


def frame_start(measurements: Measurements, *, reference: np.ndarray | None = None) -> np.ndarray:
    """Positions of a bearing or angle network from synchronized frames (module docstring).

    Parameters
    ----------
    measurements : Measurements
        With bearing, relative-position or angle records (only those are used).
    reference : numpy.ndarray, shape (n, 3), optional
        Positions (e.g. the linear estimate) that pose, by a similarity
        fitted on the nodes both locate, a rigid body with fewer than two
        anchors or in a component where no body has :data:`ANCHORS_MIN`
        anchors not on a line; without it such bodies are left NaN.

    Returns
    -------
    numpy.ndarray, shape (n, 3)
        Anchors at their positions; NaN rows for nodes it cannot place.

    Raises
    ------
    InputError
        No bearing, relative-position or angle records, or a reference of the wrong shape.

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> from optloc.measurements import simulate
    >>> net = random_network(60, n_anchors=8, degree=12, sensors="bearing", seed=1, localizable=False)
    >>> p = frame_start(simulate(net, {"bearing": 0.01}, seed=2))
    >>> ok = np.isfinite(p).all(axis=1)
    >>> bool(ok.mean() > 0.9), bool(np.sqrt(np.mean(np.sum((p[ok] - net.positions[ok]) ** 2, axis=1))) < 2.0)
    (True, True)
    """
    net = measurements.network
    n = net.n
    if reference is not None:
        reference = np.asarray(reference, float)
        if reference.shape != (n, 3):
            raise InputError(f"frame_start: reference must have shape ({n}, 3), got {reference.shape}")
    at, to, b, var, proper = local_directions(measurements)
    anchors = net.anchor_indices
    pos = np.full((n, 3), np.nan)
    pos[anchors] = net.positions[anchors]
    if not at.size:
        return pos
    i, j, r, w = relative_frames(at, to, b, var, proper, n)
    all_proper = bool(proper[np.unique(at)].all())
    frames, comp = synchronize_frames(n, i, j, r, w, proper=all_proper)
    framed = comp[at] >= 0
    at, to, b, var, c_rec = at[framed], to[framed], b[framed], var[framed], comp[at[framed]]
    g = np.einsum("mij,mj->mi", frames[at], b)
    is_anchor = np.zeros(n, bool)
    is_anchor[anchors] = True
    for c in range(int(c_rec.max()) + 1 if c_rec.size else 0):
        mask = c_rec == c
        ca, ct, cg, cv = at[mask], to[mask], g[mask], var[mask]
        bodies = _bodies(n, ca, ct, cg)
        posed = []  # (nodes, their records, positions in the component's frame up to scale and sign)
        rot = None
        for nodes in bodies:
            inside = np.zeros(n, bool)
            inside[nodes] = True
            sel = inside[ca] & inside[ct]
            x = _up_to_scale(n, nodes, ca[sel], ct[sel], cg[sel], cv[sel])
            posed.append((nodes, sel, x))
            known = nodes[is_anchor[nodes]]
            if rot is None and known.size >= ANCHORS_MIN and not _line(net.positions[known]):
                rot = _similarity(x[known], net.positions[known])[0]
        for nodes, sel, x in posed:
            known = nodes[is_anchor[nodes]]
            if rot is not None and known.size >= 2:
                got = _anchored(n, nodes[~is_anchor[nodes]], anchors, net.positions[anchors], ca[sel], ct[sel],
                                cg[sel] @ rot.T, cv[sel])
            elif reference is not None:
                got = _pose_by_reference(nodes, x, reference)
            else:
                continue
            if got is not None:
                miss = nodes[~np.isfinite(pos[nodes]).all(axis=1)]
                pos[miss] = got[miss]
    return pos


def _up_to_scale(n: int, nodes: np.ndarray, at: np.ndarray, to: np.ndarray, g: np.ndarray,
                 var: np.ndarray) -> np.ndarray:
    """Positions of a body in the directions' frame up to scale and sign, ``nodes[0]`` at the origin."""
    eq = _Directions(n, at, to, g, 1.0 / var)
    x = eq.unanchored(nodes)  # unweighted by length, then reweighted by the lengths of this solve
    eq.set_weight(1.0 / (var * _lengths(x, at, to)))
    # the sign of x is free: the similarity to the anchors or the reference absorbs it (the projectors
    # I - g g^T of the anchored solve are those of -g)
    return eq.unanchored(nodes)


def _anchored(n: int, unk: np.ndarray, anchors: np.ndarray, anchor_pos: np.ndarray, at: np.ndarray, to: np.ndarray,
              g: np.ndarray, var: np.ndarray) -> np.ndarray:
    """Positions of ``unk`` from global directions with the anchors fixed, reweighted by the edge lengths."""
    eq = _Directions(n, at, to, g, 1.0 / var)
    lengths = np.ones(at.size)
    p = None
    for _ in range(POSITION_ROUNDS):
        eq.set_weight(1.0 / (var * lengths))
        p = eq.anchored(unk, anchors, anchor_pos)
        lengths = _lengths(p, at, to)
    return p


def _pose_by_reference(nodes: np.ndarray, x: np.ndarray, reference: np.ndarray) -> np.ndarray | None:
    """A body put on the reference positions by a similarity, or None when they share too few nodes."""
    ref = np.asarray(reference, float)
    both = nodes[np.isfinite(ref[nodes]).all(axis=1)]
    if both.size < 4 or _line(ref[both]):
        return None
    o, s, t = _similarity(x[both], ref[both])
    out = np.full_like(x, np.nan)
    out[nodes] = s * x[nodes] @ o.T + t
    return out

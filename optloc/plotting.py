"""Plots of networks, estimates, convergence and accuracy (matplotlib, an optional extra, imported lazily).

Four figures a localization study needs:

* :func:`plot_network`: the network in 3-D -- anchors, free nodes, the
  edges coloured by the measuring node's sensor kind, estimates beside the
  truth with error segments, unlocalizable nodes marked, and uncertainty
  ellipsoids (a 3x3 covariance per node, drawn at ``n_std`` standard
  deviations);
* :func:`plot_convergence`: error against rounds or messages, several methods
  on one logarithmic axis;
* :func:`plot_error_histogram`: per-node errors of one or more estimates;
* :func:`plot_error_vs_noise`: RMSE against the noise level per method, with
  the Cramér-Rao bound beside them.

Every function draws on ``ax`` when given and returns the axes; nothing is
shown or saved (``fig.savefig`` or :func:`save`).  ``pip install
'optloc[plot]'`` installs matplotlib; without it the functions raise an
``ImportError`` that says so.  Headless use needs no configuration: a new
figure is made with the object-oriented API (no ``pyplot`` state, no GUI).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from os import PathLike
from typing import TYPE_CHECKING, Any

import numpy as np

from .data_types import ArrayLike
from .exceptions import InputError

if TYPE_CHECKING:  # matplotlib is optional: names for the annotations only
    from matplotlib.axes import Axes

    from .network import Network

__all__ = ["plot_network", "plot_convergence", "plot_error_histogram", "plot_error_vs_noise", "save",
           "KIND_COLOURS"]

#: Edge colour per sensor kind of the measuring node (None: no sensor, e.g. given constraints).
KIND_COLOURS = {"relative_position": "tab:blue", "distance": "tab:orange", "bearing": "tab:green",
                "angle": "tab:purple", "ratio": "tab:brown", None: "0.7"}


def _figure(ax: Any, projection: str | None = None) -> Any:
    """``ax`` or the axes of a new figure (object-oriented: works headless, leaves pyplot alone)."""
    if ax is not None:
        return ax
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise ImportError("optloc.plotting needs matplotlib: pip install 'optloc[plot]'") from exc
    fig = Figure(figsize=(7, 6) if projection else (6.5, 4.5), layout="constrained")
    return fig.add_subplot(projection=projection) if projection else fig.add_subplot()


def _ellipsoid(ax, centre: np.ndarray, cov: np.ndarray, n_std: float, colour: str) -> None:
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    radii = n_std * np.sqrt(np.clip(vals, 0.0, None))
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 16), np.linspace(0, np.pi, 9))
    sphere = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)], axis=-1)  # (9, 16, 3)
    pts = centre + (sphere * radii) @ vecs.T
    ax.plot_wireframe(pts[..., 0], pts[..., 1], pts[..., 2], color=colour, linewidth=0.4, alpha=0.5)


def plot_network(network: Network, estimates: ArrayLike | None = None, *, truth: ArrayLike | None = None,
                 unlocalizable: Sequence = (), covariances: ArrayLike | None = None, n_std: float = 3.0,
                 show_edges: bool = True, title: str | None = None, ax: Axes | None = None) -> Axes:
    """Draw a network in 3-D, with estimates beside the truth where known.

    Parameters
    ----------
    network : Network
        Anchors, sensors and edges; its positions are the truth unless
        ``truth`` is given (NaN rows: unknown, e.g. real data).
    estimates : array_like, shape (n, 3), optional
        E.g. ``Solution.positions`` (NaN rows: not located).
    truth : array_like, shape (n, 3), optional
        Overrides ``network.positions`` as the truth.
    unlocalizable : sequence of labels
        Marked with a red cross at their true position where known, else at
        the mean of their located neighbours.
    covariances : array_like, shape (n_free, 3, 3) or (n, 3, 3), optional
        E.g. ``Solution.info["covariance"]`` of the refinement; an ellipsoid
        of ``n_std`` standard deviations is drawn around each estimate.
    show_edges : bool
        Draw the edges, coloured by the measuring node's sensor kind
        (:data:`KIND_COLOURS`).
    ax : mpl_toolkits.mplot3d.Axes3D, optional

    Returns
    -------
    Axes3D

    Examples
    --------
    >>> from optloc.generators import random_network
    >>> net = random_network(20, seed=0)
    >>> ax = plot_network(net, net.positions, unlocalizable=[net.labels[int(net.free[0])]])
    >>> ax.get_figure().savefig(__import__("io").BytesIO(), format="png")
    """
    ax = _figure(ax, "3d")
    n = network.n
    true = np.asarray(network.positions if truth is None else truth, float).reshape(n, 3)
    est = None if estimates is None else np.asarray(estimates, float).reshape(n, 3)
    # where to draw a node: the estimate if any, else the truth
    where = true.copy() if est is None else np.where(np.isfinite(est), est, true)
    anchors = np.asarray(network.anchors, bool)
    if show_edges and len(network.edges):
        e = np.asarray(network.edges)
        seg_ok = np.isfinite(where[e]).all(axis=(1, 2))
        for kind, colour in KIND_COLOURS.items():
            pick = seg_ok & np.array([network.sensors[a] == kind for a in e[:, 0]])
            for a, b in e[pick]:
                ax.plot(*where[[a, b]].T, color=colour, linewidth=0.6, alpha=0.6)
        for kind, colour in KIND_COLOURS.items():  # one legend entry per kind present
            if any(network.sensors[a] == kind for a in e[:, 0]):
                ax.plot([], [], color=colour, linewidth=1.5, label=f"edge: {kind or 'no sensor'}")
    known = np.isfinite(true).all(axis=1)
    free = ~anchors
    if (free & known).any():
        ax.scatter(*true[free & known].T, facecolors="none", edgecolors="k", s=30, label="truth")
    if est is not None:
        located = free & np.isfinite(est).all(axis=1)
        ax.scatter(*est[located].T, color="tab:red", s=12, label="estimate")
        both = located & known
        for i in np.flatnonzero(both):
            ax.plot(*np.stack([true[i], est[i]]).T, color="tab:red", linewidth=0.8)
    ax.scatter(*true[anchors].T, marker="^", color="k", s=60, label="anchor")
    if len(unlocalizable):
        idx = np.array([network.index(lab) for lab in unlocalizable], np.int64)
        pts = np.array([true[i] if known[i] else _neighbour_mean(network, where, i) for i in idx])
        ok = np.isfinite(pts).all(axis=1)
        ax.scatter(*pts[ok].T, marker="x", color="red", s=90, linewidths=2.5,
                   label=f"unlocalizable ({len(idx)})")
    if covariances is not None and est is not None:
        cov = np.asarray(covariances, float)
        rows = np.asarray(network.free) if cov.shape[0] != n else np.arange(n)
        if cov.shape != (rows.size, 3, 3):
            raise InputError(f"covariances: expected shape ({rows.size}, 3, 3) or ({n}, 3, 3), got {cov.shape}")
        for c, i in zip(cov, rows):
            if np.isfinite(c).all() and np.isfinite(est[i]).all():
                _ellipsoid(ax, est[i], c, n_std, "tab:red")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    if title:
        ax.set_title(title)
    ax.legend(loc="upper left", fontsize="small")
    return ax


def _neighbour_mean(network, where: np.ndarray, i: int) -> np.ndarray:
    nb = np.asarray(network.neighbors(i), np.int64)
    pts = where[nb] if nb.size else np.full((1, 3), np.nan)
    pts = pts[np.isfinite(pts).all(axis=1)]
    return pts.mean(axis=0) if len(pts) else np.full(3, np.nan)


def plot_convergence(curves: Mapping[str, ArrayLike | tuple], *, x: str = "rounds", ylabel: str = "error",
                     ax: Axes | None = None) -> Axes:
    """Error against rounds or messages, one line per method, logarithmic error axis.

    Parameters
    ----------
    curves : mapping
        ``name -> errors`` (one value per round, the x axis is 0, 1, ...) or
        ``name -> (xs, errors)`` (e.g. messages sent after each round).
    x : str
        Label of the x axis ("rounds", "messages", ...).

    Examples
    --------
    >>> k = np.arange(20)
    >>> ax = plot_convergence({"gradient": 0.9 ** np.arange(50), "chebyshev": (2 * k, 0.7 ** k)})
    >>> len(ax.get_lines())
    2
    """
    ax = _figure(ax)
    for name, curve in curves.items():
        if isinstance(curve, tuple):
            xs, ys = (np.asarray(c, float).ravel() for c in curve)
        else:
            ys = np.asarray(curve, float).ravel()
            xs = np.arange(ys.size, dtype=float)
        if xs.shape != ys.shape:
            raise InputError(f"curves[{name!r}]: x and error lengths differ ({xs.size} vs {ys.size})")
        keep = np.isfinite(ys) & (ys > 0)
        ax.semilogy(xs[keep], ys[keep], label=name)
    ax.set_xlabel(x)
    ax.set_ylabel(ylabel)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="small")
    return ax


def plot_error_histogram(errors: Mapping[str, ArrayLike] | ArrayLike, *, bins: int = 30, log: bool = True,
                         ax: Axes | None = None) -> Axes:
    """Histogram of per-node errors (NaN ignored), one per estimate; logarithmic bins by default.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> ax = plot_error_histogram({"linear": rng.rayleigh(1.0, 100), "refined": rng.rayleigh(0.1, 100)})
    >>> ax.get_xscale()
    'log'
    """
    ax = _figure(ax)
    sets = errors if isinstance(errors, Mapping) else {"error": errors}
    vals = {k: np.asarray(v, float).ravel() for k, v in sets.items()}
    vals = {k: v[np.isfinite(v) & ((v > 0) if log else True)] for k, v in vals.items()}
    pool = np.concatenate([v for v in vals.values()] + [np.empty(0)])
    if pool.size == 0:
        raise InputError("errors: no finite values to plot")
    edges = (np.geomspace(pool.min(), pool.max() * (1 + 1e-9), bins + 1) if log and pool.min() < pool.max()
             else np.linspace(pool.min(), pool.max() + 1e-12, bins + 1))
    for k, v in vals.items():
        ax.hist(v, bins=edges, histtype="step", linewidth=1.5, label=f"{k} (n={v.size})")
    if log:
        ax.set_xscale("log")
    ax.set_xlabel("error per node")
    ax.set_ylabel("nodes")
    ax.legend(fontsize="small")
    return ax


def plot_error_vs_noise(sigmas: ArrayLike, curves: Mapping[str, ArrayLike], *, bound: ArrayLike | None = None,
                        xlabel: str = "noise sigma", ax: Axes | None = None) -> Axes:
    """RMSE against the noise level, one line per method, the Cramér-Rao bound dashed; log-log axes.

    Examples
    --------
    >>> s = np.array([1e-3, 1e-2, 1e-1])
    >>> ax = plot_error_vs_noise(s, {"linear": 30 * s, "refined": 1.1 * s}, bound=s)
    >>> [ln.get_label() for ln in ax.get_lines()]
    ['linear', 'refined', 'Cramér-Rao bound']
    """
    ax = _figure(ax)
    s = np.asarray(sigmas, float).ravel()
    for name, ys in curves.items():
        ys = np.asarray(ys, float).ravel()
        if ys.shape != s.shape:
            raise InputError(f"curves[{name!r}]: expected {s.size} values (one per sigma), got {ys.size}")
        ax.loglog(s, ys, marker="o", label=name)
    if bound is not None:
        ax.loglog(s, np.asarray(bound, float).ravel(), "k--", label="Cramér-Rao bound")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("RMSE")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="small")
    return ax


def save(ax: Axes, path: str | PathLike, *, dpi: int = 120) -> None:
    """Save the figure of ``ax`` (PNG, SVG, PDF by the suffix of ``path``)."""
    ax.get_figure().savefig(path, dpi=dpi)

"""optloc.plotting renders headless (Agg, object-oriented figures) and marks what it is asked to mark."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("matplotlib")

import optloc  # noqa: E402
from optloc.exceptions import InputError  # noqa: E402
from optloc.generators import random_network  # noqa: E402
from optloc.plotting import (  # noqa: E402
    plot_convergence,
    plot_error_histogram,
    plot_error_vs_noise,
    plot_network,
    save,
)


def _png_ok(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5_000  # a real picture, not an empty canvas


def test_network_with_estimates_truth_and_ellipsoids(tmp_path):
    net = random_network(30, n_anchors=5, degree=8, sensors="mixed", seed=1)
    est = net.positions + 0.3 * np.random.default_rng(0).standard_normal(net.positions.shape)
    cov = np.tile(0.01 * np.eye(3), (net.free.size, 1, 1))
    ax = plot_network(net, est, covariances=cov, title="mixed")
    labels = ax.get_legend_handles_labels()[1]
    assert {"anchor", "truth", "estimate"} <= set(labels)
    assert any(lab.startswith("edge: ") for lab in labels)
    save(ax, tmp_path / "net.png")
    _png_ok(tmp_path / "net.png")


def test_unlocalizable_nodes_are_marked(tmp_path):
    # fang2020 Fig. 4 without its third constraint: f3 is not determined
    prob = optloc.load_problem(__import__("known_answers").PROBLEMS / "fang2020_fig4.json")
    prob.constraints = prob.constraints[:2]
    net = prob.network
    sol = optloc.solve_closed_form(optloc.build_system(prob).anchored, partial=True)
    assert sol.unlocalizable
    ax = plot_network(net, sol.positions, unlocalizable=sol.unlocalizable)
    marked = [lab for lab in ax.get_legend_handles_labels()[1] if lab.startswith("unlocalizable")]
    assert marked == [f"unlocalizable ({len(sol.unlocalizable)})"]
    save(ax, tmp_path / "unloc.png")
    _png_ok(tmp_path / "unloc.png")


def test_convergence_histogram_and_noise_curves(tmp_path):
    k = np.arange(100)
    ax = plot_convergence({"gradient": 0.95**k, "chebyshev": (3 * k[:40], 0.7 ** k[:40])}, x="messages")
    assert [ln.get_label() for ln in ax.get_lines()] == ["gradient", "chebyshev"]
    assert ax.get_yscale() == "log" and ax.get_xlabel() == "messages"
    save(ax, tmp_path / "conv.png")
    _png_ok(tmp_path / "conv.png")
    rng = np.random.default_rng(2)
    ax = plot_error_histogram({"linear": rng.rayleigh(2.0, 200), "refined": np.append(rng.rayleigh(0.1, 200), np.nan)})
    assert len(ax.patches) == 2
    save(ax, tmp_path / "hist.png")
    _png_ok(tmp_path / "hist.png")
    s = np.geomspace(1e-3, 1e-1, 4)
    ax = plot_error_vs_noise(s, {"linear": 40 * s, "refined": 1.05 * s}, bound=s)
    assert ax.get_xscale() == ax.get_yscale() == "log"
    save(ax, tmp_path / "noise.png")
    _png_ok(tmp_path / "noise.png")


def test_bad_input_is_refused():
    net = random_network(10, seed=0)
    with pytest.raises(InputError, match="covariances"):
        plot_network(net, net.positions, covariances=np.zeros((2, 3, 3)))
    with pytest.raises(InputError, match="one per sigma"):
        plot_error_vs_noise([1, 2], {"x": [1, 2, 3]})
    with pytest.raises(InputError, match="no finite"):
        plot_error_histogram([np.nan])
    with pytest.raises(InputError, match="lengths differ"):
        plot_convergence({"x": ([1, 2], [1.0])})

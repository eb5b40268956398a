"""The README's picture: fang2020 Fig. 5 with noisy records, refined; its RMSE beside the bound.

    python notebooks/figures/make_readme_figure.py   # writes notebooks/figures/fang2020_fig5_noisy.png
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402

import optloc  # noqa: E402
from optloc.accuracy.refine import refine, refinement_start  # noqa: E402
from optloc.plotting import plot_network, save  # noqa: E402

HERE = Path(__file__).resolve().parent
prob = optloc.load_problem(HERE.parents[1] / "problems" / "fang2020_fig5.json")
net = prob.network
noise = {"relative_position": 0.3, "distance": 0.3, "bearing": 0.02, "angle": 0.02, "ratio": 0.01}
asm = optloc.build_system(optloc.Problem(net, noise=noise, seed=5))
lin = optloc.solve_closed_form(asm.anchored, partial=True)
start, _ = refinement_start(asm.measurements, lin.positions)
sol = refine(asm.measurements, start)
bound = float(np.sqrt(np.nanmean(np.trace(sol.info["covariance"], axis1=1, axis2=2))))
ax = plot_network(net, sol.positions,
                  title=f"fang2020 Fig. 5, noisy records: refined RMSE {sol.rmse(net.positions):.2f} "
                        f"(bound {bound:.2f}; linear estimate {lin.rmse(net.positions):.1f})")
ax.get_figure().set_size_inches(8, 6.5)
save(ax, HERE / "fang2020_fig5_noisy.png", dpi=90)
print(f"linear {lin.rmse(net.positions):.3f}, refined {sol.rmse(net.positions):.3f}, bound {bound:.3f}")

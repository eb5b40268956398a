"""Chebyshev semi-iteration, neighbour-only spectral bounds, and the base's message counting."""


import numpy as np
import pytest
import scipy.linalg as la
from known_answers import PROBLEMS, load_system

from optloc.constraints import ConstraintBatch
from optloc.distributed import IterativeMethod, NeighbourStructure
from optloc.distributed.accelerated import modified_chebyshev, neighbour_spectral_bounds, solve_chebyshev
from optloc.exceptions import ConvergenceError, InputError, NotLocalizableError
from optloc.solvers import solve_closed_form
from optloc.system import ConstraintSystem

BUNDLED = sorted(p.name for p in PROBLEMS.glob("*.json"))



class BestStepGradient(IterativeMethod):
    """The sampled gradient law with the best fixed step 2 / (lambda_min + lambda_max) (exact eigenvalues)."""

    method = "gradient"

    def start(self, x0):
        k = self.part.K_ff.toarray()
        ev = la.eigvalsh(k)
        self.k, self.c, self.x = k, self.part.K_fa @ self.pa, x0
        self.alpha = 2.0 / (ev[0] + ev[-1])

    def step(self):
        self.x = self.x - self.alpha * (self.k @ self.x + self.c)
        return self.relative_bound(float(np.linalg.norm(self.k @ self.x + self.c)))

    def estimate(self):
        return self.x


def _rounds_to(sol, fraction):
    e = np.asarray(sol.info["errors"])
    hit = np.flatnonzero(e <= fraction * e[0])
    assert hit.size, "never reached"
    return sol.info["cum_rounds"][hit[0]]


@pytest.mark.parametrize("seed", range(4))
def test_modified_chebyshev_matches_stieltjes(seed):
    rng = np.random.default_rng(seed)
    t, w = rng.uniform(-1, 1, 200), rng.uniform(0, 1, 200)
    n = 12
    mu = np.array([(w * np.cos(l * np.arccos(t))).sum() for l in range(2 * n)])
    alpha, beta = modified_chebyshev(mu)
    # discrete Stieltjes procedure on the measure itself
    p_old, p, a_ref, b_ref, nrm_old = np.zeros_like(t), np.ones_like(t), [], [w.sum()], None
    for k in range(n):
        nrm = (w * p**2).sum()
        a_ref.append((w * t * p**2).sum() / nrm)
        if k:
            b_ref.append(nrm / nrm_old)
        p_old, p, nrm_old = p, (t - a_ref[-1]) * p - (b_ref[-1] if k else 0.0) * p_old, nrm
    np.testing.assert_allclose(alpha, a_ref, atol=1e-12)
    np.testing.assert_allclose(beta, b_ref, rtol=1e-10)


def test_spectral_bounds_bracket_the_spectrum():
    system, net = load_system("fang2020_fig5.json")
    ev = la.eigvalsh(system.partition(net.anchors).K_ff.toarray())
    est = neighbour_spectral_bounds(system.anchored(net.anchors), seed=1)
    assert ev[0] <= est.theta_min * (1 + 1e-9) and est.theta_max <= ev[-1] * (1 + 1e-9)
    assert ev[-1] <= est.gershgorin
    structure = NeighbourStructure(system.anchored(net.anchors))
    per, red = structure.product_cost(), structure.reduction_cost()
    assert est.cost.rounds == est.steps * per.rounds + 2 * red.rounds


@pytest.mark.parametrize("name", BUNDLED)
def test_chebyshev_matches_closed_form(name):
    system, net = load_system(name)
    ref = solve_closed_form(system.anchored(net.anchors, net.positions[net.anchors]))
    sol = solve_chebyshev(system.anchored(net.anchors, net.positions), truth=ref.positions)
    assert sol.status == "optimal" and sol.error_bound <= 1e-8
    x, xr = sol.positions[sol.free], ref.positions[ref.free]
    # the bound is tight here (the slowest mode is left): allow for the reference's own rounding
    assert np.linalg.norm(x - xr) <= (sol.error_bound + 1e-10) * sol.info["extent"]
    assert sol.info["bounds"][1] >= la.eigvalsh(system.partition(net.anchors).M_ff.toarray())[-1]


def test_ten_times_fewer_rounds_than_best_step_gradient():
    system, net = load_system("random_mixed_100.json")
    ref = solve_closed_form(system.anchored(net.anchors, net.positions[net.anchors]))
    cheb = solve_chebyshev(system.anchored(net.anchors, net.positions), truth=ref.positions, tolerance=1e-9)
    grad = BestStepGradient(system.anchored(net.anchors, net.positions), truth=ref.positions, tolerance=1e-9,
                            max_iterations=500_000).solve()
    assert grad.status == cheb.status == "optimal"
    assert grad.info["rounds_per_step"] == cheb.info["rounds_per_step"] == 2  # owner relay
    assert 10 * _rounds_to(cheb, 1e-6) <= _rounds_to(grad, 1e-6)


def test_upper_bound_below_lambda_max_is_reported_not_silent():
    system, net = load_system("fang2020_fig5.json")
    lam_max = la.eigvalsh(system.partition(net.anchors).K_ff.toarray())[-1]
    with pytest.raises(ConvergenceError, match="chebyshev: diverged at iteration"):
        solve_chebyshev(system.anchored(net.anchors, net.positions), bounds=(0.01, 0.3 * lam_max), adaptive=False)
    with pytest.warns(UserWarning, match="diverged"):
        sol = solve_chebyshev(system.anchored(net.anchors, net.positions), bounds=(0.01, 0.3 * lam_max), adaptive=False,
                              on_divergence="return")
    assert sol.status == "diverged"


def test_bad_bounds_and_unlocalizable():
    system, net = load_system("fang2020_fig4.json")
    with pytest.raises(InputError, match="bounds: expected 0 < a < b"):
        solve_chebyshev(system.anchored(net.anchors, net.positions), bounds=(2.0, 1.0))
    b = ConstraintBatch([[0, 1, 2]], weights=[[1.0, -2.0, 1.0]])
    with pytest.raises(NotLocalizableError, match="free nodes 3"):
        solve_chebyshev(ConstraintSystem([b], 4).anchored([0, 2], np.zeros((2, 3))), check=True)


def test_relay_through_owner_costs_a_round_unless_members_are_neighbours():
    # node 0 measured 1, 2, 3 and built a constraint over them; 1 and 2 are free
    b = ConstraintBatch([[1, 2, 3]], weights=[[1.0, -2.0, 1.0]], owner=[0])
    system = ConstraintSystem([b], 4)
    relay = NeighbourStructure(system.anchored([0, 3]))
    assert relay.product_cost() == (4, 2)          # 1, 2 -> 0; 0 -> 1, 2
    assert relay.owner_exchange_cost() == (4, 2)
    direct = NeighbourStructure(system.anchored([0, 3]), edges=[[1, 2]])
    assert direct.local.tolist() == [True]
    assert direct.product_cost() == (2, 1)          # 1 <-> 2
    assert direct.setup_cost() == (3, 1)            # anchor 3 -> members 1, 2 and owner 0
    assert direct.reduction_cost() == (2 * 3, 2)    # star at 0: depth 1, up and down
    with pytest.raises(InputError, match="edges: node index out of range"):
        NeighbourStructure(system.anchored([0, 3]), edges=[[1, 9]])

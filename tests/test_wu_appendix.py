"""wu-gravity-relative-position Appendix 1: the characteristic equation of the primal-dual map.

The printed equation is ``lambda^2 + lambda + eps gamma = 0``; eliminating ``x`` from the
printed eigenvector equations gives ``eps gamma = lambda - lambda^2``, i.e.
``lambda^2 - lambda + eps gamma = 0``, whose roots ``(1 +- sqrt(1 - 4 eps gamma)) / 2`` are
the ones the paper goes on to use.  These tests show it on the actual iteration matrix.
"""

import numpy as np
import pytest


def _iteration_matrix(h: np.ndarray, eps: float) -> np.ndarray:
    m, n = h.shape
    return np.block([[np.zeros((m, m)), h], [-eps * h.T, np.eye(n)]])


def _match(computed: np.ndarray, predicted: np.ndarray) -> float:
    """Largest distance from each predicted eigenvalue to the nearest computed one."""
    return float(np.abs(predicted[:, None] - computed[None, :]).min(axis=1).max())


@pytest.mark.parametrize("seed", range(4))
def test_characteristic_equation_has_minus_lambda(seed):
    rng = np.random.default_rng(seed)
    m, n = 7, 4
    h = rng.standard_normal((m, n))
    gamma = np.linalg.eigvalsh(h.T @ h)
    eps = 0.8 / gamma.max()
    lam = np.linalg.eigvals(_iteration_matrix(h, eps))
    right = np.concatenate([np.roots([1.0, -1.0, eps * g]) for g in gamma])
    printed = np.concatenate([np.roots([1.0, 1.0, eps * g]) for g in gamma])
    assert _match(lam, right) < 1e-10
    assert _match(lam, printed) > 0.5  # the printed roots are not eigenvalues of the map
    # the m - n remaining eigenvalues are 0 (zeta directions outside the range of H)
    assert np.sum(np.abs(lam) < 1e-10) == m - n


def test_step_bound_follows_from_the_corrected_equation():
    # |lambda| < 1 for both roots iff 0 < eps gamma < 1: the printed bound eps < 1 / lambda_max(Phi)
    rng = np.random.default_rng(5)
    h = rng.standard_normal((6, 3))
    gmax = np.linalg.eigvalsh(h.T @ h).max()
    inside = np.abs(np.linalg.eigvals(_iteration_matrix(h, 0.99 / gmax))).max()
    outside = np.abs(np.linalg.eigvals(_iteration_matrix(h, 1.01 / gmax))).max()
    assert inside < 1 < outside

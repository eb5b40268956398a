"""Known-answer problems shared by the tests (after cvxpy's ``solver_test_helpers``).

Each :class:`KnownAnswer` is a noise-free system with its exact positions;
:data:`CONTRACT_CASES` says which registered method runs on which problem
with which options, so that every method of :data:`optloc.methods.METHODS`
meets at least one exact answer (``tests/test_methods_contract.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from optloc import AnchoredSystem, ConstraintSystem, Network, Problem, build_system, load_problem

PROBLEMS = Path(__file__).resolve().parent.parent / "problems"

#: chen2022 Fig. 2 links of partial communication: at 3iT, at (3i+2)T.
FIG2_LINKS = [[(3, 4), (3, 6), (5, 6), (4, 5)], [(3, 5), (4, 6)]]


def load_bundled(name: str) -> Problem:
    """A bundled problem file, ``problems/<name>.json`` (the suffix may be given)."""
    return load_problem(PROBLEMS / (name if name.endswith(".json") else f"{name}.json"))


def load_system(name: str) -> tuple[ConstraintSystem, Network]:
    """The constraint system and the network of a bundled problem."""
    prob = load_bundled(name)
    return build_system(prob).system, prob.network


@dataclass(frozen=True)
class KnownAnswer:
    """A noise-free system and its exact positions."""

    name: str
    anchored: AnchoredSystem
    truth: np.ndarray
    edges: np.ndarray

    @property
    def scale(self) -> float:
        """Extent of the network (for relative tolerances)."""
        return float(np.ptp(self.truth, axis=0).max())


@cache
def known_answer(name: str) -> KnownAnswer:
    """The known answer built from ``problems/<name>.json`` (cached: read-only values)."""
    prob = load_bundled(name)
    asm = build_system(prob)
    return KnownAnswer(name, asm.anchored, prob.network.positions.copy(), prob.network.edges)


#: Problems by constraint type: scalar displacement, tetrahedral 6-row blocks, gravity 2- and 1-row blocks.
KNOWN = ("fang2020_fig4", "chen2022_fig2", "wu_gravity_20")

#: (method, problem, options, relative tolerance on the positions).
CONTRACT_CASES = [
    *[("closed_form", p, {}, 1e-10) for p in KNOWN],
    *[("cvxpy", p, {}, 1e-6) for p in KNOWN],
    ("cvxpy", "chen2022_fig2", {"solver": "osqp"}, 1e-4),
    ("admm", "wu_gravity_20", {"tolerance": 1e-9}, 1e-6),
    ("admm", "fang2020_fig4", {"tolerance": 1e-10}, 1e-6),
    ("chebyshev", "chen2022_fig2", {"tolerance": 1e-10}, 1e-6),
    ("chebyshev", "wu_gravity_20", {"tolerance": 1e-10}, 1e-6),
    ("cg", "chen2022_fig2", {"tolerance": 1e-10}, 1e-6),
    ("cg", "wu_gravity_20", {"tolerance": 1e-10, "preconditioner": "none"}, 1e-6),
    ("cg", "fang2020_fig4", {"tolerance": 1e-10}, 1e-6),
    ("gradient", "fang2020_fig4", {"tolerance": 1e-10}, 1e-6),
    ("flow", "fang2020_fig4", {"tau": 1.0}, 1e-4),
    ("aperiodic", "chen2022_fig2", {"intervals": [0.2, 0.1], "tolerance": 1e-10, "max_iterations": 40_000}, 1e-6),
    ("partial_communication", "chen2022_fig2",
     {"intervals": [0.2, 0.1], "links": FIG2_LINKS, "tolerance": 1e-10, "max_iterations": 40_000}, 1e-6),
    ("primal_dual", "wu_gravity_20", {"tolerance": 1e-8, "max_iterations": 20_000}, 1e-4),
    ("sequential", "fang2020_fig4", {}, 1e-10),
    ("sequential", "wu_gravity_20", {}, 1e-10),
]

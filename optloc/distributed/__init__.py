"""Neighbour-only distributed methods; every one returns :class:`~optloc.solvers.result.Solution`.

Every solver takes an :class:`~optloc.system.AnchoredSystem` first (the
constraints, anchors and anchor positions) and its options by keyword.  The
shared base (:mod:`optloc.distributed.base`) counts messages and rounds and
owns the stopping rules; see its docstring for the interface.

Methods: consensus ADMM (:func:`solve_admm`), Chebyshev semi-iteration
(:func:`solve_chebyshev`), block-Jacobi preconditioned conjugate gradients
(:func:`solve_cg`, two counted reductions a step), the gradient laws of fang2020 / chen2022
(:func:`gradient_flow`, :func:`gradient_descent`, :func:`aperiodic_sampling`,
:func:`partial_communication`), wu's primal-dual iteration
(:func:`primal_dual`), sequential localization (:func:`sequential_localization`,
fang2020 Algorithm 4), and partitioned execution of ADMM or the gradient law
in-process or on MPI (:func:`solve_partitioned`).

None of them runs the centralized closed form by default; ``check=True``
makes them refuse a non-localizable system by its verdict first (ADMM,
Chebyshev, the partitioned engine) or name the nodes it cannot locate when
the spectrum of ``M_ff`` is singular (the gradient laws and primal-dual,
which compute spectral bounds, :mod:`optloc.distributed.spectral`, anyway).
Schedule analysis: :func:`cycle_contraction`, :func:`lemma5_conditions`,
:func:`pattern_from_instants`; the node-by-node gradient :class:`LocalGradient`.
"""

from ..exceptions import RankFailure
from ._schedules import LocalGradient, cycle_contraction, lemma5_conditions, pattern_from_instants
from .accelerated import Chebyshev, SpectralEstimate, neighbour_spectral_bounds, solve_chebyshev
from .admm import ADMM, solve_admm
from .base import Cost, IterativeMethod, NeighbourStructure
from .blocks import ConstraintBlock
from .cg import ConjugateGradient, solve_cg
from .engine import partition_nodes, solve_partitioned
from .laws import aperiodic_sampling, gradient_descent, gradient_flow, partial_communication
from .primal_dual import primal_dual
from .sequential import sequential_localization
from .spectral import SpectralBounds, checked_bounds, spectral_bounds

__all__ = [
    "ADMM",
    "solve_admm",
    "Chebyshev",
    "solve_chebyshev",
    "solve_cg",
    "ConjugateGradient",
    "SpectralEstimate",
    "neighbour_spectral_bounds",
    "SpectralBounds",
    "spectral_bounds",
    "checked_bounds",
    "gradient_flow",
    "gradient_descent",
    "aperiodic_sampling",
    "partial_communication",
    "primal_dual",
    "sequential_localization",
    "solve_partitioned",
    "partition_nodes",
    "RankFailure",
    "Cost",
    "IterativeMethod",
    "NeighbourStructure",
    "ConstraintBlock",
    "LocalGradient",
    "cycle_contraction",
    "lemma5_conditions",
    "pattern_from_instants",
]

"""Neighbour-only distributed methods; every one returns :class:`~optloc.solvers.result.Solution`.

The shared base (:mod:`optloc.distributed.base`) counts messages and rounds
and owns the stopping rules; see its docstring for the interface.

Methods: consensus ADMM (:func:`solve_admm`), Chebyshev semi-iteration
(:func:`solve_chebyshev`), the gradient laws of fang2020 / chen2022
(:func:`gradient_flow`, :func:`gradient_descent`, :func:`aperiodic_sampling`,
:func:`partial_communication`), wu's primal-dual iteration
(:func:`primal_dual`), sequential localization (:func:`sequential_localization`,
fang2020 Algorithm 4), and partitioned execution of ADMM or the gradient law
in-process or on MPI (:func:`solve_partitioned`).
"""

from .accelerated import Chebyshev, SpectralEstimate, neighbour_spectral_bounds, solve_chebyshev
from .admm import ADMM, solve_admm
from .base import Cost, IterativeMethod, NeighbourStructure, check_localizable, prepare
from .engine import RankFailure, partition_nodes, solve_partitioned
from .laws import aperiodic_sampling, gradient_descent, gradient_flow, partial_communication
from .primal_dual import primal_dual
from .sequential import sequential_localization

__all__ = [
    "ADMM",
    "solve_admm",
    "Chebyshev",
    "solve_chebyshev",
    "SpectralEstimate",
    "neighbour_spectral_bounds",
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
    "check_localizable",
    "prepare",
]

"""Neighbour-only distributed methods; every one returns :class:`~optloc.solvers.result.Solution`.

The shared base (:mod:`optloc.distributed.base`) counts messages and rounds
and owns the stopping rules; see its docstring for the interface.
"""

from .accelerated import Chebyshev, SpectralEstimate, solve_chebyshev, spectral_bounds
from .admm import ADMM, solve_admm
from .engine import RankFailure, partition_nodes, solve_partitioned
from .base import Cost, IterativeMethod, NeighbourStructure, check_localizable, prepare

__all__ = ["ADMM", "solve_admm", "Chebyshev", "solve_chebyshev", "SpectralEstimate", "spectral_bounds", "solve_partitioned", "partition_nodes", "RankFailure", "Cost", "IterativeMethod", "NeighbourStructure", "check_localizable", "prepare"]

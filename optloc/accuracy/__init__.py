"""Accuracy under noise: measurement Jacobians, identifiability, Fisher information and Cramér-Rao bounds.

* :mod:`~optloc.accuracy.jacobian` -- sparse Jacobian of every record with
  respect to the free positions and the local frames (nuisance);
* :mod:`~optloc.accuracy.identifiability` -- "determined by the measurements
  to first order", per node;
* :mod:`~optloc.accuracy.fisher` -- Fisher information of the raw
  measurements with each record's sigma, frames eliminated;
* :mod:`~optloc.accuracy.crb` -- per-node Cramér-Rao bound and network RMSE
  bound (selected inversion of the sparse information);
* :mod:`~optloc.accuracy.frames` -- per-node least-squares frames from given positions;
* :mod:`~optloc.accuracy.refine` -- maximum-likelihood refinement on the raw measurements;
* :mod:`~optloc.accuracy.stitch` -- the start of range networks: local patch embeddings stitched
  by synchronization (the refinement's start where the linear estimate is too far off).
"""

from .crb import CramerRaoBound, crb
from .fisher import FisherInformation, fisher_information
from .frames import estimate_frames
from .identifiability import Identifiability, identifiability
from .jacobian import MeasurementJacobian, measurement_jacobian

__all__ = ["measurement_jacobian", "MeasurementJacobian", "identifiability", "Identifiability", "fisher_information",
           "FisherInformation", "crb", "CramerRaoBound", "estimate_frames"]

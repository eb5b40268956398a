"""Accuracy under noise: measurement Jacobians, identifiability, Fisher information and Cramér-Rao bounds.

* :mod:`~optloc.accuracy.jacobian` -- sparse Jacobian of every record with
  respect to the free positions and the local frames (nuisance);
* :mod:`~optloc.accuracy.identifiability` -- "determined by the measurements
  to first order", per node;
* :mod:`~optloc.accuracy.fisher` -- Fisher information of the raw
  measurements with each record's sigma, frames eliminated;
* :mod:`~optloc.accuracy.crb` -- per-node Cramér-Rao bound and network RMSE
  bound (selected inversion of the sparse information);
* :mod:`~optloc.accuracy.frames` -- per-node least-squares frames from given positions.
"""

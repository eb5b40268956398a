"""The numerical core below :mod:`optloc.solvers` and :mod:`optloc.localizability`.

* :mod:`~optloc.linalg.tolerances` -- every rank, node and dense-size limit;
* :mod:`~optloc.linalg.factor` -- sparse SPD factorization with its
  singularity indicators (:func:`factor_spd`, :class:`Factorization`,
  :func:`unanchored`);
* :mod:`~optloc.linalg.nullspace` -- the null space of ``R_f`` with the
  pinned factorization behind it (:func:`rf_nullspace`, :class:`NullSpace`)
  and of any sparse PSD matrix (:func:`psd_null`);
* :mod:`~optloc.linalg.dense` -- dense and Lanczos null spaces.
"""

from .dense import gram_nullspace, psd_nullspace
from .factor import Factorization, factor_spd, lambda_min, splu_spd, unanchored
from .nullspace import NullSpace, psd_null, rf_nullspace
from .tolerances import BORDERLINE, NODE_TOL, RANK_RTOL

__all__ = [
    "NullSpace",
    "rf_nullspace",
    "psd_null",
    "psd_nullspace",
    "gram_nullspace",
    "Factorization",
    "factor_spd",
    "splu_spd",
    "lambda_min",
    "unanchored",
    "RANK_RTOL",
    "NODE_TOL",
    "BORDERLINE",
]

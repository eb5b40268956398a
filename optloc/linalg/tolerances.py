"""Every rank, node and dense-size limit of the numerical core, documented once.

Rank decisions are relative to the scale of the matrix: ``A`` (``M_ff``,
``K_ff``, or any positive semidefinite matrix handed to
:func:`optloc.linalg.nullspace.psd_null`) has a null direction when an
eigenvalue is ``<= rank_tolerance * ||A||_1``.  Public functions take these
as ``rank_tolerance=`` and ``node_tolerance=`` and default to the values
here, so the closed form, the verdict and the distributed check agree.
"""

from __future__ import annotations

__all__ = [
    "RANK_RTOL",
    "BORDERLINE",
    "NODE_TOL",
    "SEQUENTIAL_RANK_RTOL",
    "PIN_TOL",
    "BACKWARD_TOL",
    "NULL_ACCURACY",
    "DENSE_UNKNOWNS",
    "DENSE_RF_ENTRIES",
    "DENSE_LIMIT",
    "LOCAL_GROUP_LIMIT",
    "DENSE_EIG_LIMIT",
    "ND_MIN",
]

# ----------------------------------------------------------------- rank decisions
#: ``M_ff`` counts as singular when ``lambda_min <= RANK_RTOL * ||M_ff||_1``.
#: Exact null directions computed in double precision sit at 1e-19..1e-15 of
#: the norm (rounding); large sparse networks have genuine soft modes from
#: 1e-12 up (e.g. 1.4e-12 on a 1e5-node network of mean degree 10), which a
#: threshold of 1e-10 would misread as null, moving every node.  1e-12 keeps
#: three orders above rounding; solutions keep at least four digits, and an
#: eigenvalue within a factor 100 of it (``cond >= 1e10``) gives an
#: ``IllConditionedWarning``.
RANK_RTOL = 1e-12
#: An eigenvalue within this factor of the threshold, on either side, makes the
#: result tolerance-dependent or few-digit: ``IllConditionedWarning``.
BORDERLINE = 100.0
#: A free node is unlocalizable when a unit null vector of ``M_ff`` has a
#: component above this on one of its coordinates.
NODE_TOL = 1e-6
#: Sequential localization (:mod:`optloc.distributed.sequential`): a block (or
#: its projection) has full rank when its smallest singular value exceeds
#: ``SEQUENTIAL_RANK_RTOL`` times the largest weight of the constraints used.
SEQUENTIAL_RANK_RTOL = 1e-8
#: Unknowns whose pivot is below this fraction of their diagonal entry are
#: pinned before refactoring (generous: over-pinning is exact, only costlier).
PIN_TOL = 1e-6
#: Normwise backward error of one solve above which a factorization is not trusted
#: (a stable one gives a small multiple of the machine epsilon).
BACKWARD_TOL = 1e-10
#: Null vectors from the shifted factorization farther than this from the
#: null space (residual over the spectral gap) are recomputed exactly; well
#: below NODE_TOL so the per-node verdicts do not depend on the shift.
NULL_ACCURACY = 1e-9

# ----------------------------------------------------------------- dense-size limits
#: Up to this many unknowns the null space of ``M_ff`` comes from a dense
#: decomposition (robust, and faster than pinning at this size).
DENSE_UNKNOWNS = 500
#: Largest dense ``R_f`` (entries) the dense path decomposes by SVD instead of ``eigh(M_ff)``.
DENSE_RF_ENTRIES = 5 * 10**7
#: Up to this order :func:`optloc.linalg.dense.psd_nullspace` is a dense
#: eigendecomposition (exact and robust, at most 72 MB); above it shift-invert
#: Lanczos on the sparse matrix.
DENSE_LIMIT = 3000
#: Largest union support of a group of local null vectors decided by a dense
#: eigendecomposition (:mod:`optloc.linalg._pivots`).
LOCAL_GROUP_LIMIT = 1000
#: Up to this order the spectral bounds of the iteration matrices of
#: :mod:`optloc.distributed` come from a dense eigendecomposition.
DENSE_EIG_LIMIT = 1500

# ----------------------------------------------------------------- factorization
#: METIS nested dissection above this many unknowns, SuperLU's minimum degree
#: on ``A^T + A`` below it (see benchmarks/RESULTS.md).
ND_MIN = 2000

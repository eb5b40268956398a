"""Stress check of the sparse null-space path against dense eigendecompositions.

    python benchmarks/verify_nullspace.py --seed 1 --count 150 --max-free 900

Draws random geometric mixed networks (five sensor kinds, 8 anchors, mean
degree 7-15), computes the verdict of ``rf_nullspace`` on the sparse path
(``dense_limit=0``) and on the dense path, and prints every network where the
nullity or a per-node freedom differs.  Draws with an eigenvalue of ``K_ff``
within a factor 10 of the threshold are skipped: there the count depends on
the tolerance (the checker warns).  ``tests/test_pivots.py`` runs the same
comparison on a dozen hypothesis draws; this script runs hundreds.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import optloc.linalg.dense as dense_nullspace
from optloc import ConstraintSystem, displacement_constraints, random_network, simulate
from optloc.linalg import rf_nullspace
from optloc.linalg.tolerances import RANK_RTOL

DEGREES = [(7, 4), (9, 5), (12, 8), (10, 6), (8, 4)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--count", type=int, default=100)
    ap.add_argument("--max-free", type=int, default=900)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    mismatches = skipped = 0
    t0 = time.perf_counter()
    for _ in range(args.count):
        n = int(rng.integers(40, args.max_free))
        degree, min_degree = DEGREES[rng.integers(len(DEGREES))]
        seed = int(rng.integers(10**6))
        net = random_network(n, n_anchors=8, degree=degree, min_degree=min_degree, seed=seed, localizable=False)
        system = ConstraintSystem(displacement_constraints(simulate(net, seed=seed + 1)).batches, net.n)
        k = system.partition(net.anchors).K_ff.toarray()
        w = np.linalg.eigvalsh(k) / np.abs(k).sum(axis=0).max()
        if ((w > RANK_RTOL / 10) & (w < RANK_RTOL * 10)).any():
            skipped += 1
            continue
        dense_nullspace.DENSE_LIMIT = 10**6  # the reference is a full dense eigendecomposition at any size
        dense = rf_nullspace(system.anchored(net.anchors), dense_limit=10**6)
        sparse = rf_nullspace(system.anchored(net.anchors), dense_limit=0)
        if sparse.nullity != dense.nullity or (sparse.freedom() != dense.freedom()).any():
            mismatches += 1
            print(f"MISMATCH n_free={n} degree={degree} min_degree={min_degree} seed={seed}: nullity "
                  f"{sparse.nullity} (sparse) vs {dense.nullity} (dense), path {sparse.stats.get('null_method')}",
                  flush=True)
    print(f"{args.count} networks, {mismatches} mismatches, {skipped} skipped as borderline, "
          f"{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()

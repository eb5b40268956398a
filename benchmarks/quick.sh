#!/usr/bin/env bash
# The quick subset of the benchmarks (about 3 minutes on 2 cores): closed form and
# the localizability check at 10^4, CVXPY at 10^3, the gradient laws on chen2022 Fig. 2.
# Run after a restructuring and compare with benchmarks/RESULTS.md ("Quick subset").
#   bash benchmarks/quick.sh > quick.txt
set -euo pipefail
cd "$(dirname "$0")/.."
export OPENBLAS_NUM_THREADS=1
echo "## closed form, 10^4, mean degree 10 and 15"
python benchmarks/bench_closed_form.py --sizes 10000
python benchmarks/bench_closed_form.py --sizes 10000 --min-degree 12
echo "## localizability check, 10^4, mean degree 10"
python benchmarks/bench_check.py --sizes 10000
echo "## CVXPY, 10^3"
python benchmarks/bench_convex.py --sizes 1000
echo "## gradient laws, chen2022 Fig. 2"
python benchmarks/bench_laws.py --sizes

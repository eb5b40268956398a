"""Cramér-Rao bound at scale: time, peak RSS and factor fill of ``crb`` per kind.

Usage::

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_crb.py --sizes 1000 10000 \
        [--kinds relative_position distance bearing angle ratio mixed] [--cache /tmp/crb_nets] [--old]

Each case runs in a child process (peak RSS is the child's ``ru_maxrss``).
Networks: ``random_network(N, sensors=KIND, seed=0)``, ``simulate(net, NOISE,
seed=1)``, pickled in ``--cache`` (generating the localizable networks at
10^4 takes minutes).  ``--old`` times the implementation of a file given by
``--old-file`` (e.g. ``git show HEAD~1:optloc/accuracy/crb.py``) instead.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import pickle
import resource
import subprocess
import sys
import time
from pathlib import Path

NOISE = {"relative_position": 0.05, "distance": 0.05, "bearing": 0.01, "angle": 0.01, "ratio": 0.005,
         "z_angle": 0.01, "ray_plane_angle": 0.01, "gravity": 0.01}
KINDS = ["relative_position", "distance", "bearing", "angle", "ratio", "mixed"]


def _measurements(kind: str, n: int, cache: Path):
    path = cache / f"{kind}_{n}.pkl"
    if path.exists():
        with path.open("rb") as fh:
            return pickle.load(fh)
    from optloc.generators import random_network
    from optloc.measurements import simulate

    meas = simulate(random_network(n, sensors=kind, seed=0), NOISE, seed=1)
    cache.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as fh:
        pickle.dump(meas, fh)
    return meas


def _one(kind: str, n: int, cache: Path, old_file: str | None) -> dict:
    meas = _measurements(kind, n, cache)
    if old_file:
        import optloc.accuracy  # noqa: F401  (parent package of the relative imports)

        spec = importlib.util.spec_from_file_location("optloc.accuracy._crb_reference", old_file)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod
        spec.loader.exec_module(mod)
        crb = mod.crb
    else:
        from optloc.accuracy.crb import crb
    t = time.perf_counter()
    bound = crb(meas)
    total = time.perf_counter() - t
    st = bound.stats
    return {"kind": kind, "n": n, "time": total, "fisher": st.get("fisher"),
            "factor_and_invert": st.get("factor_and_invert"), "symbolic": st.get("symbolic"),
            "factor": st.get("factor"), "invert": st.get("invert"), "nnz_L": st.get("nnz_L"),
            "flops_factor": st.get("flops_factor"), "supernodes": st.get("supernodes"),
            "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "rmse": bound.rmse}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--kinds", nargs="+", default=KINDS)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/crb_nets"))
    ap.add_argument("--old-file", default=None)
    ap.add_argument("--one", nargs=2, metavar=("KIND", "N"))
    args = ap.parse_args()
    if args.one:
        print(json.dumps(_one(args.one[0], int(args.one[1]), args.cache, args.old_file)))
        return
    print("| kind | N | total s | fisher s | symbolic s | factor s | invert s | nnz(L) | factor GF | peak RSS MB |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for n in args.sizes:
        for kind in args.kinds:
            cmd = [sys.executable, "-W", "ignore", __file__, "--one", kind, str(n), "--cache", str(args.cache)]
            if args.old_file:
                cmd += ["--old-file", args.old_file]
            r = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines()[-1])

            def f(key: str, scale: float = 1.0, fmt: str = "{:.2f}", r: dict = r) -> str:
                return fmt.format(r[key] / scale) if r.get(key) is not None else "-"

            print(f"| {kind} | {n} | {f('time')} | {f('fisher')} | {f('symbolic')} | {f('factor')} | "
                  f"{f('invert')} | {f('nnz_L', 1e6, '{:.1f}M')} | {f('flops_factor', 1e9, '{:.1f}')} | "
                  f"{f('rss_mb', 1, '{:.0f}')} |", flush=True)


if __name__ == "__main__":
    main()

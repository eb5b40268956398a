"""The text report of ``optloc solve``: a one-line summary, then a table in fixed point (helpers of :mod:`optloc.cli`).

Coordinates are printed to the precision the solve supports, one digit
beyond its uncertainty: the smallest standard deviation of the refinement,
else the iterative methods' error bound (relative to the anchors' extent),
else the RMSE against the true positions where they are known, and never
finer than ``1e-8`` of the coordinates' magnitude (double precision, with
room for the conditioning of ``M_ff``).  So a coordinate that is zero to
rounding prints ``0.0000`` instead of ``-6.89463e-13``; errors and standard
deviations share the coordinates' decimals.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

__all__ = ["decimals", "fixed", "summary_line", "table_lines"]

#: Coordinates are never printed finer than this, relative to their magnitude.
RELATIVE_FLOOR = 1e-8
#: At most this many decimals, whatever the magnitude.
MAX_DECIMALS = 12


def decimals(uncertainty: float, magnitude: float) -> int:
    """Decimals that show one digit beyond ``uncertainty`` (floored at :data:`RELATIVE_FLOOR` x ``magnitude``).

    Examples
    --------
    >>> decimals(0.0123, 100.0), decimals(2.0, 100.0), decimals(0.0, 100.0), decimals(float("nan"), 1.0)
    (3, 1, 7, 9)
    """
    magnitude = magnitude if math.isfinite(magnitude) and magnitude > 0 else 1.0
    u = uncertainty if math.isfinite(uncertainty) and uncertainty > 0 else 0.0
    u = max(u, RELATIVE_FLOOR * magnitude)
    return int(min(MAX_DECIMALS, max(0, math.ceil(-math.log10(u) - 1e-9) + 1)))


def fixed(value: float, places: int) -> str:
    """``value`` in fixed point with ``places`` decimals; a rounded zero has no sign; NaN is ``-``.

    Examples
    --------
    >>> fixed(-6.89463e-13, 4), fixed(12.34567, 2), fixed(float("nan"), 3), fixed(float("inf"), 3)
    ('0.0000', '12.35', '-', 'inf')
    """
    if math.isnan(value):
        return "-"
    if math.isinf(value):
        return "inf" if value > 0 else "-inf"
    rounded = round(float(value), places)
    return f"{rounded if rounded != 0 else 0.0:.{places}f}"  # round(-1e-13, 4) is -0.0


def _uncertainty(std: Mapping[str, float] | None, error_bound: float | None, extent: float,
                 rmse: float | None) -> float:
    """The length the last shown digit should resolve (0: unknown, the floor applies)."""
    if std:
        finite = [v for v in std.values() if math.isfinite(v) and v > 0]
        if finite:
            return min(finite)
    if error_bound is not None and math.isfinite(error_bound) and error_bound > 0:
        return error_bound * extent
    if rmse is not None and math.isfinite(rmse) and rmse > 0:
        return rmse
    return 0.0


def summary_line(source: str, *, located: int, free: int, rmse: float | None, known: int, method: str,
                 seconds: float, iterations: int, nodes: int, anchors: int, constraints: int) -> str:
    """The first line: how many free nodes were located, the RMSE where the truth is known, the time.

    Examples
    --------
    >>> summary_line("net.json", located=3, free=3, rmse=1.5e-15, known=3, method="closed_form", seconds=0.0012,
    ...              iterations=0, nodes=7, anchors=4, constraints=3)
    'net.json: located 3 of 3 free nodes, RMSE 1.5e-15, closed_form in 0.001 s; 7 nodes (4 anchors), 3 constraints'
    """
    err = ""
    if rmse is not None:
        err = f", RMSE {rmse:.2g}" + ("" if known == located else f" (over the {known} with known positions)")
    its = f" ({iterations} iterations)" if iterations else ""
    return (f"{source}: located {located} of {free} free nodes{err}, {method} in {seconds:.3f} s{its}; "
            f"{nodes} nodes ({anchors} anchors), {constraints} constraints")


def table_lines(labels: Sequence, positions: np.ndarray, *, errors: np.ndarray | None = None,
                std: Mapping[str, float] | None = None, error_bound: float | None = None,
                extent: float = 1.0, rmse: float | None = None) -> list[str]:
    """The header and one row per located node: ``node x y z [std] [error]`` in fixed point.

    Examples
    --------
    >>> for line in table_lines(["f1", "f2"], np.array([[10, 20, -6.9e-13], [2.5, 30.000001, 30]]),
    ...                         errors=np.array([1e-14, 2e-14]), rmse=1.6e-14):
    ...     print(line)
          node            x            y            z        error
            f1  10.00000000  20.00000000   0.00000000   0.00000000
            f2   2.50000000  30.00000100  30.00000000   0.00000000
    """
    positions = np.asarray(positions, float).reshape(-1, 3)
    magnitude = float(np.abs(positions).max()) if positions.size else 1.0
    places = decimals(_uncertainty(std, error_bound, extent, rmse), magnitude)
    cols = [[fixed(v, places) for v in positions[:, k]] for k in range(3)]
    names = ["x", "y", "z"]
    if std is not None:
        names.append("std")
        cols.append([fixed(std[str(lab)], places) if str(lab) in std else "-" for lab in labels])
    if errors is not None:
        names.append("error")
        cols.append([fixed(e, places) for e in errors])
    width = max([12] + [len(s) + 1 for col in cols for s in col])
    lines = [f"{'node':>10}" + "".join(f" {n:>{width}}" for n in names)]
    for row, lab in enumerate(labels):
        lines.append(f"{str(lab):>10}" + "".join(f" {col[row]:>{width}}" for col in cols))
    return lines

"""Results of the localizability checks: one record per test, one report per network."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["TestResult", "LocalizabilityReport", "VERDICT_NO", "VERDICT_YES"]

VERDICT_YES = "localizable by these constraints"
#: A network can be determined by its measurements while the linear
#: constraints built from them cannot locate it, hence the wording.
VERDICT_NO = "not localizable by these constraints"


@dataclass
class TestResult:
    """One named test.

    Attributes
    ----------
    name : str
    passed : bool or None
        None when the test does not apply (``note`` says why).
    figures : dict
        Ranks, nullities, counts... (JSON-serializable).
    reference : str
        Paper and theorem.
    note : str
        What the outcome means, or why the test was skipped.
    nodes : list
        Labels of the nodes at fault, if any.
    """

    name: str
    passed: bool | None
    figures: dict = field(default_factory=dict)
    reference: str = ""
    note: str = ""
    nodes: list = field(default_factory=list)

    def to_dict(self) -> dict:
        """JSON-ready dictionary."""
        return {"passed": self.passed, "figures": _jsonable(self.figures), "reference": self.reference,
                "note": self.note, "nodes": _jsonable(self.nodes)}

    def __str__(self) -> str:
        mark = {True: "yes", False: "no", None: "n/a"}[self.passed]
        figs = ", ".join(f"{k}={_fmt(v)}" for k, v in self.figures.items())
        s = f"{self.name}: {mark}" + (f" ({figs})" if figs else "")
        if self.note:
            s += f" -- {self.note}"
        if self.nodes:
            s += f" [nodes: {_names(self.nodes)}]"
        return s


@dataclass
class LocalizabilityReport:
    """Verdict of :func:`~optloc.localizability.check_localizability` and the tests behind it.

    The verdict always follows ``R_f`` (the ``"rank"`` test); the other tests
    explain it.

    Attributes
    ----------
    localizable : bool
        ``R_f`` has full column rank within tolerance.
    unlocalizable_nodes : list
        Labels of the free nodes that the null space of ``R_f`` moves.
    freedom : dict
        Label -> dimension of that node's freedom (1..3).
    rank, expected_rank, nullity : int
        Of ``R_f`` (``expected_rank = 3 n_f``).
    n_free : int
    tests : dict
        Name -> :class:`TestResult`.
    assumptions : dict
        Name -> :class:`TestResult` (assumption checks).
    tolerance : dict
        The relative tolerances used.
    complete : bool
        False when the null-space search was capped (more nodes may be unlocalizable).
    solution : object or None
        Partial solution (:class:`~optloc.solvers.result.Solution`) if requested.
    basis : str
        What the verdict rests on: ``"data"`` (the rank test at the data:
        exact measurements, or constraints given directly) or
        ``"random placements"`` (noisy data: the same records and
        construction at random placements,
        :func:`~optloc.localizability.placement_verdict`).
    exact_only_nodes : list
        Noisy data only: free nodes localizable at the true geometry (known
        positions) but not at random placements, i.e. only if the coplanar or
        colinear arrangements of the data were exact.  They are among
        ``unlocalizable_nodes``.
    undetermined_nodes : list or None
        Free nodes the measurements do not determine to first order (rank of
        the measurement Jacobian, frames as nuisance); None when not computed.
    notes : list of str
        What the reader must know about the verdict (noise, degenerate elements).
    """

    localizable: bool
    unlocalizable_nodes: list
    freedom: dict
    rank: int
    expected_rank: int
    nullity: int
    n_free: int
    tests: dict = field(default_factory=dict)
    assumptions: dict = field(default_factory=dict)
    tolerance: dict = field(default_factory=dict)
    complete: bool = True
    solution: object = None
    basis: str = "data"
    exact_only_nodes: list = field(default_factory=list)
    undetermined_nodes: list | None = None
    notes: list = field(default_factory=list)

    @property
    def verdict(self) -> str:
        """The verdict in words."""
        return VERDICT_YES if self.localizable else VERDICT_NO

    def to_dict(self) -> dict:
        """JSON-ready dictionary (the document ``optloc check --json`` prints)."""
        out = {
            "localizable": self.localizable,
            "verdict": self.verdict,
            "unlocalizable_nodes": _jsonable(self.unlocalizable_nodes),
            "freedom": {str(k): int(v) for k, v in self.freedom.items()},
            "rank": int(self.rank),
            "expected_rank": int(self.expected_rank),
            "nullity": int(self.nullity),
            "n_free": int(self.n_free),
            "complete": self.complete,
            "basis": self.basis,
            "exact_only_nodes": _jsonable(self.exact_only_nodes),
            "undetermined_nodes": None if self.undetermined_nodes is None else _jsonable(self.undetermined_nodes),
            "notes": list(self.notes),
            "tolerance": _jsonable(self.tolerance),
            "tests": {k: t.to_dict() for k, t in self.tests.items()},
            "assumptions": {k: t.to_dict() for k, t in self.assumptions.items()},
        }
        if self.solution is not None:
            sol = self.solution
            out["estimates"] = {str(sol.labels[i]): sol.positions[i].tolist() for i in sol.free.tolist()
                                if np.isfinite(sol.positions[i]).all()}
        return out

    def __str__(self) -> str:
        where = "" if self.basis == "data" else f" at {self.basis}"
        head = f"{self.verdict}: rank R_f = {self.rank} of {self.expected_rank} (nullity {self.nullity}{where})"
        lines = [head]
        if self.unlocalizable_nodes:
            by_dim: dict = {}
            for lab in self.unlocalizable_nodes:
                by_dim.setdefault(self.freedom.get(lab, 0), []).append(lab)
            for dim in sorted(by_dim, reverse=True):
                lines.append(f"  {len(by_dim[dim])} free node(s) with {dim} degree(s) of freedom: "
                             f"{_names(by_dim[dim])}")
            if not self.complete:
                lines.append("  (null-space search capped: more nodes may be unlocalizable)")
        if self.exact_only_nodes:
            lines.append(f"  localizable only if the data's degeneracies were exact: {_names(self.exact_only_nodes)}")
        if self.undetermined_nodes is not None:
            lines.append("measurements: " + ("every free node determined to first order" if not self.undetermined_nodes
                                             else f"{len(self.undetermined_nodes)} free node(s) not determined to "
                                                  f"first order: {_names(self.undetermined_nodes)}"))
        lines += [f"note: {n}" for n in self.notes]
        for group, items in (("tests", self.tests), ("assumptions", self.assumptions)):
            if items:
                lines.append(f"{group}:")
                lines += [f"  {t}" for t in items.values()]
        return "\n".join(lines)


def _names(labels, limit: int = 20) -> str:
    s = ", ".join(repr(x) for x in list(labels)[:limit])
    return s + (f" and {len(labels) - limit} more" if len(labels) > limit else "")


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    return x

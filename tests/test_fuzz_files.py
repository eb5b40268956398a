"""Fuzzing the problem reader through the command line (issue 14): every mutation of a bundled file is refused
cleanly or answered consistently; a mutation that keeps the meaning gives the same (transformed) answer.

The contract, for both ``solve --json`` and ``check --json``: exit 2 with nothing on stdout and exactly one
``optloc: error:`` line on stderr (warnings aside), or exit 0, 1 or 3 with one JSON document on stdout whose
coordinates are finite or null; never an exception.  ``OPTLOC_FUZZ_EXAMPLES`` sets the number of examples per
test (default 120 for CI; e.g. 3000 for a deeper manual run).
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from known_answers import PROBLEMS

from optloc.cli import main

EXAMPLES = int(os.environ.get("OPTLOC_FUZZ_EXAMPLES", "120"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
SMALL = ("fang2020_fig4.json", "chen2022_fig2.json", "fang2020_fig5.json", "wu_gravity_20.json")
BASES = {name: json.loads((PROBLEMS / name).read_text()) for name in SMALL}


def _with_records() -> dict:
    """A small mixed network with measurement records and sigmas (the record fields get fuzzed too)."""
    from optloc.generators import random_network
    from optloc.io import Problem, problem_to_dict
    from optloc.measurements import simulate

    net = random_network(12, n_anchors=4, degree=6, sensors="mixed", seed=2)
    noise = {"relative_position": 0.01, "distance": 0.01, "bearing": 0.01, "angle": 0.01, "ratio": 0.01}
    return problem_to_dict(Problem(net, simulate(net, noise, seed=3), noise=noise, seed=4))


BASES["records"] = _with_records()
LITERALS = [None, True, False, 0, -1, 1, 2.5, -1e-300, 1e308, 2**70, "", "1", "x", "true", [], [1], {}, {"a": 1},
            [[0, 0, 0]], [1, 2, 3]]


def run(doc_or_bytes, command: str, tmp: Path) -> tuple[int, str, str]:
    path = tmp / "fuzz.json"
    if isinstance(doc_or_bytes, bytes):
        path.write_bytes(doc_or_bytes)
    else:
        path.write_text(json.dumps(doc_or_bytes, allow_nan=True))
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([command, str(path), "--json"])  # an exception here fails the test: that is the point
    return rc, out.getvalue(), err.getvalue()


def assert_contract(rc: int, out: str, err: str) -> dict | None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if rc == 2:
        assert out == "", out[:200]
        errors = [ln for ln in lines if not ln.startswith("optloc: warning:")]
        assert len(errors) == 1 and errors[0].startswith("optloc: error: "), err[-500:]
        assert "Traceback" not in err
        return None
    assert rc in (0, 1, 3), (rc, err[-500:])
    doc = json.loads(out)
    for xyz in (doc.get("estimates") or {}).values():
        assert xyz is None or all(math.isfinite(v) for v in xyz), xyz
    return doc


# ------------------------------------------------------------------ mutations
def _mutate(draw, doc) -> None:
    """One mutation at a random place of ``doc`` (in place)."""
    # a random walk from the root, stopping at each level with probability 1/4: every section, every field
    # of a node or record and the leaves are all drawn often (a uniform choice of path would nearly always
    # land on a frame entry of some node)
    parent, key = None, None
    node = doc
    while isinstance(node, (dict, list)) and node and (parent is None or not draw(st.integers(0, 3)) == 0):
        keys = list(node) if isinstance(node, dict) else list(range(len(node)))
        parent, key = node, draw(st.sampled_from(keys))
        node = parent[key]
    if parent is None:
        return
    op = draw(st.sampled_from(["literal", "delete", "unknown", "duplicate", "nest", "negate", "scale", "swap_id"]))
    value = parent[key]
    is_num = isinstance(value, (int, float)) and not isinstance(value, bool)
    if op == "literal":
        parent[key] = copy.deepcopy(draw(st.sampled_from(LITERALS)))
    elif op == "delete":
        del parent[key]
    elif op == "unknown":
        if isinstance(value, dict):
            value["sigm"] = 0.1
        elif isinstance(parent, dict):
            parent["sigm"] = 0.1
        else:
            parent.append({"bogus": 1})
    elif op == "duplicate" and isinstance(parent, list):
        parent.append(copy.deepcopy(value))
    elif op == "nest":
        parent[key] = [value]
    elif op == "negate" and is_num:
        parent[key] = -value
    elif op == "scale" and is_num:
        parent[key] = value * draw(st.sampled_from([0.0, 1e-12, 1e12, 1e99, 1e101]))
    elif op == "swap_id":
        nodes = doc.get("nodes") if isinstance(doc, dict) else None
        if isinstance(nodes, list) and len(nodes) > 1 and all(isinstance(n, dict) and "id" in n for n in nodes):
            nodes[0]["id"] = draw(st.sampled_from([nodes[1]["id"], str(nodes[1]["id"]), 1.0, True, None]))


@st.composite
def mutated(draw):
    """A bundled document with one to three mutations (type changes, literals, deletions, unknown fields,
    duplicates, nesting, signs, ranges, colliding ids)."""
    doc = copy.deepcopy(BASES[draw(st.sampled_from(sorted(BASES)))])
    for _ in range(draw(st.integers(1, 3))):
        _mutate(draw, doc)
    return doc


@st.composite
def mutated_bytes(draw):
    name = draw(st.sampled_from(sorted(BASES)))
    text = json.dumps(BASES[name])
    op = draw(st.sampled_from(["truncate", "latin1", "utf16", "ff", "deep", "bom", "nul"]))
    if op == "truncate":
        return text[: draw(st.integers(0, len(text) - 1))].encode()
    if op == "latin1":
        return text.replace('"format"', '"d\u00e9format"', 1).encode("latin-1")
    if op == "utf16":
        return text.encode("utf-16")
    if op == "ff":
        cut = draw(st.integers(0, len(text)))
        return text[:cut].encode() + b"\xff" + text[cut:].encode()
    if op == "deep":
        depth = draw(st.sampled_from([50, 1000, 100_000]))
        return ('{"format": "optloc-problem", "version": 1, "nodes": ' + "[" * depth + "]" * depth + "}").encode()
    if op == "bom":
        return b"\xef\xbb\xbf" + text.encode()
    return text.replace(",", ",\x00", 1).encode()


@FUZZ
@given(doc=mutated())
def test_mutated_files_are_refused_cleanly_or_answered(doc, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fuzz")
    for command in ("solve", "check"):
        assert_contract(*run(doc, command, tmp))


@FUZZ
@given(raw=mutated_bytes())
def test_mutated_bytes_are_refused_cleanly_or_answered(raw, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fuzz")
    for command in ("solve", "check"):
        assert_contract(*run(raw, command, tmp))


# ------------------------------------------------------------------ mutations that keep the meaning
def _positions(doc: dict) -> dict:
    return {k: v for k, v in doc["estimates"].items() if v is not None}


def _solve(doc, tmp) -> dict:
    rc, out, err = run(doc, "solve", tmp)
    assert rc == 0, err
    return json.loads(out)


def _rename(doc: dict, f) -> dict:
    """The document with every node id ``v`` replaced by ``f(v)``."""
    ids = {json.dumps(n["id"]) for n in doc["nodes"]}

    def walk(x, key=None):
        if isinstance(x, dict):
            return {k: walk(v, k) for k, v in x.items()}
        if isinstance(x, list):
            return [walk(v, key) for v in x]
        if key in ("id", "at", "to", "between", "nodes", "ray", "plane", "edges", "tetrahedra", "owner") \
                and not isinstance(x, (bool, float)) and json.dumps(x) in ids:
            return f(x)
        return x

    return walk(doc)


@settings(max_examples=max(8, EXAMPLES // 10), deadline=None, derandomize=True)
@given(name=st.sampled_from(SMALL), seed=st.integers(0, 2**16), shift=st.lists(st.sampled_from([-64.0, 0.5, 8.0]),
                                                                                 min_size=3, max_size=3))
def test_meaning_preserving_mutations_give_the_same_answer(name, seed, shift, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("same")
    base = BASES[name]
    ref = _positions(_solve(base, tmp))
    rng = np.random.default_rng(seed)
    # reordering nodes, edges and constraints; pretty-printing is json.dumps(indent) in `run`'s place
    doc = copy.deepcopy(base)
    for key in ("nodes", "edges", "constraints", "tetrahedra"):
        if isinstance(doc.get(key), list):
            doc[key] = [doc[key][i] for i in rng.permutation(len(doc[key]))]
    got = _positions(_solve(doc, tmp))
    assert got.keys() == ref.keys()
    for k in ref:
        np.testing.assert_allclose(got[k], ref[k], atol=1e-8 * (1 + np.abs(ref[k]).max()))
    # translating every known position (a power-of-two shift: exact in floating point)
    moved = copy.deepcopy(base)
    for nd in moved["nodes"]:
        for f in ("position", "initial"):
            if nd.get(f) is not None:
                nd[f] = [x + s for x, s in zip(nd[f], shift)]
    got = _positions(_solve(moved, tmp))
    for k in ref:
        np.testing.assert_allclose(np.array(got[k]) - shift, ref[k], atol=1e-8 * (1 + np.abs(ref[k]).max()))
    # renaming every id (integers and strings alike)
    renamed = _rename(base, lambda v: f"n_{v}")
    got = _positions(_solve(renamed, tmp))
    for k in ref:
        np.testing.assert_allclose(got[f"n_{k}"], ref[k], atol=1e-8 * (1 + np.abs(ref[k]).max()))


@pytest.mark.parametrize("name", ["fang2020_fig4.json"])
@pytest.mark.parametrize("factor", [1e-8, 1e-3, 3.0, 1e5, 1e8])
def test_the_scale_of_a_user_constraint_changes_neither_verdict_nor_positions(name, factor, tmp_path):
    base = BASES[name]
    ref = _positions(_solve(base, tmp_path))
    for k in range(len(base["constraints"])):
        doc = copy.deepcopy(base)
        doc["constraints"][k]["weights"] = [w * factor for w in doc["constraints"][k]["weights"]]
        got = _solve(doc, tmp_path)
        assert got["status"] == "optimal"
        for node in ref:
            np.testing.assert_allclose(_positions(got)[node], ref[node], atol=1e-9 * (1 + np.abs(ref[node]).max()))


# ------------------------------------------------------------------ every field slot, every bad literal
def _slots() -> list[tuple[str, tuple]]:
    """(base, path) of every field of one element of every section, and of the first leaf of each vector."""
    out = []
    for name, doc in BASES.items():
        out += [(name, (k,)) for k in doc]
        for section in ("nodes", "edges", "tetrahedra", "constraints"):
            for k, item in enumerate(doc.get(section) or []):
                if k > 1:
                    break
                if isinstance(item, dict):
                    for f, v in item.items():
                        out.append((name, (section, k, f)))
                        if isinstance(v, list) and v:
                            out.append((name, (section, k, f, 0)))
                else:
                    out += [(name, (section, k)), (name, (section, k, 0))]
        seen = set()
        for k, rec in enumerate(doc.get("measurements") or []):
            if rec["kind"] in seen:
                continue
            seen.add(rec["kind"])
            for f, v in rec.items():
                out.append((name, ("measurements", k, f)))
                if isinstance(v, list):
                    out.append((name, ("measurements", k, f, 0)))
        for kind in doc.get("noise") or {}:
            out.append((name, ("noise", kind)))
    return out


SLOTS = _slots()
BAD = [None, True, 0, -1, 1.5, -1e-300, 1e101, 1e308, 2**70, "", "1", "x", [], [1], {}, [[0, 0, 0]], [None]]


@pytest.mark.parametrize("name, path", SLOTS, ids=[f"{n}:{'.'.join(map(str, p))}" for n, p in SLOTS])
def test_every_field_takes_every_bad_literal_cleanly(name, path, tmp_path):
    for value in BAD:
        doc = copy.deepcopy(BASES[name])
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        parent[path[-1]] = copy.deepcopy(value)
        for command in ("solve", "check"):
            try:
                assert_contract(*run(doc, command, tmp_path))
            except Exception as exc:
                raise AssertionError(f"{command} with {'.'.join(map(str, path))} = {value!r}") from exc

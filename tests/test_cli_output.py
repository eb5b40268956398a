"""What ``optloc`` shows: the summary and fixed-point table, ``--version``, every ``--help``, the progress bar."""

from __future__ import annotations

import argparse
import importlib.metadata
import io
import json
import re
import sys

import pytest
from cli_helpers import run
from known_answers import PROBLEMS

import optloc
from optloc import cli
from optloc._cli_format import decimals
from optloc.cli import main

FIG4 = PROBLEMS / "fang2020_fig4.json"
FIG2 = PROBLEMS / "chen2022_fig2.json"
COMMANDS = ("solve", "check", "generate", "simulate", "plot")


def _numbers(line: str) -> list[str]:
    return line.split()[1:]


# ------------------------------------------------------------------ the table
@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    """A refined solve: a noisy generated network of 20 free nodes."""
    d = tmp_path_factory.mktemp("noisy")
    assert main(["generate", "--nodes", "20", "--seed", "8", "-o", str(d / "n.json"), "-q"]) == 0
    assert main(["simulate", str(d / "n.json"), "--noise", "distance=0.02,bearing=0.002,angle=0.002,ratio=0.002,"
                 "relative_position=0.02", "--seed", "9", "-o", str(d / "d.json"), "-q"]) == 0
    return d / "d.json"


def test_refined_table_is_fixed_point_one_digit_beyond_the_smallest_std(capsys, noisy):
    code, doc, _ = run(capsys, "solve", noisy, "--json")
    doc = json.loads(doc)
    code, out, err = run(capsys, "solve", noisy)
    lines = out.splitlines()
    assert code == 0 and lines[1].split() == ["node", "x", "y", "z", "std", "error"]
    assert re.fullmatch(r".*: located 20 of 20 free nodes, RMSE [0-9.e+-]+, refine in [0-9.]+ s \(\d+ iterations\); "
                        r"24 nodes \(4 anchors\), \d+ constraints", lines[0]), lines[0]
    places = decimals(min(doc["std"].values()), 100.0)
    assert 2 <= places <= 5  # sigmas of 1e-2: a few decimals, not six significant digits
    for ln in lines[2:22]:
        assert all(re.fullmatch(rf"-?\d+\.\d{{{places}}}", v) for v in _numbers(ln)), (places, ln)
    assert len(lines) == 22 or lines[22].startswith("outliers: ")


def test_iterative_table_follows_the_error_bound(capsys):
    code, out, _ = run(capsys, "solve", FIG2, "--method", "admm", "--tol", "1e-4")
    loose = {len(v.split(".")[1]) for ln in out.splitlines()[2:] for v in _numbers(ln)}
    code2, out2, _ = run(capsys, "solve", FIG2, "--method", "admm", "--tol", "1e-10")
    tight = {len(v.split(".")[1]) for ln in out2.splitlines()[2:] for v in _numbers(ln)}
    assert code == code2 == 0 and len(loose) == len(tight) == 1 and tight.pop() >= loose.pop() + 4


def test_json_keeps_its_shape(capsys):
    code, out, _ = run(capsys, "solve", FIG4, "--json")
    doc = json.loads(out)
    assert code == 0 and set(doc) == {"estimates", "rmse", "unlocalizable_nodes", "method", "status", "iterations",
                                      "stop_reason", "n_constraints", "residual_norm", "solve_time"}
    code, out, _ = run(capsys, "solve", FIG4, "--json", "--method", "gradient", "--tol", "1e-4")
    z = json.loads(out)["estimates"]["f1"][2]  # full precision, not rounded as the table rounds it
    assert z != 0 and abs(z) < 1e-2


# ------------------------------------------------------------------ --version and --help
def test_version(capsys):
    code, out, err = run(capsys, "--version")
    assert code == 0 and err == "" and out == f"optloc {importlib.metadata.version('optloc')}\n"


def test_version_without_installed_metadata_is_the_package_s(capsys, monkeypatch):
    def missing(name):
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(importlib.metadata, "version", missing)
    assert run(capsys, "--version")[:2] == (0, f"optloc {optloc.__version__}\n")


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = cli._parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def test_every_command_is_listed_with_its_help(capsys):
    assert set(_subparsers()) == set(COMMANDS)
    code, out, _ = run(capsys, "--help")
    assert code == 0 and all(f"    {c} " in out for c in COMMANDS) and "examples:" in out


@pytest.mark.parametrize("command", COMMANDS)
def test_every_option_is_explained_and_every_command_has_an_example(capsys, command):
    sub = _subparsers()[command]
    bare = [a.option_strings or [a.dest] for a in sub._actions if not (a.help and a.help.strip())]
    assert bare == []
    code, out, err = run(capsys, command, "--help")
    assert code == 0 and err == ""
    examples = out[out.index("examples:"):].splitlines()[1:]
    assert examples and all(ln.startswith("  optloc ") for ln in examples)
    assert any(f"optloc {command} " in ln for ln in examples)
    assert "--quiet" in out


# ------------------------------------------------------------------ the progress bar
class Terminal(io.StringIO):
    """A standard error that says it is a terminal."""

    def isatty(self) -> bool:
        return True


@pytest.fixture
def tty(monkeypatch):
    """Run ``optloc`` with a standard error that is a terminal: ``(code, stdout, what the terminal shows)``.

    (Standard error is replaced inside the test: pytest's capture sets it again between a fixture and the test.)
    """
    pytest.importorskip("tqdm")

    def run_tty(capsys, *argv):
        stream = Terminal()
        with monkeypatch.context() as m:
            m.setattr(sys, "stderr", stream)
            code = main([str(a) for a in argv])
        out, err = capsys.readouterr()
        assert err == ""  # everything went to the terminal
        return code, out, stream.getvalue()

    return run_tty


def test_iterations_show_a_bar_on_a_terminal_and_json_stays_clean(capsys, tty):
    code, out, shown = tty(capsys, "solve", FIG4, "--method", "gradient", "--json")
    assert code == 0 and json.loads(out)["status"] == "optimal"  # stdout: the document alone
    assert "optloc solve: gradient" in shown and "%|" in shown and "error bound" in shown


def test_the_refinement_shows_its_stages(capsys, tty, noisy):
    code, out, shown = tty(capsys, "solve", noisy)
    assert code == 0 and out.startswith("random network")
    for stage in ("read", "build", "linear start", "refine"):
        assert f"optloc solve: {stage}" in shown, shown


def test_check_and_generate_show_their_stages(capsys, tty, tmp_path):
    code, out, shown = tty(capsys, "check", FIG4)
    assert code == 0 and out.startswith("localizable") and "optloc check: verdict" in shown
    code, out, shown = tty(capsys, "generate", "--nodes", "10", "-o", tmp_path / "g.json")
    assert code == 0 and out.startswith("wrote ") and "optloc generate: network" in shown


def test_no_bar_with_quiet(capsys, tty):
    assert tty(capsys, "solve", FIG4, "--method", "gradient", "--quiet")[::2] == (0, "")


def test_no_bar_when_stderr_is_not_a_terminal(capsys):
    code, out, err = run(capsys, "solve", FIG4, "--method", "gradient")
    assert code == 0 and err == ""


def test_no_bar_and_no_error_without_tqdm(capsys, tty, monkeypatch):
    monkeypatch.setitem(sys.modules, "tqdm", None)  # import tqdm raises ImportError
    code, out, shown = tty(capsys, "solve", FIG4, "--method", "gradient")
    assert code == 0 and out.startswith("fang2020 Fig. 4: located 3 of 3") and shown == ""


def test_an_error_under_the_bar_is_still_one_line(capsys, tty, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    code, out, shown = tty(capsys, "solve", bad)
    lines = [ln for ln in re.split(r"[\r\n]", shown) if "optloc: " in ln]
    assert code == 2 and out == "" and lines == [f"optloc: error: {bad}: not valid JSON (line 1, column 2: "
                                                 f"Expecting property name enclosed in double quotes)"]


def test_every_iterative_method_of_the_command_line_calls_the_bar_back():
    """``run_method`` hands the bar's callback to every ``iterative`` method: each must take it."""
    from optloc._cli_methods import CLI_METHODS
    from optloc.io import load_problem
    from optloc.methods import METHODS
    from optloc.pipeline import build_system

    anchored = build_system(load_problem(FIG4)).anchored
    for name in CLI_METHODS:
        if not METHODS[name].iterative:
            continue
        calls = []
        extra = {"intervals": [0.2, 0.1]} if "intervals" in METHODS[name].required else {}
        METHODS[name].run(anchored, tolerance=1e-4, callback=lambda it, x, m, seen=calls: seen.append(m), **extra)
        assert calls, name

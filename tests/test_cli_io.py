"""``-`` as standard input for every command: the same answers and the same one-line errors as a file."""

from __future__ import annotations

import io
import json
import sys

import pytest
from cli_helpers import assert_bad_input, run
from known_answers import PROBLEMS

FIG4 = PROBLEMS / "fang2020_fig4.json"


def feed(monkeypatch, data: bytes) -> None:
    """Standard input holding ``data`` (as a shell pipe gives it: bytes under a text layer)."""
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(data), encoding="utf-8"))


@pytest.mark.parametrize("command", ["solve", "check"])
def test_stdin_gives_what_the_file_gives(capsys, monkeypatch, command):
    code, from_file, _ = run(capsys, command, FIG4, "--json")
    feed(monkeypatch, FIG4.read_bytes())
    code_stdin, from_stdin, err = run(capsys, command, "-", "--json")
    assert code == code_stdin == 0 and err == ""
    a, b = json.loads(from_file), json.loads(from_stdin)
    keys = ["estimates", "rmse", "unlocalizable_nodes", "status"] if command == "solve" else \
        ["localizable", "unlocalizable_nodes", "rank", "expected_rank"]  # not the timings
    assert [a[k] for k in keys] == [b[k] for k in keys]


def test_a_nameless_problem_on_stdin_is_called_stdin(capsys, monkeypatch):
    doc = json.loads(FIG4.read_text())
    del doc["name"]
    feed(monkeypatch, json.dumps(doc).encode())
    code, out, _ = run(capsys, "solve", "-")
    assert code == 0 and out.startswith("<stdin>: located 3 of 3 free nodes")


BAD_BYTES = {
    "not UTF-8": b'{"format": "optloc-problem", "name": "\xff"}',
    "not JSON": b"{not json",
    "too deep": b"[" * 200_000,
    "bad field": json.dumps({"format": "optloc-problem", "version": 2, "nodes": []}).encode(),
    "bad node": json.dumps({"format": "optloc-problem", "version": 1,
                            "nodes": [{"id": 1, "position": [0, 0, "3.5"], "anchor": True}]}).encode(),
}


@pytest.mark.parametrize("case", sorted(BAD_BYTES))
@pytest.mark.parametrize("command", ["solve", "check", "simulate", "plot"])
def test_bad_stdin_is_the_file_s_one_line_error(capsys, monkeypatch, tmp_path, command, case):
    if command == "plot":
        pytest.importorskip("matplotlib")
    path = tmp_path / "bad.json"
    path.write_bytes(BAD_BYTES[case])
    extra = ["-o", str(tmp_path / "out.png" if command == "plot" else tmp_path / "out.json")]
    extra = extra if command in ("simulate", "plot") else []
    code, out, err_file = run(capsys, command, path, *extra)
    assert_bad_input(code, out, err_file)
    feed(monkeypatch, BAD_BYTES[case])
    code, out, err_stdin = run(capsys, command, "-", *extra)
    assert_bad_input(code, out, err_stdin, "<stdin>")
    assert err_stdin == err_file.replace(str(path), "<stdin>").replace(path.name, "<stdin>")
    assert not list(tmp_path.glob("out.*"))


@pytest.mark.parametrize("data", [b"", b"  \n"])
def test_empty_stdin_says_the_command_before_the_pipe_failed(capsys, monkeypatch, data):
    feed(monkeypatch, data)
    assert_bad_input(*run(capsys, "solve", "-"), "<stdin>: empty input (did the command before the pipe fail?)")


def test_stdin_under_mpi_and_stdin_twice_are_refused(capsys, monkeypatch, tmp_path):
    feed(monkeypatch, FIG4.read_bytes())
    assert_bad_input(*run(capsys, "solve", "-", "--method", "admm", "--engine", "mpi"),
                     "standard input (-) reaches rank 0 only under mpiexec")
    assert_bad_input(*run(capsys, "solve", "-", "--truth", "-"), "--truth: standard input already carries")


def test_an_unreadable_stdin_is_one_line(capsys, monkeypatch):
    class Closed(io.StringIO):
        def read(self, *args):
            raise OSError(9, "Bad file descriptor")

    monkeypatch.setattr(sys, "stdin", Closed())
    assert_bad_input(*run(capsys, "check", "-"), "<stdin>: cannot read standard input (Bad file descriptor)")

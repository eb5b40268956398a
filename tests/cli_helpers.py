"""Helpers shared by the command-line tests: run ``optloc`` in-process, and the clean-error contract."""

from __future__ import annotations

from optloc.cli import main


def run(capsys, *argv) -> tuple[int, str, str]:
    """``optloc ARGV...`` in-process: (exit status, stdout, stderr)."""
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_bad_input(code: int, out: str, err: str, *fragments: str) -> None:
    """Exit 2, nothing on stdout, exactly one ``optloc: error:`` line on stderr and no traceback."""
    lines = err.strip().splitlines()
    assert code == 2 and out == "", (code, out, err)
    assert len(lines) == 1 and lines[0].startswith("optloc: error: ") and "Traceback" not in err, err
    for f in fragments:
        assert f in lines[0], lines[0]

"""Files and the standard streams for the ``optloc`` commands (helpers of :mod:`optloc.cli`).

Every command reads ``-`` as standard input and writes ``-o -`` to standard
output, so they pipe::

    optloc generate --nodes 50 --seed 1 -o - | optloc simulate - --noise distance=0.01 -o - | optloc solve -

Standard input is read whole and parsed with the problem reader's own
messages (``<stdin>: not valid JSON (line 1, column 2: ...)``), so a bad
pipe gives the same one-line error (exit 2) as a bad file.  Outputs are
checked before the work starts (a missing directory is an error at once, not
after a long solve) and written after it, so a failed command leaves no
half-written file.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .exceptions import InputError, ProblemFileError

if TYPE_CHECKING:  # the library is imported when a command runs, not for ``--help``
    from .io import Problem

__all__ = ["STDIO", "STDIN_NAME", "source_name", "read_bytes", "read_json", "read_problem",
           "check_writable", "write_text", "write_bytes", "write_json"]

#: The file name of the standard streams (``-`` in, ``-o -`` out).
STDIO = "-"
#: How messages name standard input.
STDIN_NAME = "<stdin>"


def source_name(path: str) -> str:
    """How messages and tables name the file ``path`` (its name; ``<stdin>`` for ``-``).

    Examples
    --------
    >>> source_name("-"), source_name("runs/net.json")
    ('<stdin>', 'net.json')
    """
    return STDIN_NAME if path == STDIO else Path(path).name


def read_bytes(path: str) -> bytes:
    """The bytes of ``path`` (``-``: all of standard input); an unreadable one is a :class:`ProblemFileError`.

    Examples
    --------
    >>> read_bytes("no/such/file.json")
    Traceback (most recent call last):
    ...
    optloc.exceptions.ProblemFileError: no/such/file.json: cannot read file (No such file or directory)
    """
    if path != STDIO:
        try:
            return Path(path).read_bytes()
        except OSError as exc:
            raise ProblemFileError(f"{path}: cannot read file ({exc.strerror or exc})") from None
    stream = sys.stdin
    if stream is None:  # e.g. started with stdin closed
        raise ProblemFileError(f"{STDIN_NAME}: no standard input to read")
    try:
        raw = stream.buffer.read() if hasattr(stream, "buffer") else stream.read().encode("utf-8")
    except OSError as exc:
        raise ProblemFileError(f"{STDIN_NAME}: cannot read standard input ({exc.strerror or exc})") from None
    if not raw.strip():  # what a pipe gives when the command before it failed
        raise ProblemFileError(f"{STDIN_NAME}: empty input (did the command before the pipe fail?)")
    return raw


def read_json(path: str) -> Any:
    """The parsed JSON document of ``path`` (``-``: standard input)."""
    from .io import parse_json

    where = STDIN_NAME if path == STDIO else str(Path(path))
    return parse_json(read_bytes(path), where)


def read_problem(path: str) -> Problem:
    """The problem in ``path`` (``-``: standard input), read by :mod:`optloc.io`'s strict reader.

    Examples
    --------
    >>> from pathlib import Path
    >>> read_problem(str(Path(__file__).parents[1] / "problems" / "fang2020_fig4.json")).network.n
    7
    """
    from .io import load_problem, problem_from_dict

    if path != STDIO:
        return load_problem(path)
    return problem_from_dict(read_json(path), source=STDIN_NAME)


def check_writable(path: str | None, option: str) -> None:
    """Refuse an output ``path`` that cannot be written, before any work (``-`` is standard output).

    Examples
    --------
    >>> check_writable("no/such/dir/out.json", "-o")
    Traceback (most recent call last):
    ...
    optloc.exceptions.InputError: -o: cannot write no/such/dir/out.json (no directory no/such/dir)
    """
    if path is None or path == STDIO:
        return
    target = Path(path)
    parent = target.parent if str(target.parent) else Path(".")
    if target.is_dir():
        raise InputError(f"{option}: cannot write {path} (a directory)")
    if not parent.is_dir():
        raise InputError(f"{option}: cannot write {path} (no directory {parent})")
    if not os.access(parent, os.W_OK) or (target.exists() and not os.access(target, os.W_OK)):
        raise InputError(f"{option}: cannot write {path} (permission denied)")


def write_bytes(path: str, data: bytes, option: str) -> None:
    """Write ``data`` to ``path`` (``-``: standard output); a failure is an :class:`InputError` naming ``option``."""
    if path == STDIO:
        sys.stdout.flush()
        sys.stdout.buffer.write(data)
        sys.stdout.buffer.flush()
        return
    try:
        Path(path).write_bytes(data)
    except OSError as exc:
        raise InputError(f"{option}: cannot write {path} ({exc.strerror or exc})") from None


def write_text(path: str, text: str, option: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` (``-``: standard output)."""
    if path == STDIO:
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    write_bytes(path, text.encode("utf-8"), option)


def write_json(path: str, document: Any, option: str) -> None:
    """Write ``document`` as indented JSON (the layout of :func:`optloc.io.save_problem`).

    Examples
    --------
    >>> import tempfile, os
    >>> out = os.path.join(tempfile.mkdtemp(), "doc.json")
    >>> write_json(out, {"a": 1}, "-o")
    >>> open(out).read()
    '{\\n "a": 1\\n}\\n'
    """
    write_text(path, json.dumps(document, indent=1) + "\n", option)

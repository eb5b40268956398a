"""The help screens of the ``optloc`` commands (helpers of :mod:`optloc.cli`)."""

from __future__ import annotations

import argparse

__all__ = ["HelpFormatter"]


class HelpFormatter(argparse.HelpFormatter):
    """argparse's formatter, except that an epilog of examples keeps its lines.

    Descriptions are wrapped to the terminal as usual; a text that starts
    with ``examples:`` is printed line for line (a command line must not be
    broken in the middle).

    Examples
    --------
    >>> p = argparse.ArgumentParser(prog="x", epilog="examples:\\n  x --long-option 1\\n",
    ...                             formatter_class=HelpFormatter)
    >>> p.format_help().rstrip().splitlines()[-2:]
    ['examples:', '  x --long-option 1']
    """

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        if text.startswith("examples:"):
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)

"""A progress bar on standard error for the long runs of ``optloc solve``, ``check`` and ``generate``.

The bar is tqdm's, shown only when standard error is a terminal and
``--quiet`` is not given; without tqdm (``pip install tqdm``) there is no
bar and nothing else changes.  Standard output is never touched, so
``--json`` stays one clean document.

The bar names the stage the command is in (``optloc solve: build``) with
the time elapsed, kept ticking by a thread while a library call runs.  In the
iterations of an iterative method it fills from the first error bound to
the tolerance on a logarithmic scale (the bound of a linearly convergent
method falls by a constant factor per step, so the bar moves at an even
pace), through the methods' ``callback(iteration, estimate, measure)`` hook
(:class:`~optloc.distributed.base.IterativeMethod`).  The partitioned engine
and the refinement have no such hook: their bar shows the stage and the time.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Callable
from typing import Any, TextIO

__all__ = ["Progress", "bar_enabled", "print_above"]

_STAGE_FORMAT = "{desc} [{elapsed}]"
_ITERATION_FORMAT = "{desc} {percentage:3.0f}%|{bar}| [{elapsed}{postfix}]"  # tqdm puts ", " before a postfix
#: Seconds between redraws (the iterations call back far more often: most calls return at once).
_INTERVAL = 0.2

_active: list[Progress] = []  # the bar on screen, for warnings printed above it


def _tqdm() -> Any:
    try:
        from tqdm import tqdm
    except ImportError:  # optional: no bar
        return None
    return tqdm


def bar_enabled(quiet: bool, stream: TextIO | None = None) -> bool:
    """Show a bar? Not with ``--quiet``, not when ``stream`` (default stderr) is no terminal, not without tqdm.

    Examples
    --------
    >>> import io
    >>> bar_enabled(False, io.StringIO())  # a pipe or a file: no bar
    False
    """
    stream = sys.stderr if stream is None else stream
    try:
        tty = bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        tty = False
    return not quiet and tty and _tqdm() is not None


def print_above(text: str, stream: TextIO | None = None) -> None:
    """Print ``text`` on ``stream`` (default stderr) above the bar, if one is shown, without breaking it."""
    stream = sys.stderr if stream is None else stream
    if _active and _active[-1].bar is not None:
        _active[-1].write(text)
    else:
        print(text, file=stream)


class Progress:
    """The bar of one command (``enabled`` false: every method does nothing).

    Use it as a context manager; :meth:`stage` names what runs now and
    :meth:`iterations` gives the callback of an iterative method.

    Examples
    --------
    >>> with Progress("solve", enabled=False) as progress:
    ...     progress.stage("build")
    ...     progress.iterations(1e-8) is None
    True
    """

    def __init__(self, command: str, *, enabled: bool, stream: TextIO | None = None) -> None:
        self.command = command
        self.bar = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._ticker: threading.Thread | None = None
        if enabled:
            tqdm = _tqdm()
            if tqdm is not None:
                self.bar = tqdm(total=100, desc=f"optloc {command}", file=sys.stderr if stream is None else stream,
                                leave=False, bar_format=_STAGE_FORMAT, mininterval=_INTERVAL, dynamic_ncols=True)

    def __enter__(self) -> Progress:
        if self.bar is not None:
            _active.append(self)
            self._ticker = threading.Thread(target=self._tick, name="optloc-progress", daemon=True)
            self._ticker.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _tick(self) -> None:
        """Redraw now and then, so that the clock moves while a long library call runs."""
        while not self._stop.wait(0.5):
            with self._lock:
                if self.bar is not None:
                    self.bar.refresh()

    def stage(self, name: str) -> None:
        """Show that the command is now at ``name`` (build, verdict, refine...)."""
        with self._lock:
            if self.bar is None:
                return
            self.bar.bar_format = _STAGE_FORMAT
            self.bar.n = 0
            self.bar.set_description_str(f"optloc {self.command}: {name}", refresh=False)
            self.bar.set_postfix_str("", refresh=False)
            self.bar.refresh()

    def iterations(self, tolerance: float) -> Callable[[int, Any, float], None] | None:
        """The ``callback(iteration, estimate, measure)`` of an iterative method (None without a bar)."""
        if self.bar is None:
            return None
        state = {"first": None, "shown": 0, "last": 0.0}

        def callback(iteration: int, estimate: Any, measure: float) -> None:
            now = time.monotonic()
            if state["first"] is None:
                state["first"] = measure
            if now - state["last"] < _INTERVAL:
                return
            state["last"] = now
            done = max(state["shown"], _fraction(state["first"], measure, tolerance))
            state["shown"] = done
            with self._lock:
                if self.bar is None:
                    return
                self.bar.bar_format = _ITERATION_FORMAT
                self.bar.n = done
                self.bar.set_postfix_str(f"iteration {iteration}, error bound {measure:.1e} -> {tolerance:g}",
                                         refresh=False)
                self.bar.refresh()

        return callback

    def write(self, text: str) -> None:
        """Print a line above the bar (tqdm clears the bar, prints, and draws it again)."""
        with self._lock:
            if self.bar is None:
                print(text, file=sys.stderr)
            else:
                self.bar.write(text, file=self.bar.fp)

    def close(self) -> None:
        """Remove the bar (before the command prints its answer)."""
        self._stop.set()
        if self._ticker is not None and self._ticker is not threading.current_thread():
            self._ticker.join()
        with self._lock:
            if self.bar is not None:
                self.bar.close()
                self.bar = None
        if self in _active:
            _active.remove(self)


def _fraction(first: float | None, measure: float, tolerance: float) -> int:
    """Percent of the way from the first bound to the tolerance, on a log scale (0 when undefined).

    Examples
    --------
    >>> _fraction(1.0, 1e-4, 1e-8), _fraction(1.0, 2.0, 1e-8), _fraction(1.0, 1e-9, 1e-8)
    (50, 0, 100)
    """
    if not (first and measure > 0 and tolerance > 0 and math.isfinite(first) and math.isfinite(measure)):
        return 0
    if first <= tolerance or measure <= tolerance:
        return 100
    return int(100 * min(1.0, max(0.0, math.log(first / measure) / math.log(first / tolerance))))

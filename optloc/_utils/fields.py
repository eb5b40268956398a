"""Strict readers of JSON fields: one accepted type per field, a checked range, the field path in every message.

JSON has one number type, but Python's ``json`` gives ``bool`` (a subclass
of ``int``) for ``true``; ``float("1.5")`` accepts strings.  These readers
accept a number (``int``, ``float`` or a numpy scalar; never a boolean or a
string) where a number is expected and an integer or a string (never a
boolean or a float) for a node id, so ``true`` never silently means 1 or
node 1.  Nested lists (or numpy arrays, from Python callers) must have the
exact shape.  Numbers are bounded by
:data:`MAX_MAGNITUDE`: squares and products of two of them stay finite, which
the geometry checks (collocation, spreads) rely on.

Each reader raises the error class it is given (default
:class:`~optloc.exceptions.InputError`) with ``"<where>: expected ..., got ..."``.
"""

from __future__ import annotations

import math
import numbers as _numbers
from collections.abc import Mapping

import numpy as np

from ..exceptions import InputError

__all__ = ["MAX_MAGNITUDE", "is_number", "number", "numbers", "node_id", "known_fields", "flag", "text", "json_list"]

#: Largest accepted magnitude of a number in a file (squares of differences of two stay finite).
MAX_MAGNITUDE = 1e100


def is_number(value) -> bool:
    """True for a number (JSON: an ``int`` or ``float``; numpy scalars too), not a boolean."""
    return isinstance(value, _numbers.Real) and not isinstance(value, (bool, np.bool_))


def _show(value, limit: int = 60) -> str:
    text_ = repr(value)
    return text_ if len(text_) <= limit else text_[: limit - 3] + "..."


def number(value, where: str, *, low: float | None = None, high: float | None = None,
           error: type[InputError] = InputError) -> float:
    """A finite JSON number in ``[low, high]`` (and within :data:`MAX_MAGNITUDE`).

    Examples
    --------
    >>> number(0.5, "sigma", low=0.0)
    0.5
    >>> number(True, "sigma")
    Traceback (most recent call last):
    ...
    optloc.exceptions.InputError: sigma: expected a number, got True
    """
    if not is_number(value):
        raise error(f"{where}: expected a number, got {_show(value)}")
    x = float(value) if not isinstance(value, int) or abs(value) <= MAX_MAGNITUDE else math.inf  # huge ints
    if not math.isfinite(x):
        raise error(f"{where}: NaN or infinite value")
    if abs(x) > MAX_MAGNITUDE:
        raise error(f"{where}: expected a number of magnitude at most {MAX_MAGNITUDE:g}, got {_show(value)}")
    if (low is not None and x < low) or (high is not None and x > high):
        lo = "" if low is None else f">= {low:g}"
        hi = "" if high is None else f"<= {high:g}"
        raise error(f"{where}: expected a number {' and '.join(s for s in (lo, hi) if s)}, got {_show(value)}")
    return x


def _walk(value, shape: tuple, where: str, error: type[InputError], path: str = "") -> list:
    """Flatten nested lists of the given shape (``-1`` = any length), checking every leaf."""
    if not shape:
        number(value, f"{where}{path}", error=error)
        return [float(value)]
    if isinstance(value, (np.ndarray, tuple)):  # from Python callers; JSON gives lists
        value = value.tolist() if isinstance(value, np.ndarray) else list(value)
    if not isinstance(value, list) or (shape[0] != -1 and len(value) != shape[0]):
        want = "a list" if shape[0] == -1 else f"a list of {shape[0]}"
        raise error(f"{where}{path}: expected {want}{' numbers' if len(shape) == 1 else ' lists'}, "
                    f"got {_show(value)}")
    out: list = []
    for k, v in enumerate(value):
        out += _walk(v, shape[1:], where, error, f"{path}[{k}]")
    return out


def numbers(value, where: str, shape: tuple, *, error: type[InputError] = InputError) -> np.ndarray:
    """Nested JSON lists of numbers of exactly ``shape`` (``-1`` = any length) as a float array.

    Examples
    --------
    >>> numbers([1, 2.5, 3], "position", (3,)).tolist()
    [1.0, 2.5, 3.0]
    >>> numbers([1, "2", 3], "nodes[0].position", (3,))
    Traceback (most recent call last):
    ...
    optloc.exceptions.InputError: nodes[0].position[1]: expected a number, got '2'
    """
    if isinstance(value, np.ndarray):
        value = value.tolist()
    flat = _walk(value, tuple(shape), where, error)
    dims = []
    v = value
    for s in shape:
        dims.append(len(v) if s == -1 else s)
        v = v[0] if isinstance(v, list) and v else v
    if len(flat) != math.prod(dims):  # lists of one level with different lengths
        raise error(f"{where}: expected lists of equal lengths (shape {tuple(dims)}), got {_show(value)}")
    return np.array(flat, dtype=float).reshape(dims)


def node_id(value, where: str, index: Mapping, *, error: type[InputError] = InputError) -> int:
    """The node index of an id (an ``int`` or ``str`` present in ``index``; never a bool or float).

    Examples
    --------
    >>> node_id("a", "edges[0]", {"a": 0})
    0
    >>> node_id(1.0, "edges[0]", {1: 0})
    Traceback (most recent call last):
    ...
    optloc.exceptions.InputError: edges[0]: expected a node id (an integer or a string), got 1.0
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (_numbers.Integral, str)):
        raise error(f"{where}: expected a node id (an integer or a string), got {_show(value)}")
    try:
        return index[value]
    except KeyError:
        raise error(f"{where}: unknown node id {_show(value)}") from None


def known_fields(obj, allowed, where: str, *, required=(), error: type[InputError] = InputError) -> Mapping:
    """``obj`` as a JSON object whose keys are all in ``allowed`` and include ``required``."""
    if not isinstance(obj, Mapping):
        raise error(f"{where}: expected an object, got {_show(obj)}")
    extra = [k for k in obj if k not in allowed]
    if extra:
        raise error(f"{where}: unknown field {extra[0]!r}; expected fields among {sorted(allowed)}")
    for k in required:
        if k not in obj:
            raise error(f"{where}: missing field {k!r}")
    return obj


def flag(obj: Mapping, key: str, where: str, *, error: type[InputError] = InputError) -> bool:
    """``obj[key]`` (default false), which must be a JSON boolean."""
    value = obj.get(key, False)
    if not isinstance(value, bool):
        raise error(f"{where}.{key}: expected true or false, got {_show(value)}")
    return value


def text(obj: Mapping, key: str, where: str, *, error: type[InputError] = InputError) -> str:
    """``obj[key]`` (default empty), which must be a JSON string."""
    value = obj.get(key, "")
    if not isinstance(value, str):
        raise error(f"{where}.{key}: expected a string, got {_show(value)}")
    return value


def json_list(obj: Mapping, key: str, where: str, expected: str, *, error: type[InputError] = InputError) -> list:
    """``obj[key]`` (absent or null: empty), which must be a JSON list; ``expected`` describes its items."""
    value = obj.get(key)
    if value is None:
        return []
    if not isinstance(value, list):
        raise error(f"{where}.{key}: expected a list of {expected}, got {_show(value)}")
    return value

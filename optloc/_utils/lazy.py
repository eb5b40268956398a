"""Lazy attributes of a package (after SPEC 1, "lazy loading of submodules and functions").

A package lists ``name -> module`` and gets a module ``__getattr__`` that
imports the module on first access, so ``import optloc`` and ``optloc
--help`` pay only for what they use.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from importlib import import_module

__all__ = ["attach"]


def attach(package: str, names: Mapping[str, str]) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package`` serving ``names`` (``name -> absolute module``).

    Examples
    --------
    >>> getattr_, dir_ = attach("demo", {"sqrt": "math"})
    >>> getattr_("sqrt")(4.0), "sqrt" in dir_()
    (2.0, True)
    """
    import sys

    def __getattr__(name: str) -> object:
        if name not in names:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(import_module(names[name]), name)
        module = sys.modules.get(package)
        if module is not None:
            setattr(module, name, value)  # later look-ups skip __getattr__
        return value

    def __dir__() -> list[str]:
        module = sys.modules.get(package)
        return sorted(set(names) | set(vars(module) if module is not None else ()))

    return __getattr__, __dir__

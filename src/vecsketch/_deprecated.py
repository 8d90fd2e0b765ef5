"""The one way vecsketch keeps a moved module path working: read-through names that warn.

A module whose names moved elsewhere defines ``__getattr__, __dir__ = moved_names(__name__,
{...})``: reading ``old.name`` (also ``from old import name``) returns the object of its new
home and warns with a :class:`DeprecationWarning` naming that home. Importing the old module
itself stays silent, so that walking the package (docs, tests, ``pkgutil``) warns nobody.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping
from types import ModuleType
from typing import Any

__all__ = ["moved_names"]


def moved_names(
    old: str, moved: Mapping[str, tuple[ModuleType, str]]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for the deprecated module ``old``.

    Args:
        old: the old module's dotted name (its ``__name__``).
        moved: old name -> (new home module, name there).
    """

    def __getattr__(name: str) -> Any:
        if name in moved:
            home, new = moved[name]
            warnings.warn(
                f"{old}.{name} is deprecated; use {home.__name__}.{new}",
                DeprecationWarning,
                stacklevel=2,
            )
            return getattr(home, new)
        raise AttributeError(f"module {old!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(moved)

    return __getattr__, __dir__

"""Moved: the motion of a clip lives in :mod:`vecsketch.motion` (every stage uses it, not only
the metrics). This module keeps the old import path working: every name of
``vecsketch.motion.__all__`` (and ``pixel_centres``, which it used to re-export) reads through
to the one implementation. Import from ``vecsketch.motion``, or from ``vecsketch.metrics``,
which re-exports the names."""

from __future__ import annotations

from vecsketch import motion as _home
from vecsketch.imaging import pixel_centres

# Forwarded by __getattr__ rather than listed again: the names stay those of their home.
__all__ = [*_home.__all__, "pixel_centres"]


def __getattr__(name: str):
    if name in _home.__all__:
        return getattr(_home, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_home.__all__])

"""Deprecated path: the sketch losses that read the atlas live in :mod:`vecsketch.losses.consistency`.

``vecsketch.losses.atlas`` sat beside :mod:`vecsketch.atlas.losses` (the atlas's own training
objectives) with the opposite meaning. Reading a name here still works, with a
:class:`DeprecationWarning` that names its home; ``vecsketch.losses`` exports the same objects
without a warning.
"""

from __future__ import annotations

import warnings

from vecsketch.losses import base, consistency

#: old name -> the module that holds it now
_MOVED = {
    "ConsistencyLoss": consistency,
    "WarmupLoss": consistency,
    "map_points": consistency,
    "Mapping": consistency,
    "_check_mapping": consistency,
    "_check_points": base,
    "_check_reduction": base,
}

__all__ = sorted(n for n in _MOVED if not n.startswith("_") and n != "Mapping")


def __getattr__(name: str):
    if name in _MOVED:
        home = _MOVED[name]
        warnings.warn(
            f"vecsketch.losses.atlas.{name} is deprecated: use {home.__name__}.{name}",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(home, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_MOVED])

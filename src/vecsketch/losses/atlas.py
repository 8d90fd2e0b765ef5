"""Deprecated path: the sketch losses that read the atlas live in :mod:`vecsketch.losses.consistency`.

``vecsketch.losses.atlas`` sat beside :mod:`vecsketch.atlas.losses` (the atlas's own training
objectives) with the opposite meaning. Reading a name here still works, with a
:class:`DeprecationWarning` that names its home; ``vecsketch.losses`` exports the same objects
without a warning.
"""

from __future__ import annotations

from vecsketch._deprecated import moved_names
from vecsketch.losses import base, consistency

#: old name -> (its home, its name there)
_MOVED = {
    "ConsistencyLoss": (consistency, "ConsistencyLoss"),
    "WarmupLoss": (consistency, "WarmupLoss"),
    "map_points": (consistency, "map_points"),
    "Mapping": (consistency, "Mapping"),
    "_check_mapping": (consistency, "_check_mapping"),
    "_check_points": (base, "_check_points"),
    "_check_reduction": (base, "_check_reduction"),
}

__getattr__, __dir__ = moved_names(__name__, _MOVED)
__all__ = [n for n in _MOVED if not n.startswith("_") and n != "Mapping"]

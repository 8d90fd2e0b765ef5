"""Deprecated: the atlas color network is :mod:`vecsketch.atlas.color` (US spelling).

Importing this module stays silent (so that walking the package warns nobody); each name read
from it warns with a DeprecationWarning naming the new one.
"""

from __future__ import annotations

import warnings
from typing import Any

from vecsketch.atlas import color as _color

# old name here -> name in vecsketch.atlas.color
_MOVED = {
    "AtlasColor": "AtlasColor",
    "BACKGROUND": "BACKGROUND",
    "FOREGROUND": "FOREGROUND",
    "COLOUR_KINDS": "COLOR_KINDS",
}


def __getattr__(name: str) -> Any:
    if name in _MOVED:
        new = _MOVED[name]
        warnings.warn(
            f"vecsketch.atlas.colour.{name} is deprecated; use vecsketch.atlas.color.{new}",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(_color, new)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(_MOVED)

"""Deprecated: the atlas color network is :mod:`vecsketch.atlas.color` (US spelling).

Importing this module stays silent (so that walking the package warns nobody); each name read
from it warns with a DeprecationWarning naming the new one.
"""

from __future__ import annotations

from vecsketch._deprecated import moved_names
from vecsketch.atlas import color as _color

__getattr__, __dir__ = moved_names(__name__, {
    "AtlasColor": (_color, "AtlasColor"),
    "BACKGROUND": (_color, "BACKGROUND"),
    "FOREGROUND": (_color, "FOREGROUND"),
    "COLOUR_KINDS": (_color, "COLOR_KINDS"),
})  # fmt: skip

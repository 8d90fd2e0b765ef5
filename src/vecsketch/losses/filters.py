"""Deprecated: the image filters live in :mod:`vecsketch.imaging`.

This module was a shim that re-exported them under their old names; the library no longer
imports it. Reading a name here still works, with a :class:`DeprecationWarning` that names its
home, so that users' code written against this path keeps running:

- ``gaussian_blur``, ``gaussian_kernel1d``, ``gradient_magnitude``: :mod:`vecsketch.imaging`;
- ``luminance``: :func:`vecsketch.imaging.luma`.
"""

from __future__ import annotations

from vecsketch import imaging
from vecsketch._deprecated import moved_names

#: old name -> (its home, its name there)
_MOVED = {
    "gaussian_blur": (imaging, "gaussian_blur"),
    "gaussian_kernel1d": (imaging, "gaussian_kernel1d"),
    "gradient_magnitude": (imaging, "gradient_magnitude"),
    "luminance": (imaging, "luma"),
}

__getattr__, __dir__ = moved_names(__name__, _MOVED)
__all__ = list(_MOVED)

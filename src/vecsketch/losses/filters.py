"""Deprecated: the image filters live in :mod:`vecsketch.imaging`.

This module was a shim that re-exported them under their old names; the library no longer
imports it. Reading a name here still works, with a :class:`DeprecationWarning` that names its
home, so that users' code written against this path keeps running:

- ``gaussian_blur``, ``gaussian_kernel1d``, ``gradient_magnitude``: :mod:`vecsketch.imaging`;
- ``luminance``: :func:`vecsketch.imaging.luma`.
"""

from __future__ import annotations

import warnings

from vecsketch import imaging

#: old name -> name in vecsketch.imaging
_MOVED = {
    "gaussian_blur": "gaussian_blur",
    "gaussian_kernel1d": "gaussian_kernel1d",
    "gradient_magnitude": "gradient_magnitude",
    "luminance": "luma",
}

__all__ = sorted(_MOVED)


def __getattr__(name: str):
    if name in _MOVED:
        warnings.warn(
            f"vecsketch.losses.filters.{name} is deprecated: use vecsketch.imaging.{_MOVED[name]}",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(imaging, _MOVED[name])
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_MOVED])

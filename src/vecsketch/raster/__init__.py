"""Differentiable rasterization of cubic Bézier strokes.

- :func:`render_strokes`: the fast path (tiles, culling, hand-written backward), as compiled
  CPU kernels (:mod:`vecsketch.raster.cpu_kernels`, with numba) or tensor operations
  (:mod:`vecsketch.raster.fast`); :func:`set_backend` chooses.
- :func:`render_strokes_reference`: the same maths, dense and pure autograd; the specification.
- :mod:`vecsketch.raster.profile`: the coverage profile (prefilter) both share.
"""

from vecsketch.raster.api import BACKENDS, get_backend, render_strokes, set_backend
from vecsketch.raster.profile import FILTER_RADIUS, coverage
from vecsketch.raster.reference import render_strokes_reference

__all__ = [
    "render_strokes",
    "render_strokes_reference",
    "coverage",
    "FILTER_RADIUS",
    "BACKENDS",
    "get_backend",
    "set_backend",
]

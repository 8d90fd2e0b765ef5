"""vecsketch: differentiable cubic-Bézier strokes, layered neural atlases and sketch videos.

The functional core (plain tensors in and out) and the one class that composes it:

- :func:`render_strokes` / :func:`render_strokes_reference`: the differentiable rasterizer.
- :func:`save_svg` / :func:`load_svg`: one frame of strokes as SVG and back.
- :class:`SketchVideo`: strokes per frame; renders itself, saves losslessly.
- :class:`VideoSketcher` with :class:`SketchConfig`: video in, sketch video out.

Submodules: ``bezier``, ``raster``, ``svg``, ``video``, ``flow``, ``atlas``, ``clip``,
``losses``, ``init``, ``export``, ``metrics``, ``data``.
"""

from vecsketch.raster import render_strokes, render_strokes_reference
from vecsketch.sketch_video import SketchVideo
from vecsketch.sketcher import SketchConfig, StrokeAnchor, VideoSketcher
from vecsketch.svg import load_svg, save_svg

__version__ = "0.1.0"

__all__ = [
    "render_strokes",
    "render_strokes_reference",
    "save_svg",
    "load_svg",
    "SketchVideo",
    "SketchConfig",
    "StrokeAnchor",
    "VideoSketcher",
    "__version__",
]

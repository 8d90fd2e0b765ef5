"""vecsketch: differentiable cubic-Bézier strokes, layered neural atlases and sketch videos.

The functional core (plain tensors in and out) and the one class that composes it:

- :func:`render_strokes` / :func:`render_strokes_reference`: the differentiable rasterizer.
- :func:`save_svg` / :func:`load_svg`: one frame of strokes as SVG and back.
- :class:`SketchVideo`: strokes per frame; renders itself, saves losslessly.
- :class:`VideoSketcher` with :class:`SketchConfig`: video in, sketch video out.
- :func:`show`: strokes drawn inline in a notebook; :func:`export_lottie`: Lottie JSON.

Submodules: ``bezier``, ``raster``, ``svg``, ``video``, ``flow``, ``atlas``, ``clip``,
``losses``, ``init``, ``export``, ``metrics``, ``data``, ``notebook``.
"""

from vecsketch.export.lottie import export_lottie
from vecsketch.notebook import show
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
    "show",
    "export_lottie",
    "__version__",
]

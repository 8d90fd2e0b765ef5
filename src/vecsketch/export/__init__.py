"""Outputs and applications of sketch videos.

Outputs (docs/export.md):

- :func:`animated_svg` / :func:`animated_svg_string`: one SVG that plays in browsers (SMIL).
- :func:`frame_svgs` / :func:`frame_svg_string`: one editable static SVG per frame.
- :func:`export_lottie` / :func:`lottie_dict`: Lottie JSON (lottie-web, mobile players, rlottie).
- :func:`render`: strokes and fills of frames, by our rasterizer (what every raster export shows).
- :func:`write_png_frames`, :func:`write_mp4`, :func:`write_webm`, :func:`write_gif`: previews.
- :func:`overlay_frames`: the sketch over the clip's frames; :func:`contact_sheet`: one picture.
- :func:`html_page`: input | sketch | overlay side by side, relative links.
- :func:`export_all`: all of the above into one folder; :func:`export_streamed`: the same (but
  the GIFs) for long videos, a chunk of frames at a time (:class:`MovieWriter`).
- :func:`load_background`, :func:`export_on_background`: the sketch over a still or a video,
  written as PNG frames, MP4 and GIF.
- :func:`playable_fps`, :func:`preview_rates`: the frame rates previews are written at.
- :func:`estimate_run_bytes`, :func:`require_free_space`: disk space, checked before a run.

Applications (docs/applications.md), each returning a new SketchVideo unless noted:
:func:`recolor`, :func:`scale_widths`, :func:`resize`, :func:`fill_closed` (fills stored in
``video.meta["fills"]``, see :class:`Fills`), and :func:`on_background` (frames).
"""

from vecsketch.export.animated_svg import animated_svg, animated_svg_string, key_times
from vecsketch.export.applications import fill_closed, recolor, resize, scale_widths
from vecsketch.export.background import export_on_background, load_background
from vecsketch.export.bundle import (
    DEFAULT_FORMATS,
    FORMATS,
    STREAMED_FORMATS,
    export_all,
    export_streamed,
)
from vecsketch.export.color import NAMED_COLORS, parse_color
from vecsketch.export.composite import contact_sheet, on_background, overlay_frames
from vecsketch.export.fill_raster import fill_coverage, paint_fills, polygonize
from vecsketch.export.fills import (
    FILL_RULES,
    Fills,
    closed_strokes,
    get_fills,
    self_intersecting,
    with_fills,
)
from vecsketch.export.frame_svg import frame_svg_string, frame_svgs
from vecsketch.export.html import html_page
from vecsketch.export.lottie import export_lottie, lottie_dict
from vecsketch.export.previews import (
    MovieWriter,
    gif_durations,
    playable_fps,
    preview_rates,
    write_gif,
    write_mp4,
    write_png_frames,
    write_webm,
)
from vecsketch.export.render import render
from vecsketch.export.space import estimate_run_bytes, require_free_space

__all__ = [
    "animated_svg", "animated_svg_string", "key_times",
    "frame_svgs", "frame_svg_string",
    "export_lottie", "lottie_dict",
    "render",
    "write_png_frames", "write_mp4", "write_webm", "write_gif", "gif_durations", "MovieWriter",
    "overlay_frames", "on_background", "contact_sheet",
    "html_page",
    "export_all", "export_streamed", "FORMATS", "DEFAULT_FORMATS", "STREAMED_FORMATS",
    "load_background", "export_on_background", "playable_fps", "preview_rates",
    "estimate_run_bytes", "require_free_space",
    "recolor", "scale_widths", "resize", "fill_closed",
    "Fills", "FILL_RULES", "get_fills", "with_fills", "closed_strokes", "self_intersecting",
    "fill_coverage", "paint_fills", "polygonize",
    "parse_color", "NAMED_COLORS",
]  # fmt: skip

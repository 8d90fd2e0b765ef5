"""One SVG file that plays the sketch video in a browser (SMIL animation, no script).

Structure (docs/export.md)::

    <svg xmlns=... width=W*scale height=H*scale viewBox="0 0 W H">
      <rect .../>                                   only with a background
      <path d=FRAME0 fill=... stroke=rgb(..) stroke-opacity=.. stroke-width=.. round caps/joins>
        <animate attributeName="d" calcMode="discrete" dur="T/fps s" keyTimes="0;1/T;..;(T-1)/T"
                 values="d_0;d_1;..;d_(T-1)" repeatCount="indefinite"/>
        <animate attributeName="stroke-width" .../>   only if this stroke's width varies
      </path> ... one path per stroke, in index order (= painting order)

With ``calcMode="discrete"`` value i holds from keyTimes[i] * dur to keyTimes[i + 1] * dur, so
frame t is shown during [t / fps, (t + 1) / fps) and the loop restarts at T / fps. The static
``d`` and ``stroke-width`` are frame 0, which is what a renderer without SMIL shows (and what
``vecsketch.svg.load_svg`` reads at scale 1). Numbers are spelled by :mod:`vecsketch.svg`, so
every value parses back to the video's tensors bit-exactly. ``scale`` sets the displayed size
only (the ``viewBox`` stays the canvas): a pure vector zoom, coordinates unchanged.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

from vecsketch.atomic import write_text_atomic
from vecsketch.export.fills import get_fills, require_video
from vecsketch.export.svg_attrs import fill_attributes
from vecsketch.sketch_video import SketchVideo
from vecsketch.svg import digits_for, path_data
from vecsketch.svg import format_number as fmt
from vecsketch.svg import rgb_percent as rgb

__all__ = ["animated_svg", "animated_svg_string", "key_times"]


def key_times(num_frames: int) -> list[float]:
    """Start of each frame as a fraction of the loop: t / T for t = 0 .. T - 1."""
    return [t / num_frames for t in range(num_frames)]


def _attrs(d: dict[str, str]) -> str:
    return " ".join(f"{k}={quoteattr(v)}" for k, v in d.items())


def animated_svg_string(
    video: SketchVideo,
    *,
    background: str | None = None,
    scale: float = 1.0,
) -> str:
    """The animated SVG document (see the module docstring) as text.

    Args:
        video: points (T, N, 4, 2), widths (T, N), colors (N, 4), fps; fills in ``meta`` are
            written as ``fill``/``fill-opacity``/``fill-rule``.
        background: a CSS colour for a full-canvas ``<rect>`` behind the strokes (e.g.
            ``"white"``), or None for a transparent canvas.
        scale: displayed size = canvas size * scale (vector zoom, > 0).
    Returns:
        The SVG text (UTF-8, one path per stroke).
    """
    require_video("video", video)
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not scale > 0:
        raise ValueError(f"scale must be a float > 0, got {scale!r}")
    if background is not None and not isinstance(background, str):
        raise TypeError(f"background must be a CSS colour string or None, got {background!r}")
    T, N = video.num_frames, video.num_strokes
    H, W = video.height, video.width
    digits = digits_for(video.points.dtype)
    fills = get_fills(video)
    pts = video.points.detach().cpu().double().tolist()
    ws: Any = video.widths.detach().cpu()  # a tensor, then its nested list
    varying = (ws != ws[:1]).any(0).tolist()  # (N,) whose width changes over time
    ws = ws.double().tolist()
    cols = video.colors.detach().cpu().double().tolist()
    dur = fmt(T / video.fps, 12) + "s"
    times = ";".join(fmt(k, 12) for k in key_times(T))
    timing = {"calcMode": "discrete", "dur": dur, "keyTimes": times, "repeatCount": "indefinite"}

    out = ['<?xml version="1.0" encoding="utf-8"?>']
    out.append(
        f"<!-- vecsketch sketch video: {T} frames at {fmt(video.fps, 12)} fps, {N} strokes -->"
    )
    out.append("<svg " + _attrs({
        "xmlns": "http://www.w3.org/2000/svg", "version": "1.1",
        "width": fmt(W * scale, 9), "height": fmt(H * scale, 9), "viewBox": f"0 0 {W} {H}",
    }) + ">")  # fmt: skip
    if background is not None:
        out.append("<rect " + _attrs({"x": "0", "y": "0", "width": str(W), "height": str(H),
                                      "fill": background}) + "/>")  # fmt: skip
    for n in range(N):
        c = cols[n]
        static = {"d": path_data(pts[0][n], digits), **fill_attributes(fills, n, digits),
                  "stroke": rgb(c, digits), "stroke-opacity": fmt(c[3], digits),
                  "stroke-width": fmt(ws[0][n], digits), "stroke-linecap": "round",
                  "stroke-linejoin": "round"}  # fmt: skip
        if T == 1:
            out.append("<path " + _attrs(static) + "/>")
            continue
        out.append("<path " + _attrs(static) + ">")
        values = ";".join(path_data(pts[t][n], digits) for t in range(T))
        out.append("<animate " + _attrs({"attributeName": "d", **timing, "values": values}) + "/>")
        if varying[n]:
            values = ";".join(fmt(ws[t][n], digits) for t in range(T))
            out.append("<animate " + _attrs({"attributeName": "stroke-width", **timing,
                                             "values": values}) + "/>")  # fmt: skip
        out.append("</path>")
    out.append("</svg>")
    return "\n".join(out) + "\n"


def animated_svg(
    video: SketchVideo,
    path: str | os.PathLike,
    *,
    background: str | None = None,
    scale: float = 1.0,
) -> Path:
    """Write the animated SVG (see :func:`animated_svg_string`) atomically; returns the path.

    Args:
        video: the sketch video, points (T, N, 4, 2).
        path: output ``.svg`` file (parent folders are created).
        background, scale: as in :func:`animated_svg_string`.
    """
    text = animated_svg_string(video, background=background, scale=scale)
    return write_text_atomic(path, text)

"""Lottie JSON: the sketch video as a vector animation for lottie-web, the mobile players, rlottie.

Written from the format's public documentation (the Lottie schema, lottie.github.io): no
third-party writer is used. Structure (docs/export.md)::

    {"v": "5.7.0", "fr": fps, "ip": 0, "op": T, "w": W, "h": H, "ddd": 0, "assets": [],
     "layers": [                                   first layer = top: strokes in reverse index order
       {"ty": 4, "ind": n + 1, "nm": "stroke n", "ip": 0, "op": T, "st": 0, "sr": 1, "ks": identity,
        "shapes": [{"ty": "gr", "it": [
            {"ty": "sh", "ks": path},              one keyframe per frame: v/i/o of the cubic
            {"ty": "st", "c": rgb, "o": opacity, "w": width, "lc": 2, "lj": 2},
            {"ty": "fl", ...},                     only for a filled stroke (under its stroke)
            {"ty": "tr", identity}]}]}, ...]}

Every animated property has one keyframe per frame, ``{"t": t, "s": [value], "h": 1}``: a hold
keyframe keeps its value until the next one, so frame t shows exactly the video's frame t (no
interpolation between frames), up to the end of the layer at ``op = T``. A property that is the
same in every frame is written once (``"a": 0``). A cubic ``p0 p1 p2 p3`` is the open path of
vertices ``v = [p0, p3]`` with tangents relative to them, ``o = [p1 - p0, 0]`` and
``i = [0, p2 - p3]``.

The visibility fade of the sketcher scales a stroke's width towards 0. Players do not agree on
a width of 0 (HTML canvas ignores ``lineWidth = 0`` and keeps the previous width, lottie-web's
canvas renderer draws through it), so a stroke narrower than :data:`HIDDEN_WIDTH` in a frame
gets opacity 0 there (else its colour's alpha): hidden in every player. Numbers are written as Python floats (``repr``
round-trips, so the JSON holds the video's float32/float64 values exactly).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from vecsketch.atomic import write_text_atomic
from vecsketch.export.fills import get_fills, require_video
from vecsketch.sketch_video import SketchVideo

__all__ = ["export_lottie", "lottie_dict", "HIDDEN_WIDTH", "LOTTIE_VERSION"]

#: Widths (canvas pixels) below this are drawn hidden (opacity 0): our rasterizer's ink of such
#: a stroke is under 1/1000 of a pixel per pixel of length, invisible in 8-bit output.
HIDDEN_WIDTH = 1e-3
#: The bodymovin version written as ``"v"``: hold keyframes as ``"h": 1`` and keyframe values in
#: ``"s"`` without ``"e"`` are read by players of this version and later.
LOTTIE_VERSION = "5.7.0"


def _static(value: Any) -> dict[str, Any]:
    return {"a": 0, "k": value}


def _keyframed(values: list[Any]) -> dict[str, Any]:
    """A property holding ``values[t]`` during frame t; written once when all are equal."""
    if all(v == values[0] for v in values):
        return _static(values[0])
    return {"a": 1, "k": [{"t": t, "s": [v] if not isinstance(v, list) else v, "h": 1}
                          for t, v in enumerate(values)]}  # fmt: skip


def _shape(p: list[list[float]]) -> dict[str, Any]:
    (x0, y0), (x1, y1), (x2, y2), (x3, y3) = p
    return {"c": False, "v": [[x0, y0], [x3, y3]],
            "i": [[0.0, 0.0], [x2 - x3, y2 - y3]], "o": [[x1 - x0, y1 - y0], [0.0, 0.0]]}  # fmt: skip


def _path(shapes: list[dict[str, Any]]) -> dict[str, Any]:
    # A shape keyframe's "s" is a list of one shape (the format's spelling), so no _keyframed.
    if all(s == shapes[0] for s in shapes):
        return _static(shapes[0])
    return {"a": 1, "k": [{"t": t, "s": [s], "h": 1} for t, s in enumerate(shapes)]}


def _transform(ty: str | None = None) -> dict[str, Any]:
    tr: dict[str, Any] = {"a": _static([0, 0]), "p": _static([0, 0]), "s": _static([100, 100]),
                          "r": _static(0), "o": _static(100)}  # fmt: skip
    if ty is not None:  # the shape-list transform also has skew
        tr = {"ty": ty, "nm": "Transform", **tr, "sk": _static(0), "sa": _static(0)}
    return tr


def lottie_dict(video: SketchVideo) -> dict[str, Any]:
    """The Lottie animation of ``video`` as a JSON-ready dict (see the module docstring).

    Args:
        video: points (T, N, 4, 2), widths (T, N), colors (N, 4) straight RGBA, fps; fills in
            ``meta`` become a fill (``"fl"``) under the stroke.
    Raises:
        TypeError: ``video`` is not a SketchVideo. ValueError: its fps is infinite.
    Returns:
        The animation: ``w``/``h`` the canvas, ``fr`` the fps, frames ``ip = 0`` to ``op = T``,
        one shape layer per stroke.
    """
    require_video("video", video)
    if not math.isfinite(video.fps):  # JSON has no infinity
        raise ValueError(f"video.fps must be finite for a Lottie animation, got {video.fps}")
    T, N = video.num_frames, video.num_strokes
    pts = video.points.detach().cpu().double().tolist()
    ws = video.widths.detach().cpu().double().tolist()
    cols = video.colors.detach().cpu().double().tolist()
    fills = get_fills(video)
    layers = []
    for n in reversed(range(N)):  # Lottie paints the first layer on top
        r, g, b, a = cols[n]
        widths = [ws[t][n] for t in range(T)]
        opacity = [0.0 if w < HIDDEN_WIDTH else 100.0 * a for w in widths]
        items: list[dict[str, Any]] = [
            {"ty": "sh", "nm": "path", "ind": 0, "ks": _path([_shape(pts[t][n]) for t in range(T)])},
            {"ty": "st", "nm": "stroke", "c": _static([r, g, b, 1.0]), "o": _keyframed(opacity),
             "w": _keyframed(widths), "lc": 2, "lj": 2, "ml": 4.0},
        ]  # fmt: skip
        if fills is not None and n in fills.strokes:
            fr, fg, fb, fa = fills.colors[fills.strokes.index(n)]
            # Items listed first are painted on top: the fill goes under the stroke, as in SVG.
            items.append({"ty": "fl", "nm": "fill", "c": _static([fr, fg, fb, 1.0]),
                          "o": _keyframed([0.0 if o == 0 else 100.0 * fa for o in opacity]),
                          "r": 2 if fills.rule == "evenodd" else 1})  # fmt: skip
        items.append(_transform("tr"))
        layers.append({
            "ddd": 0, "ind": n + 1, "ty": 4, "nm": f"stroke {n}", "sr": 1, "ks": _transform(),
            "ao": 0, "shapes": [{"ty": "gr", "nm": f"stroke {n}", "np": len(items) - 1,
                                 "it": items}],
            "ip": 0, "op": T, "st": 0, "bm": 0,
        })  # fmt: skip
    return {"v": LOTTIE_VERSION, "nm": "vecsketch sketch", "fr": video.fps, "ip": 0, "op": T,
            "w": video.width, "h": video.height, "ddd": 0, "assets": [], "layers": layers}  # fmt: skip


def export_lottie(
    video: SketchVideo, path: str | os.PathLike, *, indent: int | None = None
) -> Path:
    """Write the sketch video as a Lottie JSON animation (:func:`lottie_dict`), atomically.

    Args:
        video: points (T, N, 4, 2), widths (T, N), colors (N, 4) on an H x W canvas.
        path: output ``.json`` file (parent folders are created).
        indent: JSON indentation (None: compact, the smallest file).
    Returns:
        The path written.
    """
    require_video("video", video)
    if indent is not None and (isinstance(indent, bool) or not isinstance(indent, int)):
        raise TypeError(f"indent must be an int or None, got {indent!r}")
    text = json.dumps(lottie_dict(video), indent=indent, allow_nan=False)
    return write_text_atomic(path, text)

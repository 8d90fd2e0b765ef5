"""Sketches inline in Jupyter: a player for sketch videos and :func:`show` for stroke tensors.

Notebooks display an object through its ``_repr_html_`` / ``_repr_png_`` methods (IPython's
rich display protocol: a method is all it takes, IPython is not imported here).

- :func:`video_html`: the HTML of ``SketchVideo._repr_html_``: the animated SVG of
  :func:`vecsketch.export.animated_svg_string` inline, with a play/pause button and a frame
  slider. The controls are a few lines of inline script driving the SVG's own SMIL clock
  (``pauseAnimations``, ``setCurrentTime``); nothing is fetched (no network, no external
  script). Every call gets fresh element ids, so several players in one notebook (or one
  output) do not steer each other. A notebook that is not trusted drops the script: the sketch
  still plays (SMIL needs no script), without the controls.
- :func:`show`: strokes ``(N, 4, 2)`` or ``(T, N, 4, 2)`` drawn in one call, returned as a
  :class:`SketchDisplay` (a still SVG, or the player for several frames; PNG for front ends
  without HTML).
"""

from __future__ import annotations

import html
import io
import math
import uuid

import numpy as np
import torch

from vecsketch import sketch_video as _sketch_video
from vecsketch._checks import describe
from vecsketch.export.animated_svg import animated_svg_string
from vecsketch.export.render import render
from vecsketch.raster.inputs import prepare_scene
from vecsketch.sketch_video import SketchVideo
from vecsketch.video import to_uint8

__all__ = ["show", "SketchDisplay", "video_html", "display_scale", "png_bytes"]

#: Displayed canvases are scaled to at most this many CSS pixels on their longer side, and
#: small ones up to at least half of it (a 64 px sketch is unreadable at 1:1 on a screen).
DISPLAY_SIZE = 480


def display_scale(height: int, width: int) -> float:
    """The vector zoom a notebook shows an ``height`` x ``width`` canvas at.

    Larger than :data:`DISPLAY_SIZE`: scaled down to fit it; smaller than half of it: scaled up
    by a whole factor; else 1.
    """
    side = max(int(height), int(width))
    if side > DISPLAY_SIZE:
        return DISPLAY_SIZE / side
    if side < DISPLAY_SIZE // 2:
        return float(math.ceil((DISPLAY_SIZE // 2) / side))
    return 1.0


def png_bytes(image: torch.Tensor) -> bytes:
    """A (3, H, W) float image in [0, 1] as PNG file bytes (rounded to 8 bits)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(to_uint8(image))).save(buf, format="PNG")
    return buf.getvalue()


def _svg_element(svg_text: str) -> str:
    """The ``<svg>`` element of an SVG document, for inline HTML (no XML declaration)."""
    start = svg_text.find("<svg")
    return svg_text[start:].strip()


def video_html(
    video: SketchVideo,
    *,
    scale: float | None = None,
    background: str | None = "white",
) -> str:
    """The notebook player of a sketch video: the animated SVG inline, play/pause, frame slider.

    Args:
        video: points (T, N, 4, 2), widths (T, N), colors (N, 4), fps (fills in ``meta`` shown).
        scale: displayed size = canvas size * scale (vector zoom); None: :func:`display_scale`.
        background: a CSS colour behind the strokes, or None (transparent).
    Returns:
        An HTML fragment (a ``<div>`` with the SVG, the controls and their script). One frame
        shows as a still SVG without controls.
    """
    if not isinstance(video, SketchVideo):
        raise TypeError(f"video must be a vecsketch.SketchVideo, got {describe(video)}")
    if scale is None:
        scale = display_scale(video.height, video.width)
    svg = _svg_element(animated_svg_string(video, background=background, scale=scale))
    uid = "vecsketch-" + uuid.uuid4().hex[:12]
    T, fps = video.num_frames, video.fps
    fps_js = repr(fps) if math.isfinite(fps) else "Infinity"  # Python's 'inf' is no JS number
    caption = html.escape(
        f"{T} frame{'s' * (T != 1)} at {fps:g} fps, {video.num_strokes} strokes, "
        f"{video.width}x{video.height}"
    )
    style = "display:inline-block;font:12px sans-serif;text-align:left"
    if T == 1:
        return (f'<div id="{uid}" class="vecsketch-sketch" style="{style}">{svg}'
                f"<div>{caption}</div></div>")  # fmt: skip
    # Frame t shows during [t / fps, (t + 1) / fps) (calcMode discrete): the slider seeks to the
    # middle of its frame, and the label reads the frame off the SVG's own clock.
    script = f"""(function () {{
  var root = document.getElementById("{uid}");
  if (!root) return;
  var svg = root.querySelector("svg"), play = document.getElementById("{uid}-play"),
      slider = document.getElementById("{uid}-frame"), label = document.getElementById("{uid}-label");
  var T = {T}, fps = {fps_js}, playing = true;
  function frame() {{ return Math.floor(svg.getCurrentTime() * fps + 1e-6) % T; }}
  function update() {{ var f = frame(); slider.value = f; label.textContent = "frame " + (f + 1) + " / " + T; }}
  play.onclick = function () {{
    if (playing) {{ svg.pauseAnimations(); play.textContent = "play"; }}
    else {{ svg.unpauseAnimations(); play.textContent = "pause"; }}
    playing = !playing; update();
  }};
  slider.oninput = function () {{
    svg.pauseAnimations(); playing = false; play.textContent = "play";
    svg.setCurrentTime((Number(slider.value) + 0.5) / fps); update();
  }};
  (function tick() {{
    if (!document.body.contains(root)) return;  // the output was cleared: stop
    if (playing) update();
    window.requestAnimationFrame(tick);
  }})();
}})();"""
    controls = (
        f'<div style="display:flex;align-items:center;gap:6px;margin-top:4px">'
        f'<button type="button" id="{uid}-play">pause</button>'
        f'<input type="range" id="{uid}-frame" min="0" max="{T - 1}" step="1" value="0" '
        f'style="flex:1" aria-label="frame">'
        f'<span id="{uid}-label">frame 1 / {T}</span></div>'
    )
    return (f'<div id="{uid}" class="vecsketch-player" style="{style}">{svg}{controls}'
            f"<div>{caption}</div><script>{script}</script></div>")  # fmt: skip


class SketchDisplay:
    """What :func:`show` returns: a notebook displays it (HTML, or PNG where HTML is not shown).

    Attributes:
        video: the strokes as a :class:`~vecsketch.SketchVideo` (one frame for (N, 4, 2)).
        scale: the displayed zoom (vector).
        background: the CSS colour behind the strokes (the PNG uses white for None).
    """

    def __init__(self, video: SketchVideo, *, scale: float | None = None,
                 background: str | None = "white") -> None:  # fmt: skip
        if not isinstance(video, SketchVideo):
            raise TypeError(f"video must be a vecsketch.SketchVideo, got {describe(video)}")
        self.video = video
        self.scale = display_scale(video.height, video.width) if scale is None else scale
        self.background = background

    def __repr__(self) -> str:
        v = self.video
        return (f"SketchDisplay({v.num_frames} frame(s), {v.num_strokes} strokes, "
                f"{v.width}x{v.height})")  # fmt: skip

    def _repr_html_(self) -> str:
        return video_html(self.video, scale=self.scale, background=self.background)

    def _repr_png_(self) -> bytes:
        """Frame 0 rendered by our rasterizer at the displayed size, as PNG bytes."""
        return png_bytes(render(self.video, [0], scale=self.scale)[0])


def show(
    points: torch.Tensor,
    widths: torch.Tensor | float = 2.0,
    colors: torch.Tensor | None = None,
    *,
    height: int | None = None,
    width: int | None = None,
    fps: float = 24.0,
    scale: float | None = None,
    background: str | None = "white",
) -> SketchDisplay:
    """Draw strokes in a notebook in one call: the last expression of a cell displays them.

    Args:
        points: (N, 4, 2) one frame, or (T, N, 4, 2) frames (played with controls), float
            pixels, x right, y down.
        widths: a float, (N,), or (T, N) for frames.
        colors: None (opaque black), (N, 4) straight RGBA in [0, 1], the same in every frame.
        height, width: the canvas in pixels; None: up to the strokes' extent (their largest
            coordinate plus their largest width).
        fps: playback rate of frames.
        scale: displayed zoom (vector); None: :func:`display_scale`.
        background: a CSS colour behind the strokes, or None (transparent).
    Returns:
        A :class:`SketchDisplay` (``_repr_html_`` and ``_repr_png_``).
    """
    if isinstance(points, np.ndarray):
        points = torch.from_numpy(points)
    if isinstance(points, torch.Tensor) and points.dim() not in (3, 4):
        raise ValueError(
            f"points must have shape (N, 4, 2) or (T, N, 4, 2), got {describe(points)}"
        )
    # prepare_scene checks every argument as the rasterizer does; the canvas is checked below.
    scene = prepare_scene(points, widths, colors, height or 1, width or 1, 1.0)
    pts, ws, cols = scene.points.detach(), scene.widths.detach(), scene.colors.detach()
    if cols.shape[0] > 1 and not bool((cols == cols[:1]).all()):
        raise ValueError("colors must be the same in every frame: pass (N, 4), got colours "
                         "that change over time")  # fmt: skip
    reach = float(ws.max()) if ws.numel() else 0.0
    extent = pts.amax(dim=(0, 1, 2)) if pts.numel() else torch.zeros(2)
    if height is None:
        height = max(1, math.ceil(float(extent[1]) + reach))
    if width is None:
        width = max(1, math.ceil(float(extent[0]) + reach))
    video = SketchVideo(pts.clone(), ws.clone(), cols[0].clone(), height, width, fps)
    return SketchDisplay(video, scale=scale, background=background)


# SketchVideo._repr_html_ shows video_html; it lives here because it builds on
# vecsketch.export, which imports vecsketch.sketch_video (importing it there would be a cycle).
# vecsketch/__init__ imports this module, so the player is registered whenever SketchVideo is.
_sketch_video._html_view = video_html

"""One static, editable SVG per frame, written by :func:`vecsketch.svg.save_svg`.

Each file reads back with :func:`vecsketch.svg.load_svg` to exactly the frame's points, widths
and colours. Filled strokes get ``fill``/``fill-opacity``/``fill-rule`` instead of
``fill="none"`` on their ``<path>`` (``load_svg`` reads them back as its ``fills`` attribute).
"""

from __future__ import annotations

import os
from pathlib import Path

from vecsketch._checks import describe
from vecsketch.atomic import write_text_atomic
from vecsketch.export.fills import get_fills, require_video
from vecsketch.export.svg_attrs import fill_attributes
from vecsketch.sketch_video import SketchVideo
from vecsketch.svg import digits_for, save_svg, svg_string

__all__ = ["frame_svg_string", "frame_svgs", "frame_names"]

_NO_FILL = ' fill="none"'


def frame_names(num_frames: int, prefix: str, suffix: str) -> list[str]:
    """``prefix00000suffix`` ... : zero-padded (at least 5 digits) so that names sort as frames."""
    digits = max(5, len(str(num_frames - 1)))
    return [f"{prefix}{t:0{digits}d}{suffix}" for t in range(num_frames)]


def _check_frame(video: SketchVideo, t: object) -> int:
    if isinstance(t, bool) or not isinstance(t, int):
        raise TypeError(f"t must be a frame index (int), got {describe(t)}")
    if not -video.num_frames <= t < video.num_frames:
        raise IndexError(f"t must be in [0, {video.num_frames}), got {t}")
    return t % video.num_frames


def frame_svg_string(video: SketchVideo, t: int, *, background: str | None = None) -> str:
    """The static SVG of frame ``t`` as text.

    Args:
        video: points (T, N, 4, 2), widths (T, N), colors (N, 4); fills in ``meta`` honoured.
        t: frame index in [0, T).
        background: CSS colour of a full-canvas rectangle behind the strokes, or None.
    Returns:
        ``vecsketch.svg.svg_string`` of the frame, with fill attributes on filled paths.
    """
    require_video("video", video)
    t = _check_frame(video, t)
    pts, ws, cols = video.frame(t)
    text = svg_string(pts, ws, cols, height=video.height, width=video.width, background=background)
    fills = get_fills(video)
    if fills is None:
        return text
    # svg_string writes every stroke as one <path ...> with exactly one fill="none", in index
    # order: swap that attribute on the filled ones.
    head, *paths = text.split("<path ")
    if len(paths) != video.num_strokes or any(p.count(_NO_FILL) != 1 for p in paths):
        raise RuntimeError("unexpected output of vecsketch.svg.svg_string; cannot add fills")
    digits = digits_for(video.points.dtype)
    for k in fills.strokes:
        attrs = " ".join(f'{a}="{v}"' for a, v in fill_attributes(fills, k, digits).items())
        paths[k] = paths[k].replace(_NO_FILL, " " + attrs)
    return "<path ".join([head, *paths])


def frame_svgs(
    video: SketchVideo,
    folder: str | os.PathLike,
    *,
    background: str | None = None,
    prefix: str = "frame_",
) -> list[Path]:
    """Write one SVG per frame, ``folder/frame_00000.svg`` ..., each atomically.

    Args:
        video: points (T, N, 4, 2), widths (T, N), colors (N, 4).
        folder: output folder (created).
        background: CSS colour of a full-canvas rectangle, or None (transparent).
        prefix: file name prefix.
    Returns:
        The T paths, in frame order.
    """
    require_video("video", video)
    folder = Path(folder)
    fills = get_fills(video)
    out = []
    for t, name in enumerate(frame_names(video.num_frames, prefix, ".svg")):
        path = folder / name
        if fills is None:
            pts, ws, cols = video.frame(t)
            out.append(save_svg(path, pts, ws, cols, height=video.height, width=video.width,
                                background=background))  # fmt: skip
        else:
            out.append(write_text_atomic(path, frame_svg_string(video, t, background=background)))
    return out

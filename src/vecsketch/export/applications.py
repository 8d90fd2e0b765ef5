"""The paper's applications as edits of a sketch video: each returns a new SketchVideo.

Because a sketch video is vector data with one index per stroke across all frames, editing it
is editing tensors: recolouring touches ``colors`` only, width scaling ``widths`` only, resizing
scales control points and widths (no resampling), and filling records which strokes to fill in
``meta["fills"]`` (:mod:`vecsketch.export.fills`). Compositing over a background is in
:mod:`vecsketch.export.composite`. Inputs are never modified; ``meta`` is copied.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from typing import Any

import torch

from vecsketch._checks import describe, require_finite, require_positive_int
from vecsketch.export.color import ColorLike, parse_color
from vecsketch.export.fills import (
    FILL_RULES,
    Fills,
    closed_strokes,
    get_fills,
    normalise_strokes,
    require_video,
    with_fills,
)
from vecsketch.sketch_video import SketchVideo

__all__ = ["recolor", "scale_widths", "resize", "fill_closed"]


def _copy(video: SketchVideo, **changes) -> SketchVideo:
    fields: dict[str, Any] = dict(points=video.points, widths=video.widths, colors=video.colors,
                  height=video.height, width=video.width, fps=video.fps,
                  meta=copy.deepcopy(video.meta))  # fmt: skip
    fields.update(changes)
    return SketchVideo(**fields)


def recolor(
    video: SketchVideo,
    color: ColorLike,
    *,
    strokes: Sequence[int] | torch.Tensor | None = None,
) -> SketchVideo:
    """Recolour strokes.

    Args:
        video: colors (N, 4) straight RGBA.
        color: one colour or one per stroke: a string (``"#1f77b4"``, ``"navy"``), 3 or 4 floats,
            or an (N, 3) / (N, 4) tensor (:mod:`vecsketch.export.color`). Three components set
            RGB and keep each stroke's opacity; four set the opacity too.
        strokes: only these strokes (indices or an (N,) bool mask); default all.
    Returns:
        A SketchVideo whose ``colors`` differ only in the recoloured rows (points, widths, fills
        and meta are the same values).
    """
    require_video("video", video)
    N = video.num_strokes
    new = parse_color("color", color, N, dtype=video.colors.dtype, device=video.colors.device)
    which = list(range(N)) if strokes is None else list(normalise_strokes("strokes", strokes, N))
    colors = video.colors.clone()
    k = new.shape[1]
    colors[which, :k] = new[which]
    return _copy(video, colors=colors)


def scale_widths(video: SketchVideo, factor: float | torch.Tensor) -> SketchVideo:
    """Multiply stroke widths.

    Args:
        video: widths (T, N).
        factor: a float >= 0, or a tensor of shape (N,) (per stroke) or (T, N) (per stroke and
            frame), on the video's device.
    Returns:
        A SketchVideo whose ``widths`` are ``video.widths * factor``; nothing else changes.
    """
    require_video("video", video)
    T, N = video.widths.shape
    if isinstance(factor, bool):
        raise TypeError(f"factor must be a float or a tensor, got {describe(factor)}")
    if isinstance(factor, (int, float)):
        if not (math.isfinite(factor) and factor >= 0):
            raise ValueError(f"factor must be a finite float >= 0, got {factor}")
        widths = video.widths * float(factor)
    elif isinstance(factor, torch.Tensor):
        if tuple(factor.shape) not in ((N,), (T, N), ()):
            raise ValueError(f"factor must be a float or have shape ({N},) or ({T}, {N}), "
                             f"got {tuple(factor.shape)}")  # fmt: skip
        if factor.device != video.widths.device:
            raise ValueError(
                f"factor is on {factor.device} but the video is on {video.widths.device}"
            )
        require_finite("factor", factor)
        if bool((factor < 0).any()):
            raise ValueError(f"factor must be >= 0, got a minimum of {float(factor.min()):.6g}")
        widths = video.widths * factor.to(video.widths.dtype)
    else:
        raise TypeError(f"factor must be a float or a tensor, got {describe(factor)}")
    return _copy(video, widths=widths)


def resize(
    video: SketchVideo,
    height: int | None = None,
    width: int | None = None,
    *,
    scale: float | None = None,
) -> SketchVideo:
    """Resize the canvas as vector data: control points and widths are scaled, nothing resampled.

    Give either ``scale`` (the canvas becomes round(H * scale) x round(W * scale), points and
    widths are multiplied by exactly ``scale``, as :meth:`SketchVideo.render` does with its
    ``scale``), or ``height`` and/or ``width`` (one alone keeps the aspect ratio). With a new
    aspect ratio x and y scale separately, sx = W'/W and sy = H'/H, and widths by sqrt(sx sy)
    (a stroke width cannot be anisotropic; the geometric mean keeps the inked area).

    Args:
        video: points (T, N, 4, 2), widths (T, N) on an H x W canvas.
        height, width: the new canvas size in pixels (>= 1).
        scale: a float > 0 instead of a size.
    Returns:
        A SketchVideo on the new canvas (colours, fills, fps and meta unchanged).
    """
    require_video("video", video)
    if scale is not None:
        if height is not None or width is not None:
            raise ValueError("give either scale or height/width, not both")
        if isinstance(scale, bool) or not isinstance(scale, (int, float)):
            raise TypeError(f"scale must be a float, got {describe(scale)}")
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be a finite float > 0, got {scale}")
        H, W = max(1, round(video.height * scale)), max(1, round(video.width * scale))
        return _copy(video, points=video.points * float(scale), widths=video.widths * float(scale),
                     height=H, width=W)  # fmt: skip
    if height is None and width is None:
        raise ValueError("resize needs height, width or scale")
    if height is not None:
        height = require_positive_int("height", height)
    if width is not None:
        width = require_positive_int("width", width)
    if height is None:
        height = max(1, round(video.height * width / video.width))  # type: ignore[operator]
    if width is None:
        width = max(1, round(video.width * height / video.height))
    sx, sy = width / video.width, height / video.height
    factor = torch.tensor([sx, sy], dtype=video.points.dtype, device=video.points.device)
    return _copy(video, points=video.points * factor, widths=video.widths * math.sqrt(sx * sy),
                 height=height, width=width)  # fmt: skip


def fill_closed(
    video: SketchVideo,
    color: ColorLike,
    *,
    tolerance: float = 1.0,
    loops: bool = True,
    min_fraction: float = 0.5,
    rule: str = "evenodd",
) -> SketchVideo:
    """Fill the strokes that are closed (end points within ``tolerance`` widths) or loop.

    A stroke is filled, in every frame, when it is closed (:func:`closed_strokes`) in at least
    ``min_fraction`` of the frames: a fill decided per stroke cannot flicker on and off. In the
    frames where such a stroke is open, SVG closes the fill with the chord p3 -> p0.

    Args:
        video: points (T, N, 4, 2), widths (T, N).
        color: the fill colour, one or per stroke (N, 3|4) (:mod:`vecsketch.export.color`);
            three components mean opaque.
        tolerance: allowed end point gap in stroke widths (>= 0; 1.0: the round caps touch).
        loops: also fill self-intersecting strokes.
        min_fraction: in (0, 1]: fraction of frames in which the stroke must be closed.
        rule: SVG ``fill-rule``, ``"evenodd"`` (default: a loop's overlaps alternate) or
            ``"nonzero"``.
    Returns:
        A SketchVideo with ``meta["fills"]`` listing the filled strokes and their colours (fills
        already on ``video`` for other strokes are kept; the newest colour wins).
    """
    require_video("video", video)
    if rule not in FILL_RULES:
        raise ValueError(f"rule must be one of {FILL_RULES}, got {rule!r}")
    if (
        isinstance(min_fraction, bool)
        or not isinstance(min_fraction, (int, float))
        or not (0.0 < min_fraction <= 1.0)
    ):
        raise ValueError(f"min_fraction must be a float in (0, 1], got {min_fraction!r}")
    N = video.num_strokes
    fill_rgba = parse_color("color", color, N, dtype=torch.float64, device=video.points.device)
    if fill_rgba.shape[1] == 3:
        fill_rgba = torch.cat([fill_rgba, torch.ones_like(fill_rgba[:, :1])], 1)
    closed = closed_strokes(video, tolerance=tolerance, loops=loops)
    chosen = closed.double().mean(0) >= min_fraction - 1e-12
    table: dict[int, Any] = {}
    old = get_fills(video)
    if old is not None:
        if old.rule != rule:
            raise ValueError(
                f"rule must match the video's existing fills ({old.rule!r}), got {rule!r}"
            )
        table.update(zip(old.strokes, old.colors, strict=True))
    rows = fill_rgba.cpu().tolist()
    for k in chosen.nonzero().flatten().tolist():
        table[int(k)] = tuple(rows[k])
    keys = sorted(table)
    return with_fills(_copy(video), Fills(tuple(keys), tuple(table[k] for k in keys), rule))

"""Rendering a sketch video with its fills: what every raster export of this package shows.

:meth:`SketchVideo.render` draws strokes only. :func:`render` draws the same strokes with the same
rasterizer and also paints the fills stored in ``video.meta["fills"]`` (see
:mod:`vecsketch.export.fills`) in SVG's order: for each path in index order, its fill, then its
stroke. Without fills it *is* ``video.render(...)``.
"""

from __future__ import annotations

import torch

from vecsketch.export.fill_raster import paint_fills
from vecsketch.export.fills import get_fills, require_video
from vecsketch.raster import render_strokes
from vecsketch.sketch_video import SketchVideo

__all__ = ["render", "frame_indices"]


def frame_indices(video: SketchVideo, frames: torch.Tensor | list[int] | None) -> list[int]:
    """``frames`` as a list of valid indices into ``video`` (default: all)."""
    T = video.num_frames
    if frames is None:
        return list(range(T))
    try:
        idx = [int(f) for f in frames]
    except (TypeError, ValueError) as exc:
        raise TypeError(f"frames must be a list of frame indices, got {frames!r}") from exc
    bad = [f for f in idx if not -T <= f < T]
    if bad:
        raise ValueError(f"frames must be indices in [0, {T}), got {bad}")
    return [f % T for f in idx]


def render(
    video: SketchVideo,
    frames: torch.Tensor | list[int] | None = None,
    *,
    background: float | torch.Tensor = 1.0,
    scale: float = 1.0,
    batch: int = 16,
) -> torch.Tensor:
    """Render frames of a sketch video with strokes and fills.

    Args:
        video: points (T, N, 4, 2), widths (T, N), colors (N, 4), optional fills in ``meta``.
        frames: F frame indices (default all T).
        background: as in :func:`vecsketch.render_strokes`: a float, (3,), (3, H', W'), or
            (F, 3, H', W') with one image per rendered frame (indexed like ``frames``).
        scale: render at ``scale`` times the canvas size, H' = round(H * scale) (vector).
        batch: frames per rasterizer call (bounds memory).
    Returns:
        (F, 3, H', W') float in [0, 1], in the points' dtype and device.
    """
    require_video("video", video)
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not scale > 0:
        raise ValueError(f"scale must be a float > 0, got {scale!r}")
    idx = frame_indices(video, frames)
    H, W = max(1, round(video.height * scale)), max(1, round(video.width * scale))
    if isinstance(background, torch.Tensor) and background.dim() == 4:
        if background.shape[0] not in (1, len(idx)):
            raise ValueError(
                f"background must have one image per rendered frame ({len(idx)}, 3, {H}, {W}), "
                f"got {tuple(background.shape)}"
            )
        if background.shape[0] == 1:  # one image for all frames: the (3, H, W) form
            background = background[0]
    fills = get_fills(video)
    if fills is None:
        return video.render(idx, background=background, scale=scale)
    pts = video.points.detach() * scale
    ws = video.widths.detach() * scale
    cols = video.colors.detach().to(pts.dtype)
    fill_cols = fills.color_tensor(pts.dtype, pts.device)
    out = []
    for lo in range(0, len(idx), batch):
        sel = idx[lo : lo + batch]
        P, Wd, C = pts[sel], ws[sel], cols.expand(len(sel), -1, -1)
        bg = background
        if isinstance(background, torch.Tensor) and background.dim() == 4:
            bg = background[lo : lo + len(sel)]
        # Zero strokes: render_strokes checks the background and returns it as (B, 3, H, W).
        img = render_strokes(P[:, :0], Wd[:, :0], C[:, :0], height=H, width=W, background=bg)
        start = 0
        for k, fc in zip(fills.strokes, fill_cols, strict=True):
            if k > start:  # strokes before this fill, composited over what is there
                img = render_strokes(P[:, start:k], Wd[:, start:k], C[:, start:k],
                                     height=H, width=W, background=img)  # fmt: skip
            img = paint_fills(img, P[:, k], fc, rule=fills.rule)
            start = k
        if start < video.num_strokes:
            img = render_strokes(P[:, start:], Wd[:, start:], C[:, start:],
                                 height=H, width=W, background=img)  # fmt: skip
        out.append(img)
    return torch.cat(out) if out else torch.empty(0, 3, H, W, dtype=pts.dtype, device=pts.device)

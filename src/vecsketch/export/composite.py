"""The sketch composited over pictures: the original clip (overlay preview) or any background.

Both are :func:`vecsketch.export.render` with a tensor background, which the rasterizer
composites under the strokes with "over"; ``opacity`` scales every stroke's (and fill's) alpha.
"""

from __future__ import annotations

import dataclasses

import torch

from vecsketch._checks import describe, require_float, require_tensor
from vecsketch.export.fills import Fills, get_fills, require_video, with_fills
from vecsketch.export.render import frame_indices, render
from vecsketch.sketch_video import SketchVideo
from vecsketch.video import Clip

__all__ = ["contact_sheet", "on_background", "overlay_frames"]


def _with_opacity(video: SketchVideo, opacity: float) -> SketchVideo:
    if isinstance(opacity, bool) or not isinstance(opacity, (int, float)):
        raise TypeError(f"opacity must be a float in [0, 1], got {describe(opacity)}")
    if not 0.0 <= opacity <= 1.0:
        raise ValueError(f"opacity must be in [0, 1], got {opacity}")
    if opacity == 1.0:
        return video
    colors = video.colors.clone()
    colors[:, 3] = colors[:, 3] * opacity
    out = dataclasses.replace(video, colors=colors)
    fills = get_fills(video)
    if fills is not None:
        out = with_fills(out, Fills(fills.strokes,
                                    tuple((*c[:3], c[3] * opacity) for c in fills.colors),
                                    fills.rule))  # fmt: skip
    return out


def _pictures(
    name: str, value: torch.Tensor | Clip, video: SketchVideo, *, still: bool
) -> torch.Tensor:
    """Check a background: (T, 3, H, W) frames, or with ``still`` also (3, H, W) / (1, 3, H, W)."""
    if isinstance(value, Clip):
        value = value.frames
    require_float(name, require_tensor(name, value))
    T, H, W = video.num_frames, video.height, video.width
    shapes = f"({T}, 3, {H}, {W})" + (f", (1, 3, {H}, {W}) or (3, {H}, {W})" if still else "")
    ok = (value.dim() == 4 and value.shape[0] == T) or (
        still and ((value.dim() == 4 and value.shape[0] == 1) or value.dim() == 3)
    )
    if not ok or tuple(value.shape[-3:]) != (3, H, W):
        hint = ""
        if value.dim() >= 3 and tuple(value.shape[-2:]) != (H, W):
            hint = " (resize the sketch with vecsketch.export.resize to the pictures' size)"
        raise ValueError(f"{name} must have shape {shapes}, got {tuple(value.shape)}{hint}")
    if value.device != video.points.device:
        raise ValueError(
            f"{name} is on {value.device} but the video is on {video.points.device}; move one of "
            "them (vecsketch never moves tensors behind your back)"
        )
    if bool((value < 0).any()) or bool((value > 1).any()):
        raise ValueError(f"{name} must lie in [0, 1], got values in "
                         f"[{float(value.min()):.4g}, {float(value.max()):.4g}]")  # fmt: skip
    return value


def on_background(
    video: SketchVideo,
    background: torch.Tensor | Clip,
    *,
    opacity: float = 1.0,
) -> torch.Tensor:
    """The sketch over a background video or still image (e.g. an inpainted plate).

    Args:
        video: points (T, N, 4, 2) on an H x W canvas (fills are honoured).
        background: a still (3, H, W) or (1, 3, H, W), or frames (T, 3, H, W) (or a
            :class:`~vecsketch.video.Clip` of T frames), float in [0, 1], on the video's device.
        opacity: multiplies every stroke's and fill's alpha, in [0, 1].
    Returns:
        (T, 3, H, W) frames in [0, 1], in the points' dtype.
    """
    require_video("video", video)
    bg = _pictures("background", background, video, still=True)
    return render(_with_opacity(video, opacity), background=bg)


def overlay_frames(
    video: SketchVideo,
    clip_frames: torch.Tensor | Clip,
    *,
    opacity: float = 1.0,
) -> torch.Tensor:
    """The sketch drawn over the frames it was made from (the overlay preview).

    Args:
        video: points (T, N, 4, 2) on an H x W canvas.
        clip_frames: (T, 3, H, W) float in [0, 1], or the :class:`~vecsketch.video.Clip`.
        opacity: multiplies every stroke's and fill's alpha, in [0, 1].
    Returns:
        (T, 3, H, W): frame t is ``render_strokes(points[t], widths[t], colors,
        background=clip_frames[t])`` (plus fills).
    """
    require_video("video", video)
    frames = _pictures("clip_frames", clip_frames, video, still=False)
    return render(_with_opacity(video, opacity), background=frames)


def contact_sheet(
    video: SketchVideo,
    clip_frames: torch.Tensor | Clip | None = None,
    *,
    frames: int | list[int] = 3,
    gap: int = 4,
) -> torch.Tensor:
    """One picture of a sketch video: rows are frames, columns input | sketch | overlay.

    Args:
        video: points (T, N, 4, 2) on an H x W canvas.
        clip_frames: (T, 3, H, W) in [0, 1] or the :class:`~vecsketch.video.Clip`; None shows
            the sketch column only.
        frames: how many evenly spaced frames (first and last included), or their indices.
        gap: white pixels between panels (>= 0).
    Returns:
        (3, R H + (R - 1) gap, C W + (C - 1) gap) in [0, 1], R rows, C = 3 (or 1) columns, in
        the points' dtype and device.
    """
    require_video("video", video)
    T = video.num_frames
    if isinstance(frames, bool) or not isinstance(frames, (int, list, tuple)):
        raise TypeError(f"frames must be an int or a list of frame indices, got {describe(frames)}")
    if isinstance(frames, int):
        if frames < 1:
            raise ValueError(f"frames must be >= 1, got {frames}")
        k = min(frames, T)
        idx = sorted({round(i * (T - 1) / max(k - 1, 1)) for i in range(k)})
    else:
        if not frames:
            raise ValueError("frames must name at least one frame, got an empty list")
        idx = frame_indices(video, frames)  # as render takes them: -1 is the last frame
    if isinstance(gap, bool) or not isinstance(gap, int) or gap < 0:
        raise ValueError(f"gap must be an int >= 0, got {gap!r}")
    sketch = render(video, idx)
    columns = [sketch]
    if clip_frames is not None:
        pics = _pictures("clip_frames", clip_frames, video, still=False)[idx].to(sketch.dtype)
        columns = [pics, sketch, render(video, idx, background=pics)]
    H, W = video.height, video.width
    R, C = len(idx), len(columns)
    out = torch.ones(3, R * H + (R - 1) * gap, C * W + (C - 1) * gap,
                     dtype=sketch.dtype, device=sketch.device)  # fmt: skip
    for r in range(R):
        for c, col in enumerate(columns):
            y, x = r * (H + gap), c * (W + gap)
            out[:, y : y + H, x : x + W] = col[r]
    return out

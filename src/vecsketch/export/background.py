"""A sketch over a background picture or video, at the sketch's canvas size, written to files.

:func:`load_background` reads a still image (any size, resampled to the canvas) or a video or
folder of frames (resized to the canvas as it is read); :func:`export_on_background` writes the
composite as ``on_background/frame_*.png``, ``on_background.mp4`` and (short videos)
``on_background.gif``. A long video is composited a chunk of frames at a time (``chunk=``),
its background video read as it goes (``load_background(..., stream=True)``).
The compositing itself is :func:`vecsketch.export.on_background` ("over").
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import torch
import torch.nn.functional as F

from vecsketch._checks import require_positive_int
from vecsketch.export.composite import on_background
from vecsketch.export.fills import require_video
from vecsketch.export.previews import MovieWriter, write_gif, write_mp4, write_png_frames
from vecsketch.sketch_video import SketchVideo
from vecsketch.video import IMAGE_EXTENSIONS, ClipReader, read_image

__all__ = ["load_background", "export_on_background", "on_canvas"]


def load_background(
    path: str | os.PathLike,
    height: int,
    width: int,
    num_frames: int,
    *,
    stream: bool = False,
) -> torch.Tensor | ClipReader:
    """A background at a canvas of ``height`` x ``width`` for a video of ``num_frames`` frames.

    Args:
        path: a still image (``.png``, ``.jpg`` ...; resampled bicubically to the canvas), or a
            video file or folder of frames with at least ``num_frames`` frames (resized to the
            canvas as read; the first ``num_frames`` are used).
        height, width: the canvas in pixels (e.g. ``video.height, video.width``).
        num_frames: T, the sketch's frames.
        stream: for a video, return the open :class:`~vecsketch.video.ClipReader` instead of
            its frames (read ``reader.read(a, b).frames`` a chunk at a time; close it after).
    Returns:
        a still (3, H, W) float32 in [0, 1], frames (T, 3, H, W) float32, or with ``stream`` a
        reader of a video.
    Raises:
        FileNotFoundError: no such file. ValueError: unreadable, or fewer than T frames.
    """
    height = require_positive_int("height", height)
    width = require_positive_int("width", width)
    num_frames = require_positive_int("num_frames", num_frames)
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"background not found: {p}")
    if p.is_dir() or p.suffix.lower() not in IMAGE_EXTENSIONS:
        bg = ClipReader(p, size=(height, width))
        if bg.num_frames < num_frames:
            bg.close()
            raise ValueError(f"background {p} has {bg.num_frames} frames, the sketch has "
                             f"{num_frames}: give a still image or a long enough video")  # fmt: skip
        if stream:
            return bg
        with bg:
            return bg.read(0, num_frames).frames
    try:  # refuses decompression bombs before decoding them
        img = read_image(p)
    except OSError as exc:
        raise ValueError(f"cannot read background image {p}: {exc}") from None
    if tuple(img.shape[-2:]) != (height, width):
        img = F.interpolate(img[None], size=(height, width), mode="bicubic",
                            align_corners=False, antialias=True)[0].clamp(0, 1)  # fmt: skip
    return img.contiguous()


def on_canvas(frames: torch.Tensor, video: SketchVideo) -> torch.Tensor:
    """Frames (T, 3, H, W) resampled (bilinear, antialiased) to the sketch's canvas, as the
    overlay of a resized sketch (``export.resize``) needs; returned as they are at its size."""
    if frames.shape[-2:] == (video.height, video.width):
        return frames
    return F.interpolate(frames, size=(video.height, video.width), mode="bilinear",
                         align_corners=False, antialias=True).clamp(0, 1)  # fmt: skip


def _part(video: SketchVideo, a: int, b: int) -> SketchVideo:
    return dataclasses.replace(video, points=video.points[a:b], widths=video.widths[a:b])


def export_on_background(
    video: SketchVideo,
    background: torch.Tensor | ClipReader,
    out_dir: str | os.PathLike,
    *,
    chunk: int | None = None,
    gif: bool | None = None,
) -> dict[str, Path]:
    """Write the sketch over ``background`` into ``out_dir``.

    Args:
        video: points (T, N, 4, 2) on an H x W canvas.
        background: a still (3, H, W), frames (T, 3, H, W) in [0, 1], or an open
            :class:`~vecsketch.video.ClipReader` of at least T frames of H x W (read a chunk
            at a time; it stays open).
        out_dir: output folder (created).
        chunk: composite and write this many frames at a time (memory follows it, not T); None:
            all at once.
        gif: write ``on_background.gif`` too (assembled in memory); None: when ``chunk`` is None.
    Returns:
        ``{"background_png": out_dir/on_background, "background_mp4": ...mp4[, "background_gif":
        ...gif]}``; the PNGs are ``on_background/frame_00000.png`` ..., H x W RGB.
    """
    require_video("video", video)
    out = Path(out_dir)
    T = video.num_frames
    gif = chunk is None if gif is None else gif
    if chunk is not None:
        chunk = require_positive_int("chunk", chunk)
    dtype = video.points.dtype

    def pictures(a: int, b: int) -> torch.Tensor:
        if isinstance(background, ClipReader):
            return background.read(a, b).frames.to(dtype)
        if background.dim() == 4:
            return background[a:b].to(dtype)
        return background.to(dtype)

    paths: dict[str, Path] = {}
    if chunk is None and not isinstance(background, ClipReader):
        comp = on_background(video, pictures(0, T))
        write_png_frames(comp, out / "on_background")
        paths["background_png"] = out / "on_background"
        paths["background_mp4"] = write_mp4(comp, out / "on_background.mp4", fps=video.fps)
        if gif:
            paths["background_gif"] = write_gif(comp, out / "on_background.gif", fps=video.fps)
        return paths
    step = chunk or T
    frames_for_gif = []
    with MovieWriter(out / "on_background.mp4", fps=video.fps) as movie:
        for a in range(0, T, step):
            b = min(a + step, T)
            comp = on_background(_part(video, a, b), pictures(a, b))
            write_png_frames(comp, out / "on_background", first=a, total=T)
            movie.write(comp)
            if gif:
                frames_for_gif.append(comp)
    paths["background_png"] = out / "on_background"
    paths["background_mp4"] = out / "on_background.mp4"
    if gif:
        paths["background_gif"] = write_gif(torch.cat(frames_for_gif), out / "on_background.gif",
                                            fps=video.fps)  # fmt: skip
    return paths

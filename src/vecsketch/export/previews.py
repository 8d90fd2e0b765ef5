"""Raster previews: PNG frames, MP4, WebM and GIF, drawn by our own rasterizer.

Every writer takes a *source*: a :class:`SketchVideo` (rendered with
:func:`vecsketch.export.render`, fills included, at ``scale`` over ``background``) or already
rendered frames (T, 3, H, W) float in [0, 1] (then ``fps`` is required for the movies, and
``scale``/``background`` must stay at their defaults). Files are written atomically.

Codecs (what the ``opencv-python-headless`` wheels can encode, checked with OpenCV 5.1; there is
no H.264 encoder in them):

- ``.mp4``: MPEG-4 Part 2 (``mp4v``). Plays in VLC, mpv, ffmpeg-based players and most
  desktop players, **not** in Chromium or Firefox.
- ``.webm``: VP8 (``VP80``). Plays in every current browser: the HTML page uses it.
- ``.gif``: Pillow, adaptive 256-colour palette per frame, looping. GIF delays are whole
  centiseconds, so frame t starts at round(100 t / fps) cs (no drift over the loop); Pillow merges
  identical consecutive frames into one longer frame.

Both video codecs need even sizes: an odd height or width is padded by one pixel (the last
row/column repeated), since OpenCV would otherwise crop silently.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

from vecsketch._checks import describe, require_float
from vecsketch.atomic import atomic_target
from vecsketch.export.frame_svg import frame_names
from vecsketch.export.render import render
from vecsketch.sketch_video import SketchVideo
from vecsketch.video import to_uint8

__all__ = ["write_png_frames", "write_mp4", "write_webm", "write_gif", "gif_durations"]

Source = SketchVideo | torch.Tensor


def _frames(
    source: Source,
    fps: float | None,
    scale: float,
    background: float | torch.Tensor,
    need_fps: bool,
) -> tuple[np.ndarray, float]:
    """(T, H, W, 3) uint8 frames and the frame rate of a source."""
    if isinstance(source, SketchVideo):
        images = render(source, background=background, scale=scale)
        rate = source.fps if fps is None else fps
    elif isinstance(source, torch.Tensor):
        require_float("source", source)
        if source.dim() != 4 or source.shape[1] != 3 or source.shape[0] < 1:
            raise ValueError(
                f"source frames must have shape (T, 3, H, W), got {tuple(source.shape)}"
            )
        if scale != 1.0 or isinstance(background, torch.Tensor) or background != 1.0:
            raise ValueError("scale and background apply to a SketchVideo source, not to frames")
        images = source
        rate = fps
    else:
        raise TypeError(
            f"source must be a SketchVideo or frames (T, 3, H, W), got {describe(source)}"
        )
    if need_fps:
        if rate is None:
            raise ValueError("fps is required when source is a tensor of frames")
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not rate > 0:
            raise ValueError(f"fps must be a number > 0, got {rate!r}")
    return to_uint8(images), float(rate) if rate is not None else 0.0


def write_png_frames(
    source: Source,
    folder: str | os.PathLike,
    *,
    scale: float = 1.0,
    background: float | torch.Tensor = 1.0,
    prefix: str = "frame_",
) -> list[Path]:
    """Write one PNG per frame, ``folder/frame_00000.png`` ...

    Args:
        source: a SketchVideo (T frames) or frames (T, 3, H, W) in [0, 1].
        folder: output folder (created).
        scale: render scale (SketchVideo only; vector).
        background: as in :func:`vecsketch.render_strokes` (SketchVideo only).
        prefix: file name prefix.
    Returns:
        T paths; each PNG is H' x W' RGB, 8 bit.
    """
    from PIL import Image

    arr, _ = _frames(source, None, scale, background, need_fps=False)
    folder = Path(folder)
    out = []
    for im, name in zip(arr, frame_names(len(arr), prefix, ".png"), strict=True):
        with atomic_target(folder / name) as tmp:
            Image.fromarray(im).save(tmp, format="PNG")
        out.append(folder / name)
    return out


@contextlib.contextmanager
def _quiet_native_stderr() -> Iterator[None]:
    """Silence C-level stderr: OpenCV's FFmpeg backend prints a harmless fourcc-tag notice for
    WebM (it then picks the right tag itself) that no log level turns off."""
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):
        yield
        return
    sys.stderr.flush()
    saved = os.dup(fd)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), fd)
            yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)


def _write_cv2(path: Path, arr: np.ndarray, fps: float, fourcc: str) -> Path:
    import cv2

    if arr.shape[1] % 2 or arr.shape[2] % 2:  # both codecs need even sizes
        arr = np.pad(
            arr, ((0, 0), (0, arr.shape[1] % 2), (0, arr.shape[2] % 2), (0, 0)), mode="edge"
        )
    h, w = arr.shape[1:3]
    with atomic_target(path) as tmp:
        with _quiet_native_stderr():
            writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*fourcc), float(fps), (w, h))
        if not writer.isOpened():
            raise ValueError(
                f"OpenCV cannot write {fourcc!r} video to {path} (this OpenCV build lacks the "
                "encoder; use write_gif or write_png_frames)"
            )
        try:
            for im in arr:
                writer.write(np.ascontiguousarray(im[..., ::-1]))  # OpenCV wants BGR
        finally:
            writer.release()
    return path


def _suffix(name: str, path: str | os.PathLike, suffixes: tuple[str, ...]) -> Path:
    path = Path(path)
    if path.suffix.lower() not in suffixes:
        raise ValueError(f"{name} must end in {' or '.join(suffixes)}, got {path.name!r}")
    return path


def write_mp4(
    source: Source,
    path: str | os.PathLike,
    *,
    fps: float | None = None,
    scale: float = 1.0,
    background: float | torch.Tensor = 1.0,
) -> Path:
    """Write an MPEG-4 Part 2 (``mp4v``) ``.mp4`` (desktop players; browsers want WebM).

    Args:
        source: a SketchVideo or frames (T, 3, H, W) in [0, 1].
        path: output file ending in ``.mp4``.
        fps: frame rate (default the video's; required for frames).
        scale, background: rendering options (SketchVideo only).
    Returns:
        The path. T frames of H' x W' (rounded up to even sizes).
    """
    path = _suffix("path", path, (".mp4", ".m4v"))
    arr, rate = _frames(source, fps, scale, background, need_fps=True)
    return _write_cv2(path, arr, rate, "mp4v")


def write_webm(
    source: Source,
    path: str | os.PathLike,
    *,
    fps: float | None = None,
    scale: float = 1.0,
    background: float | torch.Tensor = 1.0,
) -> Path:
    """Write a VP8 ``.webm`` (plays in browsers; used by the HTML page).

    Args and returns as :func:`write_mp4` (path ending in ``.webm``).
    """
    path = _suffix("path", path, (".webm",))
    arr, rate = _frames(source, fps, scale, background, need_fps=True)
    return _write_cv2(path, arr, rate, "VP80")


def gif_durations(num_frames: int, fps: float) -> list[int]:
    """Per-frame GIF delays in ms, multiples of 10: frame t starts at round(100 t / fps) cs."""
    starts = [round(100.0 * t / fps) for t in range(num_frames + 1)]
    return [10 * (b - a) for a, b in zip(starts[:-1], starts[1:], strict=True)]


def write_gif(
    source: Source,
    path: str | os.PathLike,
    *,
    fps: float | None = None,
    scale: float = 1.0,
    background: float | torch.Tensor = 1.0,
    loop: int = 0,
) -> Path:
    """Write an animated GIF with Pillow.

    Args:
        source: a SketchVideo or frames (T, 3, H, W) in [0, 1].
        path: output file ending in ``.gif``.
        fps: frame rate (default the video's; required for frames). GIF timing has 10-ms steps.
        scale, background: rendering options (SketchVideo only).
        loop: number of loops, 0 = forever.
    Returns:
        The path. H' x W'; up to T frames (identical consecutive frames are merged).
    """
    from PIL import Image

    path = _suffix("path", path, (".gif",))
    arr, rate = _frames(source, fps, scale, background, need_fps=True)
    durations = gif_durations(len(arr), rate)
    if min(durations) <= 0:
        raise ValueError(f"fps={rate} is too high for GIF (10-ms steps): use write_webm")
    images = [Image.fromarray(im) for im in arr]
    with atomic_target(path) as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                       duration=durations, loop=loop)  # fmt: skip
    return path

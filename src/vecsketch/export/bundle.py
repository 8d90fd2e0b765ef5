"""``export_all``: every output format of a sketch video into one folder.

Layout of ``out_dir`` (keys of the returned dict in brackets; the names are
:data:`vecsketch.outputs.EXPORT_NAMES`, the one list of what vecsketch writes)::

    sketch.npz        [npz]         the SketchVideo itself, lossless (fills in its meta)
    sketch.svg        [svg]         animated SVG (SMIL), plays in browsers
    sketch.json       [lottie]      Lottie animation (lottie-web, iOS/Android players, rlottie)
    svg/frame_00000.svg ... [svg_frames]  one editable SVG per frame (folder)
    png/frame_00000.png ... [png]         our rendering of each frame (folder)
    sketch.mp4        [mp4]         H.264 with the ``video`` extra (every player), else mp4v
    sketch.webm       [webm]        VP8 (browsers)
    sketch.gif        [gif]         animated GIF
    input.{mp4,webm,gif}   [input_mp4, ...]    the clip, when ``clip`` is given
    overlay.{mp4,webm,gif} [overlay_mp4, ...]  the sketch over the clip, when ``clip`` is given
    preview.png       [preview]     contact sheet: a few frames, input | sketch | overlay
    index.html        [html]        the viewer: input | sketch | overlay on one clock, controls,
                                    links to everything above

:func:`export_streamed` writes the same outputs (but the GIFs) for a video too long to hold as
frames: the raster outputs are rendered, and the input frames read, a chunk of frames at a time.

``html`` brings in what it links: ``svg``, and with a clip ``webm`` unless ``gif`` is requested.
The page's input and overlay panels play the H.264 MP4 or the WebM, whichever the browser
decodes first (the GIF only when neither was written: it cannot follow the page's clock).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Iterable
from pathlib import Path

import torch
from tqdm.auto import tqdm

from vecsketch._checks import describe, require_positive_int
from vecsketch.export.animated_svg import animated_svg
from vecsketch.export.composite import contact_sheet, overlay_frames
from vecsketch.export.fills import require_video
from vecsketch.export.frame_svg import frame_svgs
from vecsketch.export.html import html_page
from vecsketch.export.lottie import export_lottie
from vecsketch.export.previews import (
    MovieWriter,
    mp4_codec,
    write_gif,
    write_mp4,
    write_png_frames,
    write_webm,
)
from vecsketch.export.render import render
from vecsketch.outputs import EXPORT_NAMES
from vecsketch.sketch_video import SketchVideo
from vecsketch.video import Clip, write_image

__all__ = ["export_all", "export_streamed", "FORMATS", "DEFAULT_FORMATS", "STREAMED_FORMATS"]

FORMATS = ("npz", "svg", "lottie", "svg_frames", "png", "mp4", "webm", "gif", "preview", "html")
DEFAULT_FORMATS = FORMATS
#: What :func:`export_streamed` writes: all but the GIFs (Pillow holds every frame of a GIF).
STREAMED_FORMATS = tuple(f for f in FORMATS if f != "gif")
_MOVIES = {"mp4": write_mp4, "webm": write_webm, "gif": write_gif}


def _formats(formats: Iterable[str] | str, has_clip: bool) -> list[str]:
    if isinstance(formats, str):
        formats = [f.strip() for f in formats.split(",") if f.strip()]
    try:
        wanted = set(formats)
    except TypeError as exc:
        raise TypeError(f"formats must be names from {FORMATS}, got {describe(formats)}") from exc
    unknown = sorted(str(f) for f in wanted - set(FORMATS))
    if unknown:
        raise ValueError(f"formats: unknown {unknown}; choose from {', '.join(FORMATS)}")
    if not wanted:
        raise ValueError(f"formats must name at least one of {', '.join(FORMATS)}")
    if "html" in wanted:
        wanted.add("svg")
        if has_clip and not wanted & {"webm", "gif"}:
            wanted.add("webm")
    return [f for f in FORMATS if f in wanted]


def export_all(
    video: SketchVideo,
    out_dir: str | os.PathLike,
    *,
    clip: Clip | torch.Tensor | None = None,
    formats: Iterable[str] | str = DEFAULT_FORMATS,
    scale: float = 1.0,
    overlay_opacity: float = 1.0,
    progress: bool = True,
) -> dict[str, Path]:
    """Write the sketch video in every requested format (see the module docstring).

    Args:
        video: points (T, N, 4, 2) on an H x W canvas (fills in ``meta`` honoured everywhere).
        out_dir: output folder (created; existing files of the same names are replaced).
        clip: the input clip (a :class:`~vecsketch.video.Clip` or frames (T, 3, H, W) in
            [0, 1]) for the input and overlay movies; None leaves them out.
        formats: names from :data:`FORMATS` (or one comma-separated string).
        scale: the sketch's raster previews (PNG frames, sketch movies) are rendered at this
            scale (vector: sharp at any scale); input and overlay movies are at the clip's size.
        overlay_opacity: stroke opacity in the overlay, in [0, 1].
        progress: show a tqdm progress bar (stderr), one step per file or folder.
    Returns:
        {key: path} for everything written, in the order above.
    """
    require_video("video", video)
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not scale > 0:
        raise ValueError(f"scale must be a float > 0, got {scale!r}")
    fmts = _formats(formats, clip is not None)
    frames = None
    if clip is not None:
        frames = clip.frames if isinstance(clip, Clip) else clip
        if not isinstance(frames, torch.Tensor):
            raise TypeError(f"clip must be a Clip or frames (T, 3, H, W), got {describe(clip)}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    movies = [f for f in ("mp4", "webm", "gif") if f in fmts]
    steps = len(fmts) + (2 * len(movies) if frames is not None else 0)
    out: dict[str, Path] = {}
    with tqdm(total=steps, desc="export", unit="file", disable=not progress) as bar:

        def step(key: str, fn, *args, **kwargs) -> None:
            bar.set_postfix_str(key)
            out[key] = fn(*args, **kwargs)
            bar.update()

        # Overlay first: it validates the clip before anything is written.
        over = (
            overlay_frames(video, frames, opacity=overlay_opacity) if frames is not None else None
        )
        sketch = render(video, scale=scale) if {"png", *movies} & set(fmts) else None
        for f in fmts:
            if f == "npz":
                step("npz", video.save, out_dir / EXPORT_NAMES["npz"])
            elif f == "svg":
                step("svg", animated_svg, video, out_dir / EXPORT_NAMES["svg"])
            elif f == "lottie":
                step("lottie", export_lottie, video, out_dir / EXPORT_NAMES["lottie"])
            elif f == "svg_frames":
                bar.set_postfix_str(f)
                frame_svgs(video, out_dir / EXPORT_NAMES["svg_frames"])
                out["svg_frames"] = out_dir / EXPORT_NAMES["svg_frames"]
                bar.update()
            elif f == "png":
                bar.set_postfix_str(f)
                assert sketch is not None  # rendered above for "png"
                write_png_frames(sketch, out_dir / EXPORT_NAMES["png"])
                out["png"] = out_dir / EXPORT_NAMES["png"]
                bar.update()
            elif f in _MOVIES:
                step(f, _MOVIES[f], sketch, out_dir / EXPORT_NAMES[f], fps=video.fps)

        if frames is not None:
            for f in movies:
                step(f"input_{f}", _MOVIES[f], frames, out_dir / EXPORT_NAMES[f"input_{f}"],
                     fps=video.fps)  # fmt: skip
            for f in movies:
                step(f"overlay_{f}", _MOVIES[f], over, out_dir / EXPORT_NAMES[f"overlay_{f}"],
                     fps=video.fps)  # fmt: skip
        if "preview" in fmts:
            step("preview", write_image, out_dir / EXPORT_NAMES["preview"],
                 contact_sheet(video, frames).clamp(0, 1))  # fmt: skip
        if "html" in fmts:
            original = _page_media(out, "input") if frames is not None else None
            overlay = _page_media(out, "overlay") if frames is not None else None
            step("html", html_page, out_dir, original=original, overlay=overlay, video=video,
                 filename=EXPORT_NAMES["html"])  # fmt: skip
    return out


def _page_media(out: dict[str, Path], prefix: str) -> list[str] | None:
    """The page's files for the input or overlay panel: what a browser can seek, best first."""
    mp4, webm, gif = (f"{prefix}_{f}" for f in ("mp4", "webm", "gif"))
    h264 = mp4 in out and (mp4_codec(out[mp4]) or "").startswith("avc1")
    videos = ([mp4] if h264 else []) + ([webm] if webm in out else [])
    keys = videos or [k for k in (gif, mp4) if k in out][:1]
    return [out[k].name for k in keys] or None


def _part(video: SketchVideo, frames: list[int] | slice) -> SketchVideo:
    """The sketch video of some of ``video``'s frames (fills and the rest of ``meta`` kept)."""
    return dataclasses.replace(video, points=video.points[frames], widths=video.widths[frames])


def export_streamed(
    video: SketchVideo,
    out_dir: str | os.PathLike,
    *,
    frames: Callable[[int, int], torch.Tensor] | None = None,
    formats: Iterable[str] | str = STREAMED_FORMATS,
    chunk: int = 50,
    scale: float = 1.0,
    overlay_opacity: float = 1.0,
    progress: bool = True,
) -> dict[str, Path]:
    """:func:`export_all` for long videos: frames rendered and read ``chunk`` at a time.

    The outputs are those of :func:`export_all` (same names, same content) but the GIFs,
    and memory follows ``chunk``, not the video's length: the PNG frames and the MP4 and WebM
    movies (sketch, input, overlay) are written a chunk of frames at a time
    (:class:`~vecsketch.export.previews.MovieWriter`), the contact sheet reads just its frames.

    Args:
        video: points (T, N, 4, 2) on an H x W canvas (fills in ``meta`` honoured).
        out_dir: output folder (created).
        frames: ``frames(start, stop)`` returns the input frames ``start:stop`` as
            (stop - start, 3, H, W) float in [0, 1] (e.g. ``lambda a, b: reader.read(a, b).frames``
            with a :class:`~vecsketch.video.ClipReader`), for the input and overlay movies and
            the contact sheet; None leaves them out.
        formats: names from :data:`STREAMED_FORMATS` (or one comma-separated string).
        chunk: frames rendered (and read) at a time.
        scale, overlay_opacity, progress: as in :func:`export_all`.
    Returns:
        {key: path} for everything written.
    """
    require_video("video", video)
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not scale > 0:
        raise ValueError(f"scale must be a float > 0, got {scale!r}")
    chunk = require_positive_int("chunk", chunk)
    if frames is not None and not callable(frames):
        raise TypeError(
            f"frames must be a callable (start, stop) -> frames, got {describe(frames)}"
        )
    fmts = _formats(formats, frames is not None)
    if "gif" in fmts:
        raise ValueError("formats: 'gif' is not written by export_streamed (a GIF is assembled "
                         "from every frame in memory); use export_all for short videos")  # fmt: skip
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    T, H, W = video.num_frames, video.height, video.width

    def read(a: int, b: int) -> torch.Tensor:
        assert frames is not None  # read only where frames were given
        got = frames(a, b)
        if not isinstance(got, torch.Tensor) or tuple(got.shape) != (b - a, 3, H, W):
            raise ValueError(f"frames({a}, {b}) must return ({b - a}, 3, {H}, {W}) frames, got "
                             f"{describe(got)}")  # fmt: skip
        return got

    movies = [f for f in ("mp4", "webm") if f in fmts]
    out: dict[str, Path] = {}
    for f in fmts:  # the vector outputs hold the whole (small) video
        if f == "npz":
            out["npz"] = video.save(out_dir / EXPORT_NAMES["npz"])
        elif f == "svg":
            out["svg"] = animated_svg(video, out_dir / EXPORT_NAMES["svg"])
        elif f == "lottie":
            out["lottie"] = export_lottie(video, out_dir / EXPORT_NAMES["lottie"])
        elif f == "svg_frames":
            frame_svgs(video, out_dir / EXPORT_NAMES["svg_frames"])
            out["svg_frames"] = out_dir / EXPORT_NAMES["svg_frames"]
    writers: dict[str, MovieWriter] = {}
    for f in movies:
        writers[f] = MovieWriter(out_dir / EXPORT_NAMES[f], fps=video.fps)
        if frames is not None:
            for p in ("input", "overlay"):
                writers[f"{p}_{f}"] = MovieWriter(out_dir / EXPORT_NAMES[f"{p}_{f}"], fps=video.fps)
    try:
        starts = range(0, T, chunk) if (writers or "png" in fmts) else range(0)
        for a in tqdm(starts, desc="export", unit="chunk", disable=not progress):
            b = min(a + chunk, T)
            part = _part(video, slice(a, b))
            sketch = render(part, scale=scale)
            if "png" in fmts:
                write_png_frames(sketch, out_dir / EXPORT_NAMES["png"], first=a, total=T)
            for f in movies:
                writers[f].write(sketch)
            if frames is not None and movies:
                pics = read(a, b)
                over = overlay_frames(part, pics, opacity=overlay_opacity)
                for f in movies:
                    writers[f"input_{f}"].write(pics)
                    writers[f"overlay_{f}"].write(over)
        for key in [*movies, *(f"{p}_{f}" for p in ("input", "overlay") for f in movies)]:
            if key in writers:
                out[key] = writers[key].close()
    except BaseException:
        for w in writers.values():  # the unfinished movies leave no file (closed ones stay)
            w.__exit__(RuntimeError, RuntimeError("export failed"), None)
        raise
    if "png" in fmts:
        out["png"] = out_dir / EXPORT_NAMES["png"]
    if "preview" in fmts:
        k = min(3, T)  # contact_sheet's default rows, the same frames
        idx = sorted({round(i * (T - 1) / max(k - 1, 1)) for i in range(k)})
        sheet_pics = torch.cat([read(i, i + 1) for i in idx]) if frames is not None else None
        out["preview"] = write_image(out_dir / EXPORT_NAMES["preview"],
                                     contact_sheet(_part(video, idx), sheet_pics).clamp(0, 1))  # fmt: skip
    if "html" in fmts:
        original = _page_media(out, "input") if frames is not None else None
        overlay = _page_media(out, "overlay") if frames is not None else None
        out["html"] = html_page(out_dir, original=original, overlay=overlay, video=video,
                                filename=EXPORT_NAMES["html"])  # fmt: skip
    return out

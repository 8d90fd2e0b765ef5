"""Raster previews: PNG frames, MP4, WebM and GIF, drawn by our own rasterizer.

Every writer takes a *source*: a :class:`SketchVideo` (rendered with
:func:`vecsketch.export.render`, fills included, at ``scale`` over ``background``) or already
rendered frames (T, 3, H, W) float in [0, 1] (then ``fps`` is required for the movies, and
``scale``/``background`` must stay at their defaults). Files are written atomically.

Codecs:

- ``.mp4``: H.264 (High profile, yuv420p, ``+faststart``: the index first, so a browser starts
  playing before the whole file is read), by ``imageio-ffmpeg`` (a dependency of vecsketch: its
  wheel ships an ffmpeg binary with libx264); raw RGB frames are piped to it. Plays in every
  browser, phone and desktop player. Should the encoder be missing anyway (installed with
  ``--no-deps``, or a platform without a bundled binary), the file is MPEG-4 Part 2 (``mp4v``,
  what the ``opencv-python-headless`` wheels encode: they have no H.264 encoder), which desktop
  players play but Chromium and Firefox do not; one warning per process says why and names the
  install command. ``codec=`` picks one explicitly; :func:`mp4_codec` reads back
  which one a file holds.
- ``.webm``: VP8 (``VP80``, OpenCV). Plays in every current browser.
- ``.gif``: Pillow, adaptive 256-colour palette per frame, looping. GIF delays are whole
  centiseconds, so frame t starts at round(100 t / fps) cs (no drift over the loop); Pillow merges
  identical consecutive frames into one longer frame.

Both video codecs need even sizes: an odd height or width is padded by one pixel (the last
row/column repeated), since OpenCV would otherwise crop silently.

Frame rates: players take a movie of :data:`MOVIE_FPS_RANGE` fps and a GIF of
:data:`GIF_FPS_RANGE` fps (delays of 2 to 65535 cs: browsers slow a 0- or 1-cs delay down to
10 cs). A rate outside them (a 1000 fps camera, a 0.001 fps time lapse) is written as the
nearest rate players take, every frame kept (:func:`playable_fps`), and one warning says so.
"""

from __future__ import annotations

import contextlib
import logging
import os
import struct
import subprocess
import sys
import tempfile
import warnings
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vecsketch._checks import describe, require_float, require_positive_int, require_tensor
from vecsketch.atomic import atomic_target
from vecsketch.export.frame_svg import frame_names
from vecsketch.export.render import render
from vecsketch.sketch_video import SketchVideo
from vecsketch.video import to_uint8

__all__ = [
    "write_png_frames", "write_mp4", "write_webm", "write_gif", "gif_durations", "mp4_codec",
    "MP4_CODECS", "MovieWriter", "playable_fps", "preview_rates", "MOVIE_FPS_RANGE",
    "GIF_FPS_RANGE",
]  # fmt: skip

Source = SketchVideo | torch.Tensor

#: ``codec=`` values of :func:`write_mp4`: "auto" is H.264 when imageio-ffmpeg is installed.
MP4_CODECS = ("auto", "h264", "mp4v")
_INSTALL = "pip install imageio-ffmpeg (or: pip install 'vecsketch[video]')"
_log = logging.getLogger("vecsketch")
_state = {"told_mp4v": False}  # the mp4v fallback is reported once per process

#: Frame rates (fps) at which MP4 and WebM previews are written: what players (and OpenCV's
#: mp4v and VP8 writers, which refuse 0.001 and 1e5) take.
MOVIE_FPS_RANGE = (0.1, 240.0)
#: Frame rates of GIF previews: delays of 2 to 65535 centiseconds.
GIF_FPS_RANGE = (100.0 / 65535.0, 50.0)
_FPS_RANGES = {"movie": MOVIE_FPS_RANGE, "gif": GIF_FPS_RANGE}


def playable_fps(fps: float, kind: str = "movie") -> float:
    """The rate a preview of ``fps`` frames per second is written at: ``fps`` itself inside the
    range players take (``kind`` "movie": :data:`MOVIE_FPS_RANGE`, "gif":
    :data:`GIF_FPS_RANGE`), else the range's nearer end (``inf`` -> its top).

    Raises ``ValueError`` for a rate that is not a number > 0 (NaN, 0, negative).
    """
    if kind not in _FPS_RANGES:
        raise ValueError(f"kind must be 'movie' or 'gif', got {kind!r}")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
        raise ValueError(f"fps must be a number > 0, got {fps!r}")
    lo, hi = _FPS_RANGES[kind]
    return float(min(max(float(fps), lo), hi))


def preview_rates(fps: float) -> tuple[float, float]:
    """The rates previews of a ``fps`` video are written at: (MP4 and WebM, GIF), each
    :func:`playable_fps`. When either differs from ``fps`` a warning says so; the text
    depends on ``fps`` alone, so a run that writes many previews shows it once."""
    movie, gif = playable_fps(fps, "movie"), playable_fps(fps, "gif")
    if movie != fps or gif != fps:
        warnings.warn(
            f"{fps:g} fps is outside what players take (movies {MOVIE_FPS_RANGE[0]:g}-"
            f"{MOVIE_FPS_RANGE[1]:g} fps, GIFs {GIF_FPS_RANGE[0]:.3g}-{GIF_FPS_RANGE[1]:g} fps): "
            f"the previews are written at {movie:g} fps (MP4, WebM) and {gif:.3g} fps (GIF), "
            "every frame kept",
            UserWarning,
            stacklevel=1,  # one place for every preview: Python shows the warning once
        )
    return movie, gif


def _written_rate(fps: float, kind: str) -> float:
    movie, gif = preview_rates(fps)
    return movie if kind == "movie" else gif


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
        rate: float | None = source.fps if fps is None else fps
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
    first: int = 0,
    total: int | None = None,
) -> list[Path]:
    """Write one PNG per frame, ``folder/frame_00000.png`` ...

    Args:
        source: a SketchVideo (T frames) or frames (T, 3, H, W) in [0, 1].
        folder: output folder (created).
        scale: render scale (SketchVideo only; vector).
        background: as in :func:`vecsketch.render_strokes` (SketchVideo only).
        prefix: file name prefix.
        first, total: the frames are frames ``first .. first + T - 1`` of a video of ``total``
            frames (default ``first + T``), named as that video's (a long video written a chunk
            at a time).
    Returns:
        T paths; each PNG is H' x W' RGB, 8 bit.
    """
    from PIL import Image

    arr, _ = _frames(source, None, scale, background, need_fps=False)
    first = require_positive_int("first", first, minimum=0)
    total = first + len(arr) if total is None else require_positive_int("total", total)
    if first + len(arr) > total:
        raise ValueError(f"frames {first}..{first + len(arr) - 1} do not fit a video of total="
                         f"{total} frames")  # fmt: skip
    folder = Path(folder)
    out = []
    names = frame_names(total, prefix, ".png")[first : first + len(arr)]
    for im, name in zip(arr, names, strict=True):
        with atomic_target(folder / name) as tmp:
            Image.fromarray(im).save(tmp, format="PNG")
        out.append(folder / name)
    return out


@contextlib.contextmanager
def _quiet_native_stderr() -> Iterator[None]:
    """Silence C-level stderr: OpenCV's FFmpeg backend prints a harmless fourcc-tag notice for
    WebM (it then picks the right tag itself) that no log level turns off."""
    # The process's file descriptor 2, where C code writes, whatever sys.stderr is now (a
    # test's capture, a notebook's stream) and whether or not it has a fileno.
    fd = 2
    with contextlib.suppress(Exception):
        sys.stderr.flush()
    try:
        saved = os.dup(fd)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), fd)
            yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)


def _even(arr: np.ndarray) -> np.ndarray:
    """Pad (T, H, W, 3) to even H and W by repeating the last row/column (yuv420p needs it)."""
    if arr.shape[1] % 2 or arr.shape[2] % 2:
        arr = np.pad(
            arr, ((0, 0), (0, arr.shape[1] % 2), (0, arr.shape[2] % 2), (0, 0)), mode="edge"
        )
    return arr


class _CvSink:
    """Frames into an OpenCV VideoWriter (``fourcc``: mp4v, VP80, ...)."""

    def __init__(self, tmp: Path, path: Path, fps: float, size: tuple[int, int], fourcc: str):
        import cv2

        h, w = size
        with _quiet_native_stderr():
            self.writer = cv2.VideoWriter(
                str(tmp), cv2.VideoWriter_fourcc(*fourcc), float(fps), (w, h)  # type: ignore[attr-defined]
            )
        if not self.writer.isOpened():
            raise ValueError(
                f"OpenCV cannot write {fourcc!r} video to {path} (this OpenCV build lacks the "
                "encoder; use write_gif or write_png_frames)"
            )

    def write(self, im: np.ndarray) -> None:
        self.writer.write(np.ascontiguousarray(im[..., ::-1]))  # OpenCV wants BGR

    def close(self, ok: bool) -> None:
        self.writer.release()


class _FfmpegSink:
    """Raw RGB frames piped to the ``video`` extra's ffmpeg, encoded as H.264."""

    def __init__(self, tmp: Path, path: Path, fps: float, size: tuple[int, int], exe: str):
        h, w = size
        rate = Fraction(fps).limit_denominator(1_001_000)  # exact for 12, 24, 30000/1001 ...
        gop = max(1, round(fps))  # a key frame every second: the viewer seeks frame by frame
        cmd = [exe, "-hide_banner", "-loglevel", "error", "-y",
               "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}",
               "-framerate", f"{rate.numerator}/{rate.denominator}", "-i", "pipe:0",
               "-an", "-c:v", "libx264", "-preset", "medium", "-crf", "18", "-g", str(gop),
               "-pix_fmt", "yuv420p", "-movflags", "+faststart", "-f", "mp4", str(tmp)]  # fmt: skip
        self.path, self.exe = path, exe
        # stderr goes to a file, not a pipe: a full pipe would block ffmpeg while we write.
        self.err = tempfile.TemporaryFile()
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                     stderr=self.err)  # fmt: skip
        self.broken = False

    def write(self, im: np.ndarray) -> None:
        if self.broken:
            return
        assert self.proc.stdin is not None  # Popen(stdin=PIPE)
        try:
            self.proc.stdin.write(np.ascontiguousarray(im).tobytes())
        except BrokenPipeError:  # ffmpeg quit early; its message is read at close
            self.broken = True

    def close(self, ok: bool) -> None:
        assert self.proc.stdin is not None  # Popen(stdin=PIPE)
        try:
            with contextlib.suppress(BrokenPipeError):
                self.proc.stdin.close()
            if not ok:
                self.proc.kill()
            code = self.proc.wait()
            self.err.seek(0)
            message = self.err.read().decode("utf-8", "replace").strip()
        finally:
            self.err.close()
        if ok and code != 0:
            raise RuntimeError(
                f"ffmpeg ({self.exe}) failed to write H.264 to {self.path} (exit {code}): "
                f"{message[-1000:] or 'no message'}"
            )


class MovieWriter:
    """A movie written a chunk of frames at a time, so a long video never has to be in memory.

    ``.mp4``/``.m4v``: as :func:`write_mp4` (``codec``); ``.webm``: VP8 as :func:`write_webm`.
    The file appears, complete, at :meth:`close` (atomically: an error or an interruption
    leaves any earlier file of that name as it was). Odd sizes are padded to even ones.

        with MovieWriter("out/sketch.mp4", fps=24) as movie:
            for chunk in chunks:           # (t, 3, H, W) float in [0, 1]
                movie.write(chunk)

    Args:
        path: the output file (``.mp4``, ``.m4v`` or ``.webm``).
        fps: frame rate (> 0); written as :func:`playable_fps` (``self.fps``), with a warning
            when that differs.
        codec: for ``.mp4``, one of :data:`MP4_CODECS`.
    """

    def __init__(self, path: str | os.PathLike, *, fps: float, codec: str = "auto") -> None:
        path = _suffix("path", path, (".mp4", ".m4v", ".webm"))
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
            raise ValueError(f"fps must be a number > 0, got {fps!r}")
        if codec not in MP4_CODECS:
            raise ValueError(f"codec must be one of {', '.join(MP4_CODECS)}, got {codec!r}")
        self.path, self.fps = path, _written_rate(float(fps), "movie")
        self._kind = ("cv2", "VP80") if path.suffix.lower() == ".webm" else _mp4_backend(codec)
        self._stack: contextlib.ExitStack | None = None
        self._sink: Any = None
        self._size: tuple[int, int] | None = None
        self.frames = 0

    def __enter__(self) -> MovieWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self._abort()

    def write(self, frames: torch.Tensor) -> None:
        """Append frames (t, 3, H, W) float in [0, 1] (every chunk of the same size)."""
        require_float("frames", require_tensor("frames", frames))
        if frames.dim() != 4 or frames.shape[1] != 3:
            raise ValueError(f"frames must have shape (t, 3, H, W), got {tuple(frames.shape)}")
        self.write_uint8(to_uint8(frames))

    def write_uint8(self, arr: np.ndarray) -> None:
        """Append frames (t, H, W, 3) uint8."""
        if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
            raise ValueError(f"frames must be (t, H, W, 3) uint8, got {arr.dtype} {arr.shape}")
        if self._size is None:
            self._open(arr.shape[1:3])
        elif arr.shape[1:3] != self._size:
            raise ValueError(f"every chunk must have frames of {self._size[1]}x{self._size[0]}, "
                             f"got {arr.shape[2]}x{arr.shape[1]}")  # fmt: skip
        try:
            for im in _even(arr):
                self._sink.write(im)
        except BaseException:
            self._abort()
            raise
        self.frames += len(arr)

    def close(self) -> Path:
        """Finish the file and put it in place; returns its path."""
        if self._stack is None:
            raise ValueError(f"no frames were written to {self.path}")
        stack, self._stack = self._stack, None
        try:
            self._sink.close(ok=True)
        except BaseException as exc:
            stack.__exit__(type(exc), exc, exc.__traceback__)
            raise
        stack.close()  # fsync and rename into place
        return self.path

    def _open(self, size: tuple[int, int]) -> None:
        self._size = (size[0], size[1])
        even = (size[0] + size[0] % 2, size[1] + size[1] % 2)
        self._stack = contextlib.ExitStack()
        tmp = self._stack.enter_context(atomic_target(self.path))
        try:
            kind, arg = self._kind
            sink = _CvSink if kind == "cv2" else _FfmpegSink
            self._sink = sink(tmp, self.path, self.fps, even, arg)
        except BaseException as exc:
            stack, self._stack = self._stack, None
            stack.__exit__(type(exc), exc, exc.__traceback__)
            raise

    def _abort(self) -> None:
        if self._stack is None:
            return
        stack, self._stack = self._stack, None
        with contextlib.suppress(Exception):
            self._sink.close(ok=False)
        err = RuntimeError("aborted")
        stack.__exit__(type(err), err, None)  # removes the temporary file


def _mp4_backend(codec: str) -> tuple[str, str]:
    """("ffmpeg", exe) for H.264, or ("cv2", "mp4v"), as ``codec`` and the installed extras say."""
    exe = _ffmpeg_exe() if codec != "mp4v" else None
    if exe is not None:
        return "ffmpeg", exe
    if codec == "h264":
        raise ImportError(f"codec='h264' needs {_missing_encoder()}")
    if codec == "auto" and not _state["told_mp4v"]:
        _state["told_mp4v"] = True  # once per process: a run writes several movies
        _log.warning(
            "vecsketch: writing .mp4 as MPEG-4 Part 2 (mp4v), which browsers and phones do not "
            "play: H.264 needs %s",
            _missing_encoder(),
        )
    return "cv2", "mp4v"


def _missing_encoder() -> str:
    """Why there is no H.264 encoder, and what installs or configures one."""
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return f"imageio-ffmpeg, which is not installed: {_INSTALL}"
    return ("imageio-ffmpeg's ffmpeg binary, which this platform's imageio-ffmpeg lacks: set "
            "IMAGEIO_FFMPEG_EXE to an ffmpeg built with libx264")  # fmt: skip


def _ffmpeg_exe() -> str | None:
    """The ffmpeg binary of the ``video`` extra (imageio-ffmpeg), or None without it."""
    try:
        import imageio_ffmpeg
    except ImportError:
        return None
    try:
        return imageio_ffmpeg.get_ffmpeg_exe()
    except RuntimeError:  # a platform without a bundled binary and no ffmpeg configured
        return None


def _mp4_boxes(data: bytes, start: int, end: int) -> Iterator[tuple[bytes, int, int]]:
    """(type, payload start, payload end) of each ISO-BMFF box in ``data[start:end]``."""
    pos = start
    while pos + 8 <= end:
        size, kind = struct.unpack(">I4s", data[pos : pos + 8])
        head = 8
        if size == 1:
            if pos + 16 > end:
                return
            size = struct.unpack(">Q", data[pos + 8 : pos + 16])[0]
            head = 16
        elif size == 0:
            size = end - pos
        if size < head or pos + size > end:
            return
        yield kind, pos + head, pos + size
        pos += size


def _child(data: bytes, start: int, end: int, kind: bytes) -> tuple[int, int] | None:
    for k, a, b in _mp4_boxes(data, start, end):
        if k == kind:
            return a, b
    return None


def _top_level_moov(path: Path) -> bytes | None:
    with open(path, "rb") as f:
        while True:
            head = f.read(8)
            if len(head) < 8:
                return None
            size, kind = struct.unpack(">I4s", head)
            skip = 8
            if size == 1:
                size = struct.unpack(">Q", f.read(8))[0]
                skip = 16
            if kind == b"moov":
                return f.read(size - skip) if size else f.read()
            if size == 0 or size < skip:
                return None
            f.seek(size - skip, os.SEEK_CUR)


def mp4_codec(path: str | os.PathLike) -> str | None:
    """The codec of the first video track of an MP4 file, as an RFC 6381 ``codecs`` value.

    Reads the sample description (``moov/trak/mdia/minf/stbl/stsd``) without decoding:
    ``"avc1.PPCCLL"`` for H.264 (profile, constraint flags and level in hex, from ``avcC``, as
    a browser's ``type="video/mp4; codecs=..."`` wants it), otherwise the sample entry's
    four-character code (``"mp4v"``: MPEG-4 Part 2). None when the file has no video track or
    is not an MP4. Raises ``FileNotFoundError`` when ``path`` does not exist.
    """
    moov = _top_level_moov(Path(path))
    if moov is None:
        return None
    for kind, a, b in _mp4_boxes(moov, 0, len(moov)):
        if kind != b"trak":
            continue
        mdia = _child(moov, a, b, b"mdia")
        hdlr = mdia and _child(moov, *mdia, b"hdlr")
        if not hdlr or moov[hdlr[0] + 8 : hdlr[0] + 12] != b"vide":  # version/flags, pre_defined
            continue
        box = mdia
        for name in (b"minf", b"stbl", b"stsd"):
            box = box and _child(moov, *box, name)
        if not box or box[1] - box[0] < 16:
            continue
        entry_start, entry_end = box[0] + 8, box[1]  # after version/flags and entry count
        entry = next(_mp4_boxes(moov, entry_start, entry_end), None)
        if entry is None:
            continue
        code = entry[0].decode("latin-1")
        if code in ("avc1", "avc3"):
            # VisualSampleEntry has 78 bytes of fields before its child boxes (ISO 14496-12).
            avcc = _child(moov, entry[1] + 78, entry[2], b"avcC")
            if avcc and avcc[1] - avcc[0] >= 4:
                return code + "." + moov[avcc[0] + 1 : avcc[0] + 4].hex()
        return code
    return None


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
    codec: str = "auto",
) -> Path:
    """Write an ``.mp4``: H.264 with the ``video`` extra, else MPEG-4 Part 2 (see module doc).

    Args:
        source: a SketchVideo or frames (T, 3, H, W) in [0, 1].
        path: output file ending in ``.mp4``.
        fps: frame rate (default the video's; required for frames).
        scale, background: rendering options (SketchVideo only).
        codec: one of :data:`MP4_CODECS`: "auto" (H.264 when ``imageio-ffmpeg`` is installed,
            otherwise mp4v and a log line once), "h264" (``ImportError`` without it) or "mp4v".
    Returns:
        The path. T frames of H' x W' (rounded up to even sizes).
    """
    path = _suffix("path", path, (".mp4", ".m4v"))
    if codec not in MP4_CODECS:
        raise ValueError(f"codec must be one of {', '.join(MP4_CODECS)}, got {codec!r}")
    arr, rate = _frames(source, fps, scale, background, need_fps=True)
    with MovieWriter(path, fps=rate, codec=codec) as movie:
        movie.write_uint8(arr)
    return path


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
    with MovieWriter(path, fps=rate) as movie:
        movie.write_uint8(arr)
    return path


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
        fps: frame rate (default the video's; required for frames). GIF timing has 10-ms steps;
            a rate outside :data:`GIF_FPS_RANGE` is written as :func:`playable_fps` (a warning).
        scale, background: rendering options (SketchVideo only).
        loop: number of loops, 0 = forever.
    Returns:
        The path. H' x W'; up to T frames (identical consecutive frames are merged).
    """
    from PIL import Image

    path = _suffix("path", path, (".gif",))
    arr, rate = _frames(source, fps, scale, background, need_fps=True)
    durations = gif_durations(len(arr), _written_rate(rate, "gif"))
    images = [Image.fromarray(im) for im in arr]
    with atomic_target(path) as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                       duration=durations, loop=loop)  # fmt: skip
    return path

"""Video input: a clip of RGB frames with optional foreground masks.

:func:`load_clip` reads a folder of frames (jpg/png/..., sorted by file name) or a video file
(anything OpenCV decodes: mp4, avi, mov, ...), optionally with a folder of masks, and applies the
preprocessing of Sketch Video Synthesis: the first ``max_frames`` frames, a square crop around the
union of the masks with a white background outside the mask (``crop="mask"``) and a resize.
:class:`ClipReader` reads the same frames a chunk at a time (long clips: memory follows the
chunk, not the clip).

A :class:`Clip` is a plain dataclass of tensors; :func:`vecsketch.data.synthetic_clip` returns one
too, with ground-truth motion attached. Conventions: frames ``(T, 3, H, W)`` float in [0, 1],
masks ``(T, 1, H, W)`` bool, pixel (i, j) has its centre at (x, y) = (j + 0.5, i + 0.5).
"""

from __future__ import annotations

import base64
import contextlib
import html
import io
import logging
import math
import os
import re
import tempfile
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vecsketch._checks import describe, require_float, require_positive_int, require_tensor
from vecsketch._opencv import require_cv2
from vecsketch.atomic import atomic_target

#: What needs OpenCV here, for its install hint.
_OPENCV_FOR = "reading videos and resizing frames"

__all__ = [
    "IMAGE_EXTENSIONS", "DEFAULT_FPS", "MAX_IMAGE_PIXELS", "Clip", "ClipReader", "load_clip",
    "mask_square", "crop_pad", "to_uint8", "write_video", "write_image", "read_image",
    "ClipInfo", "probe_clip", "available_memory", "format_bytes",
]  # fmt: skip

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
DEFAULT_FPS = 24.0
#: Largest picture read (frame, mask, background, video frame), in pixels (width x height), as
#: Pillow's default: a file whose header claims more is refused before anything is decoded.
MAX_IMAGE_PIXELS = 89_478_485
_log = logging.getLogger("vecsketch")


@dataclass
class Clip:
    """A short video held in memory.

    - ``frames``: (T, 3, H, W) float32/float64 RGB in [0, 1].
    - ``masks``: (T, 1, H, W) bool foreground masks, or None.
    - ``fps``: frames per second (used when writing videos).
    - ``source``: where the clip came from (a path, or ``"synthetic(...)"``).
    - ``foreground_affine``: (T, 2, 3) float64 or None. Ground truth for synthetic clips: the map
      from the object's own coordinates to pixel coordinates of frame t, so a foreground point at
      pixel x in frame t is at ``A_t' A_t^-1 x`` in frame t'.
    - ``background_affine``: (T, 2, 3) float64 or None, the same for the background (camera).
    """

    frames: torch.Tensor
    masks: torch.Tensor | None = None
    fps: float = DEFAULT_FPS
    source: str = ""
    foreground_affine: torch.Tensor | None = None
    background_affine: torch.Tensor | None = None

    def __post_init__(self) -> None:
        frames = require_float("frames", require_tensor("frames", self.frames))
        if frames.dim() != 4 or frames.shape[1] != 3 or frames.shape[0] < 1:
            raise ValueError(
                f"frames must have shape (T, 3, H, W) with T >= 1, got {describe(frames)}"
            )
        t, _, h, w = frames.shape
        if self.masks is not None:
            masks = require_tensor("masks", self.masks)
            if masks.dtype != torch.bool:
                raise TypeError(f"masks must be a bool tensor, got dtype {masks.dtype}")
            if tuple(masks.shape) != (t, 1, h, w):
                raise ValueError(f"masks must have shape {(t, 1, h, w)}, got {tuple(masks.shape)}")
            if masks.device != frames.device:
                raise ValueError(f"masks are on {masks.device} but frames on {frames.device}")
        for name in ("foreground_affine", "background_affine"):
            a = getattr(self, name)
            if a is not None:
                require_tensor(name, a)
                if tuple(a.shape) != (t, 2, 3):
                    raise ValueError(f"{name} must have shape {(t, 2, 3)}, got {tuple(a.shape)}")
        _require_fps("fps", self.fps)

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def height(self) -> int:
        return int(self.frames.shape[2])

    @property
    def width(self) -> int:
        return int(self.frames.shape[3])

    @property
    def has_masks(self) -> bool:
        return self.masks is not None

    @property
    def empty_masks(self) -> list[int]:
        """The frames whose mask has no foreground pixel (``[]`` without masks)."""
        if self.masks is None:
            return []
        return (~self.masks.flatten(1).any(1)).nonzero().flatten().tolist()

    def subclip(self, start: int = 0, stop: int | None = None) -> Clip:
        """Frames ``start:stop`` (ground truth sliced along)."""
        sl = slice(start, stop)

        def cut(x: torch.Tensor | None) -> torch.Tensor | None:
            return None if x is None else x[sl]

        if len(self.frames[sl]) == 0:
            raise ValueError(f"subclip({start}, {stop}) of a {len(self)}-frame clip is empty")
        return replace(
            self,
            frames=self.frames[sl],
            masks=cut(self.masks),
            foreground_affine=cut(self.foreground_affine),
            background_affine=cut(self.background_affine),
        )

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Clip:
        """The clip with its frames on ``device`` in ``dtype`` (float32 or float64) and its masks
        on ``device`` (still bool); the ground-truth affines stay float64 on the CPU. Returns
        ``self`` when nothing changes (like ``Tensor.to``), else a new clip: this one is not
        modified.

        Example:
            >>> import torch
            >>> from vecsketch.data import synthetic_clip
            >>> clip = synthetic_clip(frames=2, size=16)
            >>> clip.to(dtype=torch.float64).frames.dtype, clip.to("cpu") is clip
            (torch.float64, True)
        """
        device = self.frames.device if device is None else torch.device(device)
        dtype = self.frames.dtype if dtype is None else dtype
        if dtype not in (torch.float32, torch.float64):
            raise TypeError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        if self.frames.device == device and self.frames.dtype == dtype:
            return self
        return replace(
            self,
            frames=self.frames.to(device=device, dtype=dtype),
            masks=None if self.masks is None else self.masks.to(device),
        )

    #: Frames in the notebook strip, and their displayed height in pixels (at most).
    _STRIP_FRAMES = 6
    _STRIP_HEIGHT = 96

    def _repr_html_(self) -> str:
        """A strip of a few evenly spaced frames, inline PNGs (downscaled), in a notebook."""
        from PIL import Image

        T = self.num_frames
        k = min(self._STRIP_FRAMES, T)
        idx = sorted({round(i * (T - 1) / max(k - 1, 1)) for i in range(k)})
        f = min(1.0, self._STRIP_HEIGHT / self.height)
        size = (max(1, round(self.width * f)), max(1, round(self.height * f)))
        imgs = []
        for t in idx:
            im = Image.fromarray(np.ascontiguousarray(to_uint8(self.frames[t])))
            if im.size != size:
                im = im.resize(size, Image.Resampling.LANCZOS)  # downscale, antialiased
            buf = io.BytesIO()
            im.save(buf, format="PNG")
            uri = "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")
            imgs.append(f'<img src="{uri}" width="{size[0]}" height="{size[1]}" '
                        f'alt="frame {t}" title="frame {t}" style="margin-right:2px">')  # fmt: skip
        about = f"Clip: {T} frames, {self.width}x{self.height}, {self.fps:g} fps"
        about += ", with masks" if self.has_masks else ", no masks"
        if self.source:
            about += f", from {self.source}"
        about += "; frames " + ", ".join(str(t) for t in idx)
        return (f'<div class="vecsketch-clip" style="font:12px sans-serif">'
                f'<div style="white-space:nowrap;overflow-x:auto">{"".join(imgs)}</div>'
                f"<div>{html.escape(about)}</div></div>")  # fmt: skip


# ----------------------------------------------------------------------------- reading


def _list_images(folder: Path, what: str) -> list[Path]:
    if not folder.exists():
        raise FileNotFoundError(f"{what} folder not found: {folder}")
    if not folder.is_dir():
        raise NotADirectoryError(f"{what} must be a folder of images, got a file: {folder}")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
    if not files:
        raise ValueError(f"no {what} found in {folder} (looked for {', '.join(IMAGE_EXTENSIONS)})")
    return files


def _checked_source(source, max_frames, fps):
    """The source path, ``max_frames`` and ``fps`` checked as every reader checks them, before
    anything is opened (a missing source is a ``FileNotFoundError`` naming it)."""
    src = _require_source(source)
    if max_frames is not None:
        max_frames = require_positive_int("max_frames", max_frames)
    if fps is not None:
        fps = _require_fps("fps", fps)
    if not src.exists():
        raise FileNotFoundError(f"clip source not found: {src}")
    return src, max_frames, fps


def _require_source(source: object) -> Path:
    if isinstance(source, bool) or not isinstance(source, (str, os.PathLike)):
        raise TypeError(
            f"source must be a folder of frames or a video file (a path), got {describe(source)}"
        )
    return Path(source)


def _require_fps(name: str, fps: object) -> float:
    """A frame rate: a finite number > 0 (what plays it is the previews' business)."""
    if isinstance(fps, bool) or not isinstance(fps, (int, float, np.floating)) or not (
        math.isfinite(fps) and fps > 0
    ):
        raise ValueError(f"{name} must be a finite number > 0 (frames per second), got {fps!r}")
    return float(fps)


@contextlib.contextmanager
def _decoder_log(path: Path) -> Iterator[list[str]]:
    """Capture what the decoder (OpenCV's FFmpeg backend) prints on the process's stderr (file
    descriptor 2) while the block runs, instead of letting it through raw; the lines are logged
    at debug level (logger "vecsketch") and left in the yielded list."""
    lines: list[str] = []
    try:
        saved = os.dup(2)
    except OSError:  # no stderr to capture
        yield lines
        return
    with contextlib.suppress(Exception):
        import sys

        sys.stderr.flush()
    with tempfile.TemporaryFile() as f:
        os.dup2(f.fileno(), 2)
        try:
            yield lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            f.seek(0)
            text = f.read().decode("utf-8", "replace")
            lines.extend(line.strip() for line in text.splitlines() if line.strip())
            for line in lines:
                _log.debug("decoder (%s): %s", path.name, line)


def _warn_truncated(path: Path, decoded: int, promised: int) -> None:
    # One frame of slack: containers that estimate the count from the duration round it.
    if promised > decoded + 1:
        warnings.warn(
            f"video {path}: decoded {decoded} of the {promised} frames its header promises (the "
            f"file is truncated or damaged); using those {decoded}",
            UserWarning,
            stacklevel=3,
        )


class _ImageTooLarge(ValueError):
    """A picture whose header claims more than MAX_IMAGE_PIXELS."""


def _too_large(what: str, path: Path, pixels: int, size: str = "") -> ValueError:
    return _ImageTooLarge(
        f"{what} {path} {size or 'has'} {pixels:,} pixels, more than the limit of "
        f"{MAX_IMAGE_PIXELS:,} (vecsketch.video.MAX_IMAGE_PIXELS): refused before decoding "
        "(a decompression bomb, or far too large a picture: resize it first)"
    )


def _check_pixels(what: str, path: Path, width: int, height: int) -> None:
    if width * height > MAX_IMAGE_PIXELS:
        raise _too_large(what, path, width * height, f"is {width}x{height} =")


@contextlib.contextmanager
def _open_image(path: Path, what: str) -> Iterator[Any]:
    """Pillow's image at ``path``, its size checked against MAX_IMAGE_PIXELS before decoding.

    Errors from opening or decoding it (not an image, truncated, too large) become one-line
    ``ValueError``s naming the file.
    """
    from PIL import Image, UnidentifiedImageError

    try:
        with warnings.catch_warnings():
            # Pillow warns above its own limit and raises above twice it; the check below
            # applies ours, so the warning would only repeat it.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(path)
    except Image.DecompressionBombError as exc:
        found = re.search(r"\((\d+) pixels\)", str(exc))
        if found is None:
            raise ValueError(f"cannot read {what} {path}: {exc}") from exc
        raise _too_large(what, path, int(found.group(1))) from exc
    except (UnidentifiedImageError, OSError) as exc:
        raise ValueError(f"cannot read {what} {path}: {exc}") from exc
    with im:
        _check_pixels(what, path, *im.size)
        try:
            yield im
        except (OSError, Image.DecompressionBombError) as exc:  # truncated or damaged data
            raise ValueError(f"cannot read {what} {path}: {exc}") from exc


def _read_rgb(path: Path) -> np.ndarray:
    with _open_image(path, "image") as im:
        return np.asarray(im.convert("RGB"))


def _read_mask(path: Path) -> np.ndarray:
    with _open_image(path, "mask") as im:
        arr = np.asarray(im)
        mode = im.mode
    if arr.dtype != np.uint8 and mode not in ("1", "P"):
        raise ValueError(f"mask {path} must be an 8-bit image, got mode {mode} dtype {arr.dtype}")
    if mode == "P":  # palette masks (DAVIS style): index 0 = background
        arr = (arr > 0).astype(np.uint8) * 255
    if arr.dtype == bool:
        arr = arr.astype(np.uint8) * 255
    if arr.ndim == 3:  # RGB(A) masks: any bright colour channel counts (alpha is ignored)
        arr = arr[..., :3].max(axis=2)
    return arr > 127


def _open_video(path: Path) -> tuple[Any, float]:
    """An opened ``cv2.VideoCapture`` of ``path`` and its frame rate; pictures larger than
    MAX_IMAGE_PIXELS and undecodable files are refused with one-line ``ValueError``s."""
    cv2 = require_cv2(_OPENCV_FOR)
    if path.suffix.lower() in IMAGE_EXTENSIONS:  # one picture: Pillow reads its size cheaply
        try:
            with _open_image(path, "image"):
                pass
        except _ImageTooLarge:
            raise
        except ValueError:
            pass  # a picture Pillow cannot open may still be one OpenCV decodes
    with _decoder_log(path):
        cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ValueError(f"cannot open video {path} (OpenCV could not decode it)")
    try:
        # Phones store portrait clips as landscape frames with a display matrix ("rotate" tag).
        # OpenCV's FFmpeg backend applies it when asked (and reports the rotated width and
        # height); asked explicitly here, as builds differ in their default. Where the backend
        # cannot, _manual_rotation tells the readers to turn the frames themselves: either
        # way the rotation is applied exactly once.
        cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1 if _AUTO_ORIENT else 0)
        # Refused before decoding: FFmpeg would allocate whatever the header claims.
        size = _frame_size(cap)
        _check_pixels("video", path, *size)
        fps = float(cap.get(cv2.CAP_PROP_FPS)) or DEFAULT_FPS  # 0: the header does not say
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"video {path}: its header gives {fps!r} frames per second, which "
                             "is not a frame rate (re-encode it with one, e.g. ffmpeg -r 24)")  # fmt: skip
    except BaseException:
        cap.release()
        raise
    return cap, fps


#: Whether _open_video asks OpenCV to apply the rotation metadata (tests turn it off to check
#: the readers' own rotation against OpenCV's).
_AUTO_ORIENT = True


def _manual_rotation(cap: Any) -> int:
    """Degrees clockwise (0, 90, 180 or 270) the readers must still turn ``cap``'s frames by: the
    rotation its metadata asks for when the backend does not apply it itself, else 0."""
    cv2 = require_cv2(_OPENCV_FOR)
    if cap.get(cv2.CAP_PROP_ORIENTATION_AUTO):
        return 0  # OpenCV turns them (and says so only when it does)
    meta = cap.get(cv2.CAP_PROP_ORIENTATION_META)  # clockwise degrees to display upright
    if not math.isfinite(meta):
        return 0
    return (round(meta / 90) % 4) * 90


def _frame_size(cap: Any) -> tuple[int, int]:
    """(width, height) of the frames the readers return (after any rotation)."""
    cv2 = require_cv2(_OPENCV_FOR)
    w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    return (h, w) if _manual_rotation(cap) in (90, 270) else (w, h)


def _to_rgb(bgr: np.ndarray, rotation: int) -> np.ndarray:
    """A decoded BGR frame as RGB, turned ``rotation`` degrees clockwise."""
    rgb = require_cv2(_OPENCV_FOR).cvtColor(bgr, require_cv2(_OPENCV_FOR).COLOR_BGR2RGB)
    if rotation:
        rgb = np.ascontiguousarray(np.rot90(rgb, -rotation // 90))  # rot90 turns anticlockwise
    return rgb


#: Slack when matching sample times to frame time stamps, in seconds: far below any frame
#: interval (10 kHz), far above the rounding of a time stamp read back in milliseconds.
_TIME_SLACK = 1e-4


def _sample_indices(times: Sequence[float], rate: float, limit: int | None) -> list[int]:
    """Which frames a clip sampled at ``rate`` frames per second shows: for k = 0, 1, ... the
    last frame whose time stamp is at or before ``times[0] + k / rate`` (so a variable frame
    rate is sampled by time, not by index), while that time lies within the frames' span, at
    most ``limit`` of them. ``times``: seconds, non-decreasing."""
    t = np.asarray(times, dtype=np.float64)
    out: list[int] = []
    k = 0
    while limit is None or len(out) < limit:
        when = t[0] + k / rate
        if when > t[-1] + _TIME_SLACK:
            break
        out.append(int(np.searchsorted(t, when + _TIME_SLACK, side="right")) - 1)
        k += 1
    return out


def _promised_frames(cap: Any) -> int:
    """The frame count the video's header gives (0 when it does not say)."""
    n = cap.get(require_cv2(_OPENCV_FOR).CAP_PROP_FRAME_COUNT)
    return int(n) if math.isfinite(n) and 0 < n < 2**53 else 0


def _read_video(path: Path, max_frames: int | None) -> tuple[list[np.ndarray], float, int]:
    """Decode up to ``max_frames`` RGB frames; also count all frames (for mask checks)."""
    cap, fps = _open_video(path)
    frames: list[np.ndarray] = []
    count = 0
    try:
        promised = _promised_frames(cap)
        rotation = _manual_rotation(cap)
        with _decoder_log(path):
            while True:
                ok, bgr = cap.read()
                if not ok:
                    break
                count += 1
                if max_frames is None or len(frames) < max_frames:
                    frames.append(_to_rgb(bgr, rotation))
    finally:
        cap.release()
    if not frames:
        raise ValueError(f"video {path} has no decodable frames")
    _warn_truncated(path, count, promised)
    return frames, fps, count


# ----------------------------------------------------------------------------- geometry


def mask_square(masks: np.ndarray) -> tuple[int, int, int]:
    """Square around the union of ``masks`` (T, H, W) bool: (top, left, side) in pixels.

    The side is the longer side of the union's bounding box and the square is centred on the box
    (rounded down to whole pixels), so it can extend past the frame; :func:`crop_pad` fills that
    part with white.
    """
    union = np.asarray(masks.any(axis=0))  # asarray: an array to type checkers too
    if not union.any():
        raise ValueError("crop='mask' needs at least one foreground pixel, but every mask is empty")
    rows = np.flatnonzero(union.any(axis=1))
    cols = np.flatnonzero(union.any(axis=0))
    y0, y1 = int(rows[0]), int(rows[-1]) + 1
    x0, x1 = int(cols[0]), int(cols[-1]) + 1
    side = max(y1 - y0, x1 - x0)
    top = y0 - (side - (y1 - y0)) // 2
    left = x0 - (side - (x1 - x0)) // 2
    return top, left, side


def crop_pad(
    image: np.ndarray, top: int, left: int, height: int, width: int, fill: float | np.ndarray
) -> np.ndarray:
    """``image[top:top+height, left:left+width]``, padded with ``fill`` outside the image."""
    h, w = image.shape[:2]
    out = np.empty((height, width) + image.shape[2:], dtype=image.dtype)
    out[...] = fill
    y0, y1 = max(top, 0), min(top + height, h)
    x0, x1 = max(left, 0), min(left + width, w)
    if y0 < y1 and x0 < x1:
        out[y0 - top : y1 - top, x0 - left : x1 - left] = image[y0:y1, x0:x1]
    return out


def _target_size(size: int | Sequence[int] | None, h: int, w: int) -> tuple[int, int]:
    if size is None:
        return h, w
    if isinstance(size, (int, np.integer)) and not isinstance(size, bool):
        long_side = require_positive_int("size", int(size))
        if h >= w:
            return long_side, max(1, round(w * long_side / h))
        return max(1, round(h * long_side / w)), long_side
    if isinstance(size, Sequence) and len(size) == 2:
        return (
            require_positive_int("size[0] (height)", size[0]),
            require_positive_int("size[1] (width)", size[1]),
        )
    raise TypeError(
        f"size must be None, an int (long side) or (height, width), got {describe(size)}"
    )


def _resize(image: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    cv2 = require_cv2(_OPENCV_FOR)
    h, w = image.shape[:2]
    if (h, w) == hw:
        return image
    # Area averaging when shrinking (anti-aliased), bilinear when enlarging.
    interp = cv2.INTER_AREA if hw[0] <= h and hw[1] <= w else cv2.INTER_LINEAR
    return cv2.resize(image, (hw[1], hw[0]), interpolation=interp)


class _Preprocess:
    """The crop, white-out and resize of :func:`load_clip`, fixed for a whole clip, applied one
    frame at a time (so :class:`ClipReader` prepares a chunk exactly as ``load_clip`` the clip).

    ``union``: (H, W) bool union of the kept masks (needed for ``crop="mask"``), or None.
    """

    def __init__(self, crop: Any, size: Any, h: int, w: int, union: np.ndarray | None,
                 has_masks: bool) -> None:  # fmt: skip
        self.white = False
        self.box: tuple[int, int, int, int] | None = None
        if crop is not None:
            if isinstance(crop, str):
                if crop != "mask":
                    raise ValueError(
                        f"crop must be None, 'mask' or (top, left, height, width), got {crop!r}"
                    )
                if not has_masks:
                    raise ValueError("crop='mask' needs masks (pass the masks folder)")
                assert union is not None  # has_masks: the caller passed their union
                top, left, side = mask_square(union[None])
                self.white, self.box = True, (top, left, side, side)
            else:
                if not (isinstance(crop, Sequence) and len(crop) == 4):
                    raise ValueError(
                        f"crop must be None, 'mask' or (top, left, height, width), got {crop!r}"
                    )
                ch = require_positive_int("crop height", crop[2])
                cw = require_positive_int("crop width", crop[3])
                self.box = (int(crop[0]), int(crop[1]), ch, cw)
        if self.box is not None:
            h, w = self.box[2], self.box[3]
        self.hw = _target_size(size, h, w)

    def image(self, im: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
        """(H, W, 3) uint8 -> the cropped (white outside the mask with ``crop="mask"``) frame,
        still uint8 and not yet resized."""
        if self.box is None:
            return im
        if self.white:
            white = np.uint8(255)
            assert mask is not None  # white is crop="mask": every frame has its mask
            im = np.where(mask[..., None], im, white)  # background white outside the mask
            return crop_pad(im, *self.box, white)
        return crop_pad(im, *self.box, np.uint8(0))

    def mask(self, m: np.ndarray) -> np.ndarray:
        return m if self.box is None else crop_pad(m, *self.box, False)

    def tensors(self, images: list[np.ndarray],
                masks: list[np.ndarray] | None) -> tuple[torch.Tensor, torch.Tensor | None]:  # fmt: skip
        """Cropped frames and masks -> (T, 3, H', W') float32 in [0, 1], (T, 1, H', W') bool."""
        hw = self.hw
        frames = np.stack([_resize(im, hw) for im in images]).astype(np.float32) / 255.0
        frames_t = torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous()
        masks_t = None
        if masks is not None:
            ms = np.stack([_resize(m.astype(np.float32), hw) for m in masks]) >= 0.5
            masks_t = torch.from_numpy(ms)[:, None].contiguous()
        return frames_t, masks_t


# ----------------------------------------------------------------------------- sizes


@dataclass(frozen=True)
class ClipInfo:
    """What :func:`load_clip` would return, read from the headers alone (:func:`probe_clip`).

    - ``num_frames``: T, the frames kept (for a video, as many as its header promises: a
      truncated file has fewer; 0 when the header does not say).
    - ``height``, ``width``: the frames' size after crop and resize (with ``crop="mask"`` and
      no ``size``, an upper bound: the square's side is at most the frame's longer side).
    - ``fps``: the frame rate :func:`load_clip` gives the clip.
    - ``source``: ``str(source)``.
    - ``duration``: seconds the whole source lasts, its frame count over its frame rate from
      the header (a folder's frames are 1/24 s each; 0.0 when the header gives no count).
    - ``source_fps``: the source's own frame rate (the header's: a variable rate's average;
      24 for folders).
    """

    num_frames: int
    height: int
    width: int
    fps: float
    source: str
    duration: float = 0.0
    source_fps: float = DEFAULT_FPS

    @property
    def nbytes(self) -> int:
        """Bytes of the clip's frames in memory: T x 3 x H x W float32 (4 bytes)."""
        return self.num_frames * 3 * self.height * self.width * 4


def probe_clip(
    source: str | os.PathLike,
    *,
    max_frames: int | None = None,
    size: int | tuple[int, int] | None = None,
    crop: str | tuple[int, int, int, int] | None = None,
    fps: float | None = None,
    sample_fps: float | None = None,
) -> ClipInfo:
    """The frame count, size and rate of a clip from its headers, nothing decoded.

    Arguments as :func:`load_clip`'s (masks are not needed: a crop around them is square).
    With ``sample_fps`` the count is the frames a sampling at that rate keeps over the
    header's duration (the reader counts them from the frames' time stamps; a variable rate
    can differ by a frame). The size is the upright one: a video's rotation metadata is
    applied, as the readers apply it. Raises as :func:`load_clip` for a missing or
    unreadable source.
    """
    src, max_frames, fps = _checked_source(source, max_frames, fps)
    if sample_fps is not None:
        sample_fps = _require_fps("sample_fps", sample_fps)
    if src.is_dir():
        files = _list_images(src, "frames")
        with _open_image(files[0], "image") as im:
            w, h = im.size
        total, clip_fps = len(files), DEFAULT_FPS
    else:
        cap, clip_fps = _open_video(src)
        try:
            w, h = _frame_size(cap)
            total = _promised_frames(cap)
        finally:
            cap.release()
    if crop == "mask":
        h = w = max(h, w)
    elif crop is not None and isinstance(crop, Sequence) and len(crop) == 4:
        h = require_positive_int("crop height", crop[2])
        w = require_positive_int("crop width", crop[3])
    hh, ww = _target_size(size, h, w)
    n = total
    if sample_fps is not None and total:  # samples k / rate within the frames' span
        n = math.floor((total - 1) / clip_fps * sample_fps + _TIME_SLACK) + 1
    n = n if max_frames is None else min(n, max_frames)
    rate = fps if fps is not None else sample_fps if sample_fps is not None else clip_fps
    return ClipInfo(n, hh, ww, rate, str(src), total / clip_fps, clip_fps)


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation without swapping (Linux: MemAvailable of
    /proc/meminfo; elsewhere the free physical pages), or None when the system does not say."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return None


def format_bytes(n: float) -> str:
    """``n`` bytes as a short text: ``"512 B"``, ``"3.1 MB"``, ``"4.8e+05 TB"`` (powers of 1000)."""
    for unit in ("B", "kB", "MB", "GB"):
        if abs(n) < 1000:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.3g} TB"


def _require_memory(frames: int, height: int, width: int, options: str) -> None:
    need = frames * 3 * height * width * 4
    avail = available_memory()
    if avail is not None and need > avail:
        raise ValueError(
            f"{frames} frames of {width}x{height} need {format_bytes(need)} of memory ({frames} x "
            f"3 x {height} x {width} x 4 bytes), more than the {format_bytes(avail)} available: "
            f"refused before decoding; give a smaller {options}"
        )


# ----------------------------------------------------------------------------- public API


def load_clip(
    source: str | os.PathLike,
    masks: str | os.PathLike | None = None,
    *,
    max_frames: int | None = None,
    size: int | tuple[int, int] | None = None,
    crop: str | tuple[int, int, int, int] | None = None,
    fps: float | None = None,
    sample_fps: float | None = None,
) -> Clip:
    """Read a clip from a folder of frames or a video file.

    Args:
        source: a folder of frames (``.jpg .jpeg .png .bmp .tif .tiff .webp``, sorted by file
            name) or a video file OpenCV can decode (mp4, avi, mov, ...).
        masks: optional folder of foreground masks, one per frame of ``source`` (same count, same
            size, 8-bit; > 127 is foreground; palette PNGs: index > 0 is foreground).
        max_frames: keep only the first ``max_frames`` frames (the paper uses 50).
        size: resize to this size at the end: an int is the long side (aspect kept), a pair is
            (height, width).
        crop: None; ``"mask"`` for the paper's preprocessing: a square around the union of the
            (kept) masks, centred on their bounding box, whose side is the box's longer side, and
            white (1, 1, 1) everywhere outside the mask. Where the square extends past the frame it
            is padded with white (and background mask). Or (top, left, height, width) in pixels
            for a fixed crop (padded with black where it leaves the frame).
        fps: frames per second to record; default: the video's own (``sample_fps`` when
            given), 24 for folders.
        sample_fps: sample the clip at this many frames per second by the frames' time
            stamps: frame k is the one shown at ``k / sample_fps`` seconds (a variable frame
            rate is sampled by time, not by index; a folder's frames are 1/24 s apart), up to
            ``max_frames`` of them. Only the frames before the last one kept are decoded, and
            each is resized as it is read. None (default): every frame, in order.

    A video's rotation metadata (a phone's portrait clip: landscape frames and a display
    matrix) is applied once: the frames come upright, with the upright width and height.

    Returns:
        a :class:`Clip`: frames (T, 3, H', W') float32 in [0, 1], masks (T, 1, H', W') bool or None.
        Masks are resized by area averaging and thresholded at 0.5.

    Raises:
        FileNotFoundError: ``source`` or ``masks`` does not exist.
        ValueError: no frames, unreadable file, frames of different sizes, mask count or size not
            matching the frames, ``crop="mask"`` without masks (each message names the file).
    """
    src, max_frames, fps = _checked_source(source, max_frames, fps)
    if sample_fps is not None:  # by time stamps, a frame at a time: the reader's way
        with ClipReader(src, masks, max_frames=max_frames, size=size, crop=crop, fps=fps,
                        sample_fps=sample_fps) as reader:  # fmt: skip
            return reader.read()
    info = probe_clip(src, max_frames=max_frames, size=size, crop=crop)
    _require_memory(max(info.num_frames, 1), info.height, info.width, "size or max_frames")

    if src.is_dir():
        files = _list_images(src, "frames")
        total = len(files)
        files = files[:max_frames] if max_frames else files
        images = [_read_rgb(p) for p in files]
        names = [str(p) for p in files]
        clip_fps = DEFAULT_FPS
    else:
        images, clip_fps, total = _read_video(src, max_frames)
        names = [f"{src} (frame {i})" for i in range(len(images))]
    h, w = images[0].shape[:2]
    for name, im in zip(names, images, strict=True):
        if im.shape[:2] != (h, w):
            raise ValueError(
                f"frames must all have the same size: {names[0]} is {w}x{h} but {name} is "
                f"{im.shape[1]}x{im.shape[0]}"
            )

    mask_arrays: list[np.ndarray] | None = None
    if masks is not None:
        mask_files = _list_images(Path(masks), "masks")
        if len(mask_files) != total:
            raise ValueError(
                f"mask count does not match frame count: {len(mask_files)} masks in {masks} but "
                f"{total} frames in {src}"
            )
        mask_files = mask_files[: len(images)]
        mask_arrays = []
        for p in mask_files:
            m = _read_mask(p)
            if m.shape != (h, w):
                raise ValueError(
                    f"mask {p} is {m.shape[1]}x{m.shape[0]} but the frames are {w}x{h}"
                )
            mask_arrays.append(m)

    union: np.ndarray | None = None
    if crop == "mask" and mask_arrays is not None:
        union = np.asarray(np.stack(mask_arrays).any(axis=0))
    prep = _Preprocess(crop, size, h, w, union, mask_arrays is not None)
    if mask_arrays is None:
        images = [prep.image(im, None) for im in images]
    else:
        images = [prep.image(im, m) for im, m in zip(images, mask_arrays, strict=True)]
        mask_arrays = [prep.mask(m) for m in mask_arrays]
    frames_t, masks_t = prep.tensors(images, mask_arrays)
    return Clip(
        frames=frames_t,
        masks=masks_t,
        fps=fps if fps is not None else clip_fps,
        source=str(src),
    )


class ClipReader:
    """A clip on disk, decoded a chunk of frames at a time: memory follows the chunk, not the clip.

    Same arguments (``sample_fps`` too) and the same preprocessing as :func:`load_clip`:
    ``reader.read(start, stop)`` equals ``load_clip(...).subclip(start, stop)``, frame for
    frame, without the other frames ever being decoded into memory (each frame is cropped and
    resized as it is decoded). Opening the reader checks every input first (a pass over the
    masks, which are small, and the frames' headers or the video's frames without keeping
    them; with ``sample_fps`` and no masks that pass reads the time stamps up to the last
    frame kept, not the whole video), so a bad file fails before any work starts;
    ``crop="mask"`` takes its square from the union of every kept mask, so every chunk has
    the same crop.

    A video file is decoded sequentially: reading on from where the last read stopped costs
    nothing extra; reading an earlier frame reopens the file and skips to it (decoding without
    keeping the frames in between). Use it as a context manager, or call :meth:`close`.

    Attributes:
        num_frames: T, the frames kept (``max_frames`` at most).
        height, width: the size of the frames :meth:`read` returns.
        fps: the video's frame rate (24 for folders), ``sample_fps``, or the ``fps`` given.
        source: ``str(source)``.
        has_masks: whether masks were given.
        empty_masks: the kept frames whose mask has no foreground pixel (as read, before the
            crop and resize), ``[]`` without masks.
    """

    def __init__(
        self,
        source: str | os.PathLike,
        masks: str | os.PathLike | None = None,
        *,
        max_frames: int | None = None,
        size: int | tuple[int, int] | None = None,
        crop: str | tuple[int, int, int, int] | None = None,
        fps: float | None = None,
        sample_fps: float | None = None,
    ) -> None:
        src, max_frames, fps = _checked_source(source, max_frames, fps)
        if sample_fps is not None:
            sample_fps = _require_fps("sample_fps", sample_fps)
        self._path = src
        self._cap: Any = None
        self._pos = 0  # the next frame the open capture decodes
        self._rotation = 0  # what the open capture's frames still need (_manual_rotation)
        self._last: tuple[int, np.ndarray] | None = None  # the last frame decoded, by index
        self._files: list[Path] | None = None
        # With sample_fps: the source frame each kept frame is (in order, repeats allowed).
        self._indices: list[int] | None = None
        if src.is_dir():
            files = _list_images(src, "frames")
            total = len(files)
            if sample_fps is not None:  # a folder's frames are 1 / DEFAULT_FPS apart
                self._indices = _sample_indices(
                    [i / DEFAULT_FPS for i in range(total)], sample_fps, max_frames
                )
                self._files = [files[i] for i in self._indices]
            else:
                self._files = files[:max_frames] if max_frames else files
            h, w = self._check_folder(sorted(set(self._files)))
            clip_fps = DEFAULT_FPS
        elif sample_fps is not None:
            # Masks are counted against the whole video: then every frame's time is read.
            total, h, w, clip_fps, self._indices = self._scan_times(
                src, sample_fps, max_frames, whole=masks is not None
            )
        else:
            total, h, w, clip_fps = self._scan_video(src)
        if self._indices is not None:
            self.num_frames = len(self._indices)
        else:
            self.num_frames = total if max_frames is None else min(total, max_frames)
        self._masks: list[Path] | None = None
        self.empty_masks: list[int] = []
        union = None
        if masks is not None:
            mask_files = _list_images(Path(masks), "masks")
            if len(mask_files) != total:
                raise ValueError(
                    f"mask count does not match frame count: {len(mask_files)} masks in {masks} "
                    f"but {total} frames in {src}"
                )
            if self._indices is not None:
                self._masks = [mask_files[i] for i in self._indices]
            else:
                self._masks = mask_files[: self.num_frames]
            union = np.zeros((h, w), dtype=bool)
            for i, mp in enumerate(self._masks):  # one at a time: checked, and the crop's union
                m = self._mask(mp, h, w)
                if not m.any():
                    self.empty_masks.append(i)
                union |= m
        self._size = (h, w)
        self._prep = _Preprocess(crop, size, h, w, union, masks is not None)
        self.height, self.width = self._prep.hw
        self.fps = fps if fps is not None else sample_fps if sample_fps is not None else clip_fps
        self.source = str(src)
        self.has_masks = masks is not None

    def __len__(self) -> int:
        return self.num_frames

    def __enter__(self) -> ClipReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Release the video file (a later :meth:`read` opens it again)."""
        if self._cap is not None:
            with _decoder_log(self._path):  # a damaged stream's last errors come as it stops
                self._cap.release()
            self._cap, self._pos, self._last = None, 0, None

    def read(self, start: int = 0, stop: int | None = None) -> Clip:
        """Frames ``start:stop`` (0 <= start < stop <= T) as a :class:`Clip`: frames
        (stop - start, 3, H, W) float32 in [0, 1], masks (stop - start, 1, H, W) bool or None.
        Only these frames are decoded and held."""
        stop = self.num_frames if stop is None else stop
        for name, v in (("start", start), ("stop", stop)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise TypeError(f"{name} must be a frame index (int), got {describe(v)}")
        if not 0 <= start < stop <= self.num_frames:
            raise ValueError(
                f"read(start, stop) needs 0 <= start < stop <= {self.num_frames} (the clip's "
                f"frames), got start={start}, stop={stop}"
            )
        _require_memory(stop - start, self.height, self.width, "size or chunk of frames")
        prep, masks = self._prep, None
        raw = None if self._masks is None else [self._mask(p, *self._size)
                                                for p in self._masks[start:stop]]  # fmt: skip

        def prepare(j: int, im: np.ndarray) -> np.ndarray:
            # Cropped and resized as soon as it is decoded: a chunk of 4K frames is never held
            # at full size (the same pixels as preparing them all at the end).
            return _resize(prep.image(im, None if raw is None else raw[j]), prep.hw)

        if self._files is not None:
            images = [prepare(j, self._image(p)) for j, p in enumerate(self._files[start:stop])]
        else:
            wanted = range(start, stop) if self._indices is None else self._indices[start:stop]
            images = self._decode(list(wanted), prepare)
        if raw is not None:
            masks = [prep.mask(m) for m in raw]
        frames_t, masks_t = prep.tensors(images, masks)
        return Clip(frames=frames_t, masks=masks_t, fps=self.fps, source=self.source)

    # ------------------------------------------------------------------ internals

    def _check_folder(self, files: list[Path]) -> tuple[int, int]:
        """Every kept frame's size from its header (nothing decoded): all must be equal."""
        size = None
        for p in files:
            with _open_image(p, "image") as im:
                wh = im.size
            if size is None:
                size, first = wh, p
            elif wh != size:
                raise ValueError(
                    f"frames must all have the same size: {first} is {size[0]}x{size[1]} but "
                    f"{p} is {wh[0]}x{wh[1]}"
                )
        assert size is not None  # files is never empty: the folder's frames were found
        return size[1], size[0]

    def _scan_video(self, path: Path) -> tuple[int, int, int, float]:
        """Count the video's frames (every one decoded, none kept) and read the first one's size."""
        cap, fps = _open_video(path)
        count, hw = 0, None
        try:
            promised = _promised_frames(cap)
            rotation = _manual_rotation(cap)
            with _decoder_log(path):
                ok, bgr = cap.read()
                if ok:
                    count, hw = 1, _to_rgb(bgr, rotation).shape[:2]
                    while cap.grab():
                        count += 1
        finally:
            cap.release()
        if not count:
            raise ValueError(f"video {path} has no decodable frames")
        _warn_truncated(path, count, promised)
        assert hw is not None  # count > 0: the first frame was read
        return count, hw[0], hw[1], fps

    def _scan_times(self, path: Path, rate: float, limit: int | None,
                    whole: bool) -> tuple[int, int, int, float, list[int]]:  # fmt: skip
        """The frames a sampling at ``rate`` keeps (at most ``limit``), from the frames' time
        stamps (decoded, none kept): (frames seen, height, width, the header's fps, indices).
        Stops after the first frame past the last sample time unless ``whole``."""
        cv2 = require_cv2(_OPENCV_FOR)
        cap, fps = _open_video(path)
        times: list[float] = []
        hw, ended = None, True
        promised = _promised_frames(cap)
        rotation = _manual_rotation(cap)
        # The release inside the capture too: the decoder's threads report a damaged
        # stream's errors when they stop, as well as when they meet them.
        with _decoder_log(path):
            try:
                while cap.grab():
                    times.append(cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0)
                    if hw is None:
                        ok, bgr = cap.retrieve()
                        if not ok:
                            break
                        hw = _to_rgb(bgr, rotation).shape[:2]
                    if not whole and limit is not None and \
                            times[-1] > times[0] + (limit - 1) / rate + _TIME_SLACK:  # fmt: skip
                        ended = False
                        break
            finally:
                cap.release()
        if not times or hw is None:
            raise ValueError(f"video {path} has no decodable frames")
        if ended:
            _warn_truncated(path, len(times), promised)
        t = np.asarray(times)
        if not (np.isfinite(t).all() and (np.diff(t) >= 0).all()):
            # Time stamps the container garbled: the header's rate is all there is to go by.
            times = [i / fps for i in range(len(times))]
        return len(times), hw[0], hw[1], fps, _sample_indices(times, rate, limit)

    def _image(self, path: Path) -> np.ndarray:
        im = _read_rgb(path)
        if im.shape[:2] != self._size:
            h, w = self._size
            raise ValueError(f"frame {path} is {im.shape[1]}x{im.shape[0]} but the clip's frames "
                             f"are {w}x{h} (it changed since the reader opened it)")  # fmt: skip
        return im

    @staticmethod
    def _mask(path: Path, h: int, w: int) -> np.ndarray:
        m = _read_mask(path)
        if m.shape != (h, w):
            raise ValueError(f"mask {path} is {m.shape[1]}x{m.shape[0]} but the frames are {w}x{h}")
        return m

    def _ended(self) -> ValueError:
        return ValueError(f"video {self._path} ended at frame {self._pos}, but it had "
                          f"{self.num_frames} frames when the reader opened it")  # fmt: skip

    def _decode(self, wanted: list[int], prepare: Any) -> list[np.ndarray]:
        """``prepare(j, frame)`` of the video's frames ``wanted`` (non-decreasing indices;
        a repeat reuses the frame), decoded in order from where the last read stopped (from
        the start, when they lie before it). Frames in between are skipped (``grab``)."""
        last = self._last
        if self._cap is None or (wanted[0] < self._pos and not (last and last[0] == wanted[0])):
            self.close()
            self._cap, _ = _open_video(self._path)
            self._rotation = _manual_rotation(self._cap)
        out = []
        with _decoder_log(self._path):
            for j, index in enumerate(wanted):
                if self._last is None or self._last[0] != index:
                    while self._pos < index:  # skip forward without keeping the frames
                        if not self._cap.grab():
                            raise self._ended()
                        self._pos += 1
                    ok, bgr = self._cap.read()
                    if not ok:
                        raise self._ended()
                    self._last = (index, _to_rgb(bgr, self._rotation))
                    self._pos += 1
                out.append(prepare(j, self._last[1]))
        return out


def to_uint8(images: torch.Tensor) -> np.ndarray:
    """(T, C, H, W) or (C, H, W) float in [0, 1] -> (T, H, W, C) / (H, W, C) uint8 (rounded)."""
    x = images.detach().to("cpu", torch.float64).clamp(0, 1)
    x = (x * 255.0 + 0.5).floor().to(torch.uint8)
    return x.movedim(-3, -1).numpy()


def write_video(path: str | os.PathLike, frames: torch.Tensor, fps: float = DEFAULT_FPS) -> Path:
    """Write frames (T, 3, H, W) or (T, 1, H, W) float in [0, 1] as a video (mp4v codec for .mp4).

    Returns the path. Raises ``ValueError`` when OpenCV cannot open a writer for it.
    """
    cv2 = require_cv2(_OPENCV_FOR)
    require_tensor("frames", frames)
    if frames.dim() != 4 or frames.shape[1] not in (1, 3):
        raise ValueError(
            f"frames must have shape (T, 3, H, W) or (T, 1, H, W), got {describe(frames)}"
        )
    path = Path(path)
    arr = to_uint8(frames)
    if arr.shape[-1] == 1:
        arr = np.repeat(arr, 3, axis=-1)
    h, w = arr.shape[1:3]
    fourcc = cv2.VideoWriter_fourcc(
        *("mp4v" if path.suffix.lower() in (".mp4", ".m4v", ".mov") else "MJPG")
    )
    with atomic_target(path) as tmp:  # the temporary keeps the suffix OpenCV picks by
        writer = cv2.VideoWriter(str(tmp), fourcc, float(fps), (w, h))
        if not writer.isOpened():
            raise ValueError(f"cannot open a video writer for {path}")
        try:
            for im in arr:
                writer.write(cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
        finally:
            writer.release()
    return path


def write_image(path: str | os.PathLike, image: torch.Tensor) -> Path:
    """Write one image (3, H, W) or (1, H, W) float in [0, 1] as PNG (or any PIL format)."""
    from PIL import Image

    require_tensor("image", image)
    if image.dim() != 3 or image.shape[0] not in (1, 3, 4):
        raise ValueError(
            f"image must have shape (C, H, W) with C in (1, 3, 4), got {describe(image)}"
        )
    path = Path(path)
    arr = to_uint8(image)
    with atomic_target(path) as tmp:  # the temporary keeps the suffix Pillow picks by
        Image.fromarray(arr[..., 0] if arr.shape[-1] == 1 else arr).save(tmp)
    return path


def read_image(path: str | os.PathLike) -> torch.Tensor:
    """Read one picture as RGB: (3, H, W) float32 in [0, 1] (alpha dropped, palettes expanded).

    Raises:
        FileNotFoundError: no such file.
        ValueError: not an image, truncated, or larger than :data:`MAX_IMAGE_PIXELS` (refused
            before decoding).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    arr = _read_rgb(path).astype(np.float32) / 255.0
    return torch.from_numpy(arr).permute(2, 0, 1).contiguous()

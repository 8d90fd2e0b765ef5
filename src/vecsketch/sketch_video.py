"""``SketchVideo``: the result of sketching a clip — strokes per frame, renderable and lossless on disk."""

from __future__ import annotations

import json
import math
import numbers
import os
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vecsketch._checks import require_float, require_positive_int, require_tensor
from vecsketch._file_errors import describe_content
from vecsketch.atomic import atomic_target
from vecsketch.raster import render_strokes

__all__ = ["SketchVideo"]

_FORMAT = "vecsketch.SketchVideo"
_VERSION = 1
#: What ``SketchVideo._repr_html_`` shows: set to :func:`vecsketch.notebook.video_html` when
#: vecsketch is imported. The player builds on vecsketch.export, which imports this module, so
#: importing it here (even inside the method) would be an import cycle.
_html_view: Any = None


@dataclass
class SketchVideo:
    """A sketch video: N cubic strokes per frame, the same index being the same stroke in every frame.

    Attributes:
        points: (T, N, 4, 2) float control points in pixels (x right, y down).
        widths: (T, N) float stroke widths in pixels (per frame: the width rule scales them).
        colors: (N, 4) float straight RGBA in [0, 1], one colour per stroke.
        height, width: canvas size in pixels.
        fps: frames per second for playback.
        meta: free-form JSON-serialisable information (config, losses, source clip).
        atlas, motion, base_widths: what the fit that made it built, when it was made by
            :meth:`VideoSketcher.fit <vecsketch.VideoSketcher.fit>` (else None): the trained
            :class:`~vecsketch.atlas.LayeredAtlas`, the clip's
            :class:`~vecsketch.motion.Motion`, and the (T, N) widths before the visibility fade
            (what a :class:`~vecsketch.StrokeAnchor` of the next chunk starts from). They stay
            in memory: :meth:`save` writes the strokes alone.

    Example:
        >>> import torch
        >>> from vecsketch import SketchVideo
        >>> pts = torch.tensor([[[[4.0, 4.0], [8.0, 2.0], [12.0, 14.0], [16.0, 8.0]]]]).repeat(3, 1, 1, 1)
        >>> video = SketchVideo(pts, torch.full((3, 1), 2.0), torch.tensor([[0.0, 0, 0, 1]]), 20, 20, 12.0)
        >>> video.render().shape
        torch.Size([3, 3, 20, 20])
    """

    points: torch.Tensor
    widths: torch.Tensor
    colors: torch.Tensor
    height: int
    width: int
    fps: float = 24.0
    meta: dict[str, Any] = field(default_factory=dict)
    atlas: Any = field(default=None, repr=False, compare=False)
    motion: Any = field(default=None, repr=False, compare=False)
    base_widths: torch.Tensor | None = field(default=None, repr=False, compare=False)

    @property
    def same_life(self) -> torch.Tensor:
        """(T, N) bool: True where stroke n of frame t is the mark of frame t - 1 (row 0 True).

        Strokes with lifetimes (``SketchConfig.lifetimes``) break where one mark of an index ends
        and another begins; the breaks are kept in ``meta["breaks"]`` as ``[frame, stroke]``
        pairs (so :meth:`save` and :meth:`load` keep them, with the zero widths at the breaks).
        All True for a video without breaks.
        """
        T, N = self.points.shape[:2]
        same = torch.ones(T, N, dtype=torch.bool)
        for t, n in self.meta.get("breaks", ()):
            if 0 < int(t) < T and 0 <= int(n) < N:  # a cut or subset of a video may keep them
                same[int(t), int(n)] = False
        return same

    def __post_init__(self) -> None:
        require_tensor("points", self.points)
        require_float("points", self.points)
        if self.points.dim() != 4 or self.points.shape[-2:] != (4, 2):
            raise ValueError(f"points must have shape (T, N, 4, 2), got {tuple(self.points.shape)}")
        T, N = self.points.shape[:2]
        if isinstance(self.widths, (int, float)):
            self.widths = torch.full((T, N), float(self.widths), dtype=self.points.dtype)
        require_tensor("widths", self.widths)
        if tuple(self.widths.shape) != (T, N):
            raise ValueError(f"widths must have shape ({T}, {N}), got {tuple(self.widths.shape)}")
        require_tensor("colors", self.colors)
        if tuple(self.colors.shape) != (N, 4):
            raise ValueError(f"colors must have shape ({N}, 4), got {tuple(self.colors.shape)}")
        self.height = require_positive_int("height", self.height)
        self.width = require_positive_int("width", self.width)
        fps = self.fps
        if isinstance(fps, bool) or not isinstance(fps, numbers.Real) or not (
                math.isfinite(fps) and fps > 0):  # inf would pass "> 0" and break every timing
            raise ValueError(f"fps must be a finite number > 0, got {fps!r}")
        self.fps = float(fps)

    # ---------------------------------------------------------------- basics

    @property
    def num_frames(self) -> int:
        return self.points.shape[0]

    @property
    def num_strokes(self) -> int:
        return self.points.shape[1]

    def __len__(self) -> int:
        return self.num_frames

    def detach(self) -> SketchVideo:
        """A copy holding detached CPU tensors."""
        return SketchVideo(self.points.detach().cpu().clone(), self.widths.detach().cpu().clone(),
                           self.colors.detach().cpu().clone(), self.height, self.width, self.fps,
                           dict(self.meta))  # fmt: skip

    def frame(self, t: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(points (N, 4, 2), widths (N,), colors (N, 4))`` of frame ``t``."""
        if not -self.num_frames <= t < self.num_frames:
            raise IndexError(f"frame {t} out of range for {self.num_frames} frames")
        return self.points[t], self.widths[t], self.colors

    def render(
        self,
        frames: torch.Tensor | list[int] | None = None,
        *,
        background: float | torch.Tensor = 1.0,
        scale: float = 1.0,
        batch: int = 64,
    ) -> torch.Tensor:
        """Render frames with :func:`vecsketch.render_strokes`.

        Args:
            frames: frame indices (default all).
            background: as in ``render_strokes``; a (T, 3, H, W) tensor gives one per frame
                (indexed like ``frames``).
            scale: render at ``scale`` times the canvas size (vector: no resampling).
            batch: frames per rasterizer call (bounds memory).
        Returns:
            (F, 3, H', W') images in [0, 1].
        """
        idx = list(range(self.num_frames)) if frames is None else [int(f) for f in frames]
        H, W = max(1, round(self.height * scale)), max(1, round(self.width * scale))
        pts = self.points.detach() * scale
        ws = self.widths.detach() * scale
        cols = self.colors.detach().to(pts.dtype)
        out = []
        for i in range(0, len(idx), batch):
            sel = idx[i : i + batch]
            bg = background
            if isinstance(background, torch.Tensor) and background.dim() == 4:
                bg = background[i : i + len(sel)]
            out.append(render_strokes(pts[sel], ws[sel], cols.expand(len(sel), -1, -1),
                                      height=H, width=W, background=bg))  # fmt: skip
        return torch.cat(out) if out else torch.empty(0, 3, H, W, dtype=pts.dtype)

    def _repr_html_(self) -> str:
        """The animated sketch inline in a notebook: the SMIL SVG with play/pause and a frame
        slider (:func:`vecsketch.notebook.video_html`)."""
        if _html_view is None:  # only while vecsketch/__init__ is still running
            raise RuntimeError("vecsketch.notebook is not imported: import vecsketch first")
        return _html_view(self)

    # ---------------------------------------------------------------- files

    def save(self, path: str | os.PathLike) -> Path:
        """Save losslessly: ``.npz`` (binary arrays) or ``.json`` (exact float repr)."""
        path = Path(path)
        if path.suffix not in (".npz", ".json"):
            raise ValueError(f"path must end in .npz or .json, got {path.name!r}")
        header = dict(format=_FORMAT, version=_VERSION, height=self.height, width=self.width,
                      fps=self.fps, meta=self.meta, dtype=str(self.points.dtype).split(".")[-1])  # fmt: skip
        with atomic_target(path) as tmp:
            if path.suffix == ".npz":
                with open(tmp, "wb") as f:
                    np.savez(f, points=self.points.detach().cpu().numpy(),
                             widths=self.widths.detach().cpu().numpy(),
                             colors=self.colors.detach().cpu().numpy(),
                             header=np.array(json.dumps(header)))  # fmt: skip
            else:
                doc = dict(header, points=self.points.detach().cpu().double().tolist(),
                           widths=self.widths.detach().cpu().double().tolist(),
                           colors=self.colors.detach().cpu().double().tolist())  # fmt: skip
                tmp.write_text(json.dumps(doc))  # Python's float repr round-trips exactly
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> SketchVideo:
        """Load a file written by :meth:`save` (no code is executed: plain arrays / JSON).

        Raises:
            FileNotFoundError: no such file.
            ValueError: the file is empty, truncated, damaged or not a sketch video (one line
                naming the file and what is wrong).
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"sketch video file not found: {path}")
        if path.suffix not in (".npz", ".json"):
            raise ValueError(f"path must end in .npz or .json, got {path.name!r}")
        try:
            header, arrays = _read_npz(path) if path.suffix == ".npz" else _read_json(path)
        except _FileProblem as exc:
            raise ValueError(f"cannot read sketch video {path}: {exc}") from exc
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, KeyError) as exc:
            # What numpy, zipfile and json raise for truncated, damaged or foreign files.
            reason = (
                describe_content(path, "sketch video", text_format=path.suffix == ".json")
                or f"it is damaged ({_one_line(exc)})"
            )
            raise ValueError(f"cannot read sketch video {path}: {reason}") from exc
        try:
            return cls(arrays["points"], arrays["widths"], arrays["colors"], header["height"],
                       header["width"], header["fps"], header["meta"])  # fmt: skip
        except ValueError as exc:  # the constructor's checks of the file's arrays and sizes
            raise ValueError(f"cannot read sketch video {path}: {exc}") from exc


class _FileProblem(Exception):
    """Raised by the readers below with a phrase saying what is wrong with the file."""


_ARRAYS = ("points", "widths", "colors")
_FLOAT_TYPES = {"float32": torch.float32, "float64": torch.float64}
_ZIP_MAGIC = b"PK\x03\x04"


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _check_header(header: Any) -> dict[str, Any]:
    """The header's fields, validated; raises _FileProblem."""
    if not isinstance(header, dict):
        raise _FileProblem(f"its header is a JSON {type(header).__name__}, expected an object")
    if header.get("format") != _FORMAT:
        raise _FileProblem(f"not a vecsketch sketch video (format {header.get('format')!r})")
    out: dict[str, Any] = {}
    for key in ("height", "width"):
        v: Any = header.get(key)
        whole = isinstance(v, int) or (isinstance(v, float) and v.is_integer())
        if isinstance(v, bool) or not whole or v < 1:
            raise _FileProblem(f"its header's {key!r} must be a whole number >= 1, got {v!r}")
        out[key] = int(v)
    fps: Any = header.get("fps")
    number = isinstance(fps, (int, float)) and not isinstance(fps, bool)
    if not (number and math.isfinite(fps) and fps > 0):
        raise _FileProblem(f"its header's 'fps' must be a number > 0, got {fps!r}")
    out["fps"] = float(fps)
    meta = header.get("meta", {})
    if not isinstance(meta, dict):
        raise _FileProblem(f"its header's 'meta' must be an object, got {type(meta).__name__}")
    out["meta"] = meta
    return out


def _check_array(key: str, arr: np.ndarray) -> torch.Tensor:
    # points must be float32/float64 (the rasterizer's types); widths and colors any float.
    ok = arr.dtype in (np.float32, np.float64) if key == "points" else arr.dtype.kind == "f"
    if not ok:
        raise _FileProblem(f"its {key!r} array has dtype {arr.dtype}, expected floats")
    return torch.from_numpy(np.array(arr))  # a writable copy


def _read_npz(path: Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    with open(path, "rb") as f:
        head = f.read(4)
    if head != _ZIP_MAGIC:
        raise _FileProblem(
            describe_content(path, "sketch video")
            or f"it is not an .npz archive (it begins {head!r}, expected {_ZIP_MAGIC!r})"
        )
    with np.load(path, allow_pickle=False) as z:
        missing = [k for k in ("header", *_ARRAYS) if k not in z.files]
        if missing:
            raise _FileProblem(f"it has no {', '.join(repr(k) for k in missing)} array")
        h = z["header"]
        if h.dtype.kind != "U" or h.ndim != 0:
            raise _FileProblem(f"its 'header' array is {h.dtype} {h.shape}, expected a string")
        header = _check_header(json.loads(str(h)))
        arrays = {k: _check_array(k, z[k]) for k in _ARRAYS}
    return header, arrays


def _read_json(path: Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    doc = json.loads(path.read_text(encoding="utf-8"))
    header = _check_header(doc)
    name = doc.get("dtype", "float32")
    if name not in _FLOAT_TYPES:
        raise _FileProblem(f"its 'dtype' must be one of {sorted(_FLOAT_TYPES)}, got {name!r}")
    arrays = {}
    for k in _ARRAYS:
        if k not in doc:
            raise _FileProblem(f"it has no {k!r} list")
        try:  # ragged lists, strings or nulls in the numbers
            arr = np.asarray(doc[k], dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise _FileProblem(f"its {k!r} is not an array of numbers ({_one_line(exc)})") from exc
        arrays[k] = torch.from_numpy(arr).to(_FLOAT_TYPES[name])
    return header, arrays

"""Filled strokes: how a fill is stored on a :class:`~vecsketch.sketch_video.SketchVideo`, and
which strokes are closed enough to fill.

A fill belongs to a stroke, not to a frame: a filled stroke is filled in every frame with one
colour, so fills are as temporally coherent as the strokes themselves. Fills live in
``video.meta["fills"]`` as plain JSON::

    {"strokes": [3, 7], "colors": [[1.0, 0.8, 0.2, 1.0], [0.2, 0.4, 1.0, 0.5]], "rule": "evenodd"}

(stroke indices in increasing order, straight RGBA in [0, 1] per filled stroke, the SVG
``fill-rule``), so ``SketchVideo.save``/``load`` keep them losslessly (Python's float repr
round-trips) and code that ignores them still sees a valid sketch video. A fill is the region
SVG fills for the path ``M p0 C p1 p2 p3`` (closed by the straight chord p3 -> p0) and is painted
just before its own stroke, as SVG paints ``fill`` then ``stroke`` of each path in document order.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

from vecsketch._checks import describe
from vecsketch.sketch_video import SketchVideo

__all__ = [
    "FILL_RULES",
    "Fills",
    "get_fills",
    "with_fills",
    "closed_strokes",
    "self_intersecting",
    "require_video",
]

FILL_RULES = ("evenodd", "nonzero")
_META_KEY = "fills"


def require_video(name: str, video: object) -> SketchVideo:
    """Raise ``TypeError`` naming ``name`` unless ``video`` is a SketchVideo."""
    if not isinstance(video, SketchVideo):
        raise TypeError(f"{name} must be a vecsketch.SketchVideo, got {describe(video)}")
    return video


@dataclass(frozen=True)
class Fills:
    """Fills of some strokes of a sketch video.

    Attributes:
        strokes: K stroke indices, strictly increasing, each in [0, N).
        colors: K straight RGBA colours (4 floats in [0, 1]), one per filled stroke.
        rule: ``"evenodd"`` or ``"nonzero"`` (SVG ``fill-rule``), shared by all fills.
    """

    strokes: tuple[int, ...]
    colors: tuple[tuple[float, float, float, float], ...]
    rule: str = "evenodd"

    def __post_init__(self) -> None:
        if self.rule not in FILL_RULES:
            raise ValueError(f"rule must be one of {FILL_RULES}, got {self.rule!r}")
        if len(self.strokes) != len(self.colors):
            raise ValueError(
                f"fills need one colour per stroke: {len(self.strokes)} strokes but "
                f"{len(self.colors)} colours"
            )
        if any(b <= a for a, b in zip(self.strokes[:-1], self.strokes[1:], strict=True)):
            raise ValueError(f"fill strokes must be strictly increasing, got {list(self.strokes)}")
        for c in self.colors:
            if len(c) != 4 or not all(math.isfinite(v) and 0.0 <= v <= 1.0 for v in c):
                raise ValueError(f"fill colours must be 4 floats in [0, 1], got {list(c)}")

    def __len__(self) -> int:
        return len(self.strokes)

    def color_tensor(self, dtype: torch.dtype, device: torch.device | str) -> torch.Tensor:
        """(K, 4) straight RGBA."""
        return torch.tensor(self.colors, dtype=torch.float64).reshape(-1, 4).to(device, dtype)

    def to_meta(self) -> dict[str, Any]:
        """The JSON form stored in ``video.meta["fills"]``."""
        return {"strokes": list(self.strokes), "colors": [list(c) for c in self.colors],
                "rule": self.rule}  # fmt: skip

    @classmethod
    def from_meta(cls, value: object, num_strokes: int) -> Fills:
        """Read and check the JSON form (errors name ``video.meta['fills']``)."""
        where = "video.meta['fills']"
        if not isinstance(value, dict) or not {"strokes", "colors"} <= set(value):
            raise ValueError(
                f"{where} must be a dict with 'strokes', 'colors' and optionally 'rule', "
                f"got {describe(value)}"
            )
        try:
            strokes = tuple(int(i) for i in value["strokes"])
            colors = tuple(tuple(float(v) for v in c) for c in value["colors"])
            fills = cls(strokes, colors, str(value.get("rule", "evenodd")))  # type: ignore[arg-type]
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where} is malformed: {exc}") from exc
        if strokes and not (0 <= strokes[0] and strokes[-1] < num_strokes):
            raise ValueError(
                f"{where} names strokes {list(strokes)} but the video has {num_strokes} strokes"
            )
        return fills


def get_fills(video: SketchVideo) -> Fills | None:
    """The fills stored on ``video`` (None when it has none, or an empty fill list)."""
    require_video("video", video)
    value = video.meta.get(_META_KEY)
    if value is None:
        return None
    fills = Fills.from_meta(value, video.num_strokes)
    return fills if len(fills) else None


def with_fills(video: SketchVideo, fills: Fills | None) -> SketchVideo:
    """A copy of ``video`` (same tensors, copied meta) with ``fills`` (None removes them)."""
    require_video("video", video)
    if fills is not None and not isinstance(fills, Fills):
        raise TypeError(f"fills must be a Fills or None, got {describe(fills)}")
    meta = copy.deepcopy(video.meta)
    meta.pop(_META_KEY, None)
    if fills is not None and len(fills):
        if fills.strokes[-1] >= video.num_strokes:
            raise ValueError(
                f"fills name stroke {fills.strokes[-1]} but the video has "
                f"{video.num_strokes} strokes"
            )
        meta[_META_KEY] = fills.to_meta()
    return SketchVideo(video.points, video.widths, video.colors, video.height, video.width,
                       video.fps, meta)  # fmt: skip


# ------------------------------------------------------------------------ which strokes close


def self_intersecting(points: torch.Tensor, *, samples: int = 64) -> torch.Tensor:
    """Whether each cubic crosses itself (forms a loop).

    The curve is sampled at ``samples`` equal parameter steps and every pair of non-adjacent
    chords is tested for a proper crossing (strict orientation signs, so touching or collinear
    chords do not count). A loop smaller than about a chord is missed, which is the right
    answer for filling: it would enclose almost nothing.

    Args:
        points: (..., 4, 2) control points.
        samples: chords per curve (>= 4).
    Returns:
        (...) bool.
    """
    if points.shape[-2:] != (4, 2):
        raise ValueError(f"points must have shape (..., 4, 2), got {tuple(points.shape)}")
    lead = points.shape[:-2]
    p = points.detach().reshape(-1, 4, 2).double()
    t = torch.linspace(0.0, 1.0, samples + 1, dtype=torch.float64, device=p.device)[:, None]
    s = 1.0 - t
    basis = torch.cat([s**3, 3 * s * s * t, 3 * s * t * t, t**3], 1)  # (S+1, 4)
    poly = torch.einsum("sk,bkd->bsd", basis, p)  # (B, S+1, 2)
    i, j = torch.triu_indices(samples, samples, offset=2, device=p.device)
    out = torch.zeros(p.shape[0], dtype=torch.bool, device=p.device)

    def cross(o, a, b):
        return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - (a[..., 1] - o[..., 1]) * (
            b[..., 0] - o[..., 0]
        )

    for lo in range(0, p.shape[0], 256):  # bounds memory: 256 curves x ~2000 chord pairs
        q = poly[lo : lo + 256]
        a, b, c, d = q[:, i], q[:, i + 1], q[:, j], q[:, j + 1]
        hit = (cross(a, b, c) * cross(a, b, d) < 0) & (cross(c, d, a) * cross(c, d, b) < 0)
        out[lo : lo + 256] = hit.any(1)
    return out.reshape(lead)


def closed_strokes(
    video: SketchVideo,
    *,
    tolerance: float = 1.0,
    loops: bool = True,
) -> torch.Tensor:
    """Which strokes are closed in which frames.

    A stroke is closed in frame t when the gap between its end points is at most
    ``tolerance * width`` (with round caps of radius width/2 the two caps touch at a gap of one
    width, so the default 1.0 means "looks closed"), or, with ``loops``, when the curve crosses
    itself.

    Args:
        video: the sketch video, points (T, N, 4, 2), widths (T, N).
        tolerance: gap allowed, in stroke widths (>= 0).
        loops: also count self-intersecting strokes as closed.
    Returns:
        (T, N) bool, on the video's device.
    """
    require_video("video", video)
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)):
        raise TypeError(f"tolerance must be a float, got {describe(tolerance)}")
    if not (math.isfinite(tolerance) and tolerance >= 0):
        raise ValueError(f"tolerance must be a finite float >= 0, got {tolerance}")
    pts = video.points.detach()
    gap = (pts[:, :, 3] - pts[:, :, 0]).norm(dim=-1)
    closed = gap <= tolerance * video.widths.detach().to(gap.dtype)
    if loops:
        closed = closed | self_intersecting(pts)
    return closed


def normalise_strokes(
    name: str, strokes: Sequence[int] | torch.Tensor, num: int
) -> tuple[int, ...]:
    """Stroke indices (a sequence, an index tensor or an (N,) bool mask) -> sorted unique tuple."""
    if isinstance(strokes, torch.Tensor):
        if strokes.dtype == torch.bool:
            if tuple(strokes.shape) != (num,):
                raise ValueError(
                    f"{name} as a mask must have shape ({num},), got {tuple(strokes.shape)}"
                )
            return tuple(int(i) for i in strokes.nonzero().flatten().tolist())
        strokes = strokes.flatten().tolist()
    try:
        idx = sorted({int(i) for i in strokes})
    except (TypeError, ValueError) as exc:
        raise TypeError(
            f"{name} must be stroke indices or an (N,) bool mask, got {describe(strokes)}"
        ) from exc
    if idx and (idx[0] < 0 or idx[-1] >= num):
        raise ValueError(f"{name} must be indices in [0, {num}), got {idx}")
    return tuple(idx)

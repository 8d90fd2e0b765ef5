"""Temporal coherence of a sketch video: flicker (pixels) and stroke jitter (control points).

Both compare frame t+1 of the sketch with frame t carried along by the video's motion (a
:class:`~vecsketch.motion.Motion`: exact affines on synthetic clips, consistency-checked
optical flow on real ones), inside the foreground mask grown by ``dilate`` pixels.

flicker, for pair t (frame t -> t+1), with I the (slightly blurred) ink of the sketch, the
backward motion field b_t of frame t+1, the region R_t = dilate(mask_{t+1}) & {y : b_t(y) known}:

    I            = G_sigma * (1 - luma(sketch))             (Gaussian blur, sigma = ``blur``)
    W_t(y)       = I_t(y + b_t(y))                          (bilinear, ink 0 outside the frame)
    flicker_t    = sum_{y in R_t} |I_{t+1}(y) - W_t(y)| / |R_t|
    relative_t   = sum_{y in R_t} |I_{t+1}(y) - W_t(y)| / sum_{y in R_t} (I_{t+1}(y) + W_t(y))

``relative_t`` is in [0, 1]: 0 when the sketch moves exactly with the video, 1 when the ink of
frame t+1 and the carried ink of frame t do not overlap at all; it does not grow with the amount
of ink, which makes sparse strokes and dense edge maps comparable.

stroke jitter, for every control point p of frame t inside dilate(mask_t) where the motion is
known, with m_t the forward point map:

    e = |m_t(p) - p'|    (pixels; p' the same control point in frame t+1)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from vecsketch._checks import describe, require_finite, require_float, require_tensor, same_device
from vecsketch.flow import FlowField
from vecsketch.metrics.region import (
    DEFAULT_DILATE,
    check_frames,
    dilate_masks,
    gaussian_blur,
    ink,
    nearest_pixel,
    require_dilate,
)
from vecsketch.motion import Motion, as_motion, warp
from vecsketch.video import Clip

#: Gaussian sigma (pixels) applied to the ink before comparing. Bilinear warping of anti-aliased
#: 2-px lines by sub-pixel offsets leaves a residue (relative flicker 0.06 on a perfect sketch of
#: the synthetic clip); blurring both sides by 1 px lowers that floor to ~0.015 while 0.25 px of
#: stroke jitter still raises the score about fourfold (table in docs/metrics.md).
DEFAULT_FLICKER_BLUR = 1.0


def _check_masks(masks: object, t: int, h: int, w: int, ref: torch.Tensor) -> torch.Tensor:
    require_tensor("masks", masks)
    assert isinstance(masks, torch.Tensor)
    if masks.dtype != torch.bool or tuple(masks.shape) != (t, 1, h, w):
        raise ValueError(f"masks must be a ({t}, 1, {h}, {w}) bool tensor, got {describe(masks)}")
    same_device("masks", masks, "the sketch", ref)
    return masks


def _region_masks(
    explicit: torch.Tensor | None, motion: Motion, t: int, h: int, w: int, ref: torch.Tensor
) -> torch.Tensor | None:
    """The masks a metric uses: ``masks=`` if given, else those that came with the motion."""
    if explicit is not None:
        return _check_masks(explicit, t, h, w, ref)
    if motion.masks is not None:
        same_device("motion.masks", motion.masks, "the sketch", ref)
    return motion.masks


def _nanmean(values: torch.Tensor) -> float:
    ok = torch.isfinite(values)
    return float(values[ok].double().mean()) if bool(ok.any()) else math.nan


@dataclass
class FlickerResult:
    """Flicker of a sketch video (see the module docstring for the formulas).

    - ``mean``: mean of ``per_pair`` over pairs with a non-empty region (NaN if none): mean
      absolute ink change per region pixel, in ink units (0..1).
    - ``per_pair``: (T-1,) float64, NaN for a pair whose region is empty.
    - ``relative``: mean of ``per_pair_relative`` likewise, in [0, 1].
    - ``per_pair_relative``: (T-1,) float64.
    - ``pixels``: (T-1,) int64 region sizes |R_t|.
    - ``maps``: (T-1, 1, H, W) |I_{t+1} - W_t| inside R_t (0 outside) when asked for, else None.
    """

    mean: float
    per_pair: torch.Tensor
    relative: float
    per_pair_relative: torch.Tensor
    pixels: torch.Tensor
    maps: torch.Tensor | None = None


def flicker(
    sketch_frames: torch.Tensor,
    *,
    motion: object,
    masks: torch.Tensor | None = None,
    dilate: int = DEFAULT_DILATE,
    blur: float = DEFAULT_FLICKER_BLUR,
    return_maps: bool = False,
) -> FlickerResult:
    """How much the sketch's ink changes between frames beyond what the video's motion explains.

    Args:
        sketch_frames: (T, 3, H, W) or (T, 1, H, W) float in [0, 1], T >= 2 (white paper, dark
            ink, as :meth:`SketchVideo.render` gives).
        motion: a :class:`Motion`, a :class:`~vecsketch.video.Clip` with ground-truth
            ``foreground_affine`` (exact; its masks are used), a
            :class:`~vecsketch.flow.FlowField` (estimated; only forward-backward consistent
            pixels count), or a callable ``(src, dst, xy) -> xy``.
        masks: (T, 1, H, W) bool foreground masks; default: those carried by ``motion`` (the
            clip's); None anywhere: the whole frame.
        dilate: grow the masks by this many pixels (outline ink spills past the silhouette).
        blur: Gaussian sigma in pixels applied to the ink of every frame before warping and
            comparing (see :data:`DEFAULT_FLICKER_BLUR`); 0 compares raw pixels.
        return_maps: also return the per-pixel difference maps.

    Returns:
        a :class:`FlickerResult`; tensors on the sketch's device.

    A sketch that moves exactly with the motion scores ~0: only the bilinear resampling of
    anti-aliased ink differs (docs/metrics.md measures this floor). A blank sketch also scores 0:
    read flicker together with fidelity.
    """
    frames = check_frames("sketch_frames", sketch_frames, min_frames=2)
    dilate = require_dilate("dilate", dilate)
    if not (isinstance(blur, int | float) and not isinstance(blur, bool) and blur >= 0):
        raise ValueError(f"blur must be a Gaussian sigma >= 0 pixels, got {blur!r}")
    t, _, h, w = frames.shape
    m = as_motion(motion, num_frames=t, height=h, width=w, masks=masks, dtype=frames.dtype,
                  device=frames.device)  # fmt: skip
    same_device("motion", m.backward, "sketch_frames", frames)
    region_masks = _region_masks(masks, m, t, h, w, frames)

    with torch.no_grad():
        i = gaussian_blur(ink(frames), blur)
        carried = warp(i[:-1], m.backward.to(frames.dtype))  # (T-1, 1, H, W)
        region = m.backward_valid
        if region_masks is not None:
            region = region & dilate_masks(region_masks, dilate)[1:]
        r = region.to(frames.dtype)
        diff = (i[1:] - carried).abs() * r
        total = diff.sum(dim=(1, 2, 3)).double()
        pixels = region.sum(dim=(1, 2, 3))
        ink_sum = ((i[1:] + carried) * r).sum(dim=(1, 2, 3)).double()
        per_pair = torch.where(pixels > 0, total / pixels.clamp_min(1), torch.nan)
        # No ink on either side: nothing flickers (0/0 read as 0, not NaN).
        rel = torch.where(ink_sum > 0, total / ink_sum.clamp_min(1e-300), 0.0)
        rel = torch.where(pixels > 0, rel, torch.nan)
    return FlickerResult(
        mean=_nanmean(per_pair),
        per_pair=per_pair,
        relative=_nanmean(rel),
        per_pair_relative=rel,
        pixels=pixels.long(),
        maps=diff if return_maps else None,
    )


@dataclass
class JitterResult:
    """Stroke jitter in pixels (see the module docstring).

    - ``mean``, ``median``: over all counted control points of all pairs (NaN if none).
    - ``per_pair``: (T-1,) float64 mean per pair (NaN where no point was counted).
    - ``count``: (T-1,) int64 points counted per pair.
    - ``errors``: (K,) float64 every counted point's error, pairs in order.
    """

    mean: float
    median: float
    per_pair: torch.Tensor
    count: torch.Tensor
    errors: torch.Tensor


def stroke_jitter(
    points: torch.Tensor,
    *,
    motion: object,
    masks: torch.Tensor | None = None,
    dilate: int = DEFAULT_DILATE,
    size: tuple[int, int] | None = None,
) -> JitterResult:
    """How far control points move between frames relative to the object under them.

    Args:
        points: (T, N, 4, 2) float control points in pixels (x right, y down), T >= 2; the same
            index is the same stroke in every frame (``SketchVideo.points``).
        motion: as in :func:`flicker`.
        masks: (T, 1, H, W) bool; default those carried by ``motion``; None: every point in the
            frame counts.
        dilate: grow the masks by this many pixels (control points of outline strokes sit on or
            just past the silhouette).
        size: (height, width) of the canvas; needed only when ``motion`` is a callable and no
            masks are given.

    Returns:
        a :class:`JitterResult`. A point counts for pair t when it lies inside
        dilate(mask_t) and the motion is known there (inside the frame; for flow, at a
        forward-backward consistent pixel, extended outwards from the mask).

    A perfect sketch (points moved by the true motion) scores 0 with affine motion (to the points'
    rounding: about 1e-15 px in float64, 1e-6 px in float32); a
    static sketch on a moving object scores the object's motion.
    """
    require_float("points", require_tensor("points", points))
    if points.dim() != 4 or points.shape[-2:] != (4, 2) or points.shape[0] < 2:
        raise ValueError(f"points must have shape (T, N, 4, 2) with T >= 2, got {describe(points)}")
    require_finite("points", points)
    dilate = require_dilate("dilate", dilate)
    t = points.shape[0]
    if isinstance(motion, Motion | FlowField):
        h, w = int(motion.backward.shape[2]), int(motion.backward.shape[3])
    elif isinstance(motion, Clip):
        h, w = motion.height, motion.width
    elif masks is not None:
        h, w = int(masks.shape[-2]), int(masks.shape[-1])
    elif size is not None:
        h, w = int(size[0]), int(size[1])
    else:
        raise ValueError("size=(height, width) is needed when motion is a callable and no masks")
    m = as_motion(motion, num_frames=t, height=h, width=w, masks=masks, dtype=points.dtype,
                  device=points.device)  # fmt: skip
    same_device("motion", m.backward, "points", points)
    region_masks = _region_masks(masks, m, t, h, w, points)
    grown = None if region_masks is None else dilate_masks(region_masks, dilate)

    errors, per_pair, count = [], [], []
    with torch.no_grad():
        for k in range(t - 1):
            xy = points[k].reshape(-1, 2)
            moved, known = m.map_points(k, xy)
            if grown is not None:
                idx, inside = nearest_pixel(xy, h, w)
                known = known & inside & grown[k, 0].reshape(-1)[idx]
            e = (moved - points[k + 1].reshape(-1, 2)).norm(dim=-1)[known].double()
            errors.append(e)
            count.append(int(e.numel()))
            per_pair.append(float(e.mean()) if e.numel() else math.nan)
    pooled = torch.cat(errors) if errors else torch.zeros(0, dtype=torch.float64)
    return JitterResult(
        mean=float(pooled.mean()) if pooled.numel() else math.nan,
        median=float(pooled.quantile(0.5)) if pooled.numel() else math.nan,
        per_pair=torch.tensor(per_pair, dtype=torch.float64, device=points.device),
        count=torch.tensor(count, dtype=torch.int64, device=points.device),
        errors=pooled,
    )

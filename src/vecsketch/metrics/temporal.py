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

With ``widths``, jitter counts only the strokes drawn in both frames of a pair (width above
``visible_ratio`` = 0.3 x that frame's widest stroke in both frames): a stroke index may end one
mark and begin another while it is hidden, and that jump is not jitter.

Issue 16's measures, against raw optical flow (the sketcher's DIS, or Farneback, which it never
sees), with the forward flow f_t of input frame t -> t+1 at the pixels of frame t, R_t the mask of
frame t grown by 8 px, G a Gaussian of sigma 1.5 px and warp(X, f)(x) = X(x + f(x)):

    flicker_ratio_t = sum_{R_t} |G*S_t - warp(G*S_{t+1}, f_t)| / sum_{R_t} G*S_t     (S: ink)
    flow_floor_t    = sum_{R_t} |warp(G*E_{t+1}, dis_t) - warp(G*E_{t+1}, fb_t)|
                      / sum_{R_t} warp(G*E_{t+1}, dis_t)                             (E: Canny)

both averaged over t. The floor is the Farneback flicker_ratio of ink that moves exactly with DIS
(whose DIS flicker_ratio is 0): how far the two flows disagree where the object has edges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from vecsketch._checks import describe, require_finite, require_float, require_tensor, same_device
from vecsketch.flow import METHODS, FlowField, compute_flow
from vecsketch.metrics.fidelity import DEFAULT_CANNY, canny_edges
from vecsketch.metrics.region import (
    DEFAULT_DILATE,
    check_frames,
    dilate_masks,
    gaussian_blur,
    ink,
    nearest_pixel,
    require_dilate,
)
from vecsketch.motion import Motion, as_motion, motion_from_flow, warp
from vecsketch.video import Clip

#: Gaussian sigma (pixels) applied to the ink before comparing. Bilinear warping of anti-aliased
#: 2-px lines by sub-pixel offsets leaves a residue (relative flicker 0.06 on a perfect sketch of
#: the synthetic clip); blurring both sides by 1 px lowers that floor to ~0.015 while 0.25 px of
#: stroke jitter still raises the score about fourfold (table in docs/metrics.md).
DEFAULT_FLICKER_BLUR = 1.0

#: Issue 16's flicker and flow floor: G = a Gaussian of sigma 1.5 px, so that sub-pixel flow
#: error on 1-px lines is not flicker ...
RATIO_BLUR = 1.5
#: ... inside R_t = the mask of frame t grown by 8 px (the on-object region).
RATIO_DILATE = 8

#: A stroke is drawn in a frame when its width is above this share of that frame's widest stroke.
DEFAULT_VISIBLE_RATIO = 0.3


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
    flow: str | None = None,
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
        flow: None (default): ``motion`` as given. ``"dis"`` or ``"farneback"``: ``motion`` is
            the input :class:`~vecsketch.video.Clip`, and the motion is that optical flow of its
            frames (:func:`vecsketch.flow.compute_flow`, cached on disk) extended from the masks
            (:func:`motion_from_flow`), even when the clip has ground-truth affines. The
            sketcher follows DIS; Farneback is a flow it never sees.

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
    if flow is not None:
        if flow not in METHODS:
            raise ValueError(f"flow must be None or one of {METHODS}, got {flow!r}")
        if not isinstance(motion, Clip):
            raise TypeError(f"with flow={flow!r}, motion must be the input vecsketch.video.Clip "
                            f"(its frames give the flow), got {describe(motion)}")  # fmt: skip
        dev = motion.frames.device  # OpenCV computes on the host; the flow is ours to move
        ff = compute_flow(motion, method=flow)
        field = FlowField(ff.forward.to(dev), ff.backward.to(dev), ff.forward_mask.to(dev),
                          ff.backward_mask.to(dev))  # fmt: skip
        motion = motion_from_flow(field, motion.masks if masks is None else masks)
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
    - ``strokes``: (T-1, N) bool, the strokes counted in each pair (drawn in both frames) when
      jitter was measured over visible strokes; None when every stroke counted.
    """

    mean: float
    median: float
    per_pair: torch.Tensor
    count: torch.Tensor
    errors: torch.Tensor
    strokes: torch.Tensor | None = None


def visible_strokes(widths: torch.Tensor, *, ratio: float = DEFAULT_VISIBLE_RATIO) -> torch.Tensor:
    """Which strokes are drawn in each frame: width above ``ratio`` x that frame's widest stroke.

    Args:
        widths: (T, N) float stroke widths in pixels (``SketchVideo.widths``, after the
            visibility fade).
        ratio: share of the frame's widest stroke, in [0, 1).

    Returns:
        (T, N) bool on the device of ``widths``; a frame whose strokes all have width 0 draws none.
    """
    require_float("widths", require_tensor("widths", widths))
    if widths.dim() != 2:
        raise ValueError(f"widths must have shape (T, N), got {describe(widths)}")
    require_finite("widths", widths)
    if isinstance(ratio, bool) or not isinstance(ratio, int | float) or not 0 <= ratio < 1:
        raise ValueError(f"ratio must be a number in [0, 1), got {ratio!r}")
    widest = widths.detach().amax(dim=1, keepdim=True) if widths.shape[1] else widths[:, :1]
    return widths.detach() > ratio * widest.clamp_min(0)


def _pair_strokes(
    widths: object, visible: object, ratio: float, t: int, n: int, ref: torch.Tensor
) -> torch.Tensor | None:
    """(T-1, N) bool strokes counted per pair, or None when every stroke counts."""
    if visible is None:
        visible = widths is not None  # visible strokes are the default where widths are given
    if isinstance(visible, bool):
        if not visible:
            return None
        if widths is None:
            raise ValueError("visible=True needs widths=(T, N) stroke widths")
        require_tensor("widths", widths)
        assert isinstance(widths, torch.Tensor)
        if tuple(widths.shape) != (t, n):
            raise ValueError(f"widths must have shape ({t}, {n}) to match points, got "
                             f"{describe(widths)}")  # fmt: skip
        same_device("widths", widths, "points", ref)
        drawn = visible_strokes(widths, ratio=ratio)
    elif isinstance(visible, torch.Tensor):
        if visible.dtype != torch.bool or tuple(visible.shape) != (t, n):
            raise ValueError(f"visible must be a bool or a ({t}, {n}) bool tensor of the strokes "
                             f"drawn per frame, got {describe(visible)}")  # fmt: skip
        same_device("visible", visible, "points", ref)
        drawn = visible
    else:
        raise TypeError(f"visible must be None, a bool or a ({t}, {n}) bool tensor, got "
                        f"{describe(visible)}")  # fmt: skip
    return drawn[:-1] & drawn[1:]  # drawn in both frames of the pair


def stroke_jitter(
    points: torch.Tensor,
    *,
    motion: object,
    masks: torch.Tensor | None = None,
    dilate: int = DEFAULT_DILATE,
    size: tuple[int, int] | None = None,
    widths: torch.Tensor | None = None,
    visible: bool | torch.Tensor | None = None,
    visible_ratio: float = DEFAULT_VISIBLE_RATIO,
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
        widths: (T, N) float stroke widths in pixels (``SketchVideo.widths``); with them,
            jitter is measured over visible strokes by default.
        visible: None (default): over visible strokes when ``widths`` are given, else over
            every stroke (the behaviour before issue 16). True: over visible strokes (needs
            ``widths``); False: every stroke; a (T, N) bool tensor: the strokes drawn per frame.
            A stroke counts in pair t when it is drawn in frame t and in frame t+1.
        visible_ratio: a stroke is drawn in a frame when its width is above this share of that
            frame's widest stroke (:func:`visible_strokes`).

    Returns:
        a :class:`JitterResult`. A point counts for pair t when it lies inside
        dilate(mask_t) and the motion is known there (inside the frame; for flow, at a
        forward-backward consistent pixel, extended outwards from the mask), and, over visible
        strokes, when its stroke is drawn in both frames.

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
    pair_strokes = _pair_strokes(widths, visible, visible_ratio, t, points.shape[1], points)

    errors, per_pair, count = [], [], []
    with torch.no_grad():
        for k in range(t - 1):
            xy = points[k].reshape(-1, 2)
            moved, known = m.map_points(k, xy)
            if grown is not None:
                idx, inside = nearest_pixel(xy, h, w)
                known = known & inside & grown[k, 0].reshape(-1)[idx]
            if pair_strokes is not None:  # the 4 control points of a stroke share its verdict
                known = known & pair_strokes[k].repeat_interleave(4)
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
        strokes=pair_strokes,
    )


# ----------------------------------------------------------------------------- issue 16


def _forward_flow(
    flow: object, clip: Clip | torch.Tensor | None, t: int, h: int, w: int, name: str = "flow"
) -> torch.Tensor:
    """(T-1, 2, H, W) forward flow t -> t+1 at the pixels of frame t, from a method name (of the
    clip's frames), a :class:`FlowField` or a tensor."""
    if isinstance(flow, str):
        if flow not in METHODS:
            raise ValueError(f"{name} must be one of {METHODS}, a FlowField or a (T-1, 2, H, W) "
                             f"tensor, got {flow!r}")  # fmt: skip
        if clip is None:
            raise ValueError(f"{name}={flow!r} needs the input clip to compute the flow of")
        frames = clip.frames if isinstance(clip, Clip) else clip
        # OpenCV computes on the host; the flow is ours to put beside the frames.
        f = compute_flow(frames, method=flow).forward.to(frames.device)
    elif isinstance(flow, FlowField):
        f = flow.forward
    elif isinstance(flow, torch.Tensor):
        f = require_float(name, flow)
    else:
        raise TypeError(f"{name} must be one of {METHODS}, a FlowField or a (T-1, 2, H, W) "
                        f"tensor, got {describe(flow)}")  # fmt: skip
    if tuple(f.shape) != (t - 1, 2, h, w):
        raise ValueError(f"{name} must have shape ({t - 1}, 2, {h}, {w}), got {describe(f)}")
    require_finite(name, f)
    return f


def _ratio_regions(
    masks: torch.Tensor | None, dilate: int, t: int, h: int, w: int, ref: torch.Tensor
) -> torch.Tensor | None:
    """R_t = dilate(mask_t) for the frames t = 0 .. T-2 of each pair; None: the whole frame."""
    if masks is None:
        return None
    return dilate_masks(_check_masks(masks, t, h, w, ref), dilate)[:-1]


def _require_blur(blur: object) -> float:
    if isinstance(blur, bool) or not isinstance(blur, int | float) or not blur >= 0:
        raise ValueError(f"blur must be a Gaussian sigma >= 0 pixels, got {blur!r}")
    return float(blur)


def _ratio(diff: torch.Tensor, ref: torch.Tensor, region: torch.Tensor | None) -> torch.Tensor:
    """Per pair sum_R |diff| / sum_R ref, float64; NaN where the reference has no ink in R."""
    if region is not None:
        r = region.to(diff.dtype)
        diff, ref = diff * r, ref * r
    num = diff.sum(dim=(1, 2, 3)).double()
    den = ref.sum(dim=(1, 2, 3)).double()
    return torch.where(den > 0, num / den.clamp_min(1e-300), torch.nan)


@dataclass
class FlickerRatioResult:
    """Issue 16's flicker (see the module docstring); lower is better.

    - ``mean``: mean of ``per_pair`` over the pairs whose frame t has ink in R_t (NaN if none).
    - ``per_pair``: (T-1,) float64 changed ink over the ink of frame t inside R_t (0 when the
      sketch moves exactly with the flow; NaN where frame t has no ink there).
    - ``maps``: (T-1, 1, H, W) |G*S_t - warp(G*S_{t+1}, f_t)| inside R_t when asked for.
    """

    mean: float
    per_pair: torch.Tensor
    maps: torch.Tensor | None = None


def flicker_ratio(
    sketch_frames: torch.Tensor,
    clip: Clip | None,
    *,
    flow: object = "dis",
    masks: torch.Tensor | None = None,
    dilate: int = RATIO_DILATE,
    blur: float = RATIO_BLUR,
    return_maps: bool = False,
) -> FlickerRatioResult:
    """Flicker as issue 16 defines it, against a chosen optical flow of the input.

    ``per_pair[t] = sum_{R_t} |G*S_t - warp(G*S_{t+1}, f_t)| / sum_{R_t} G*S_t`` with S the ink
    of the sketch (or of a per-frame edge map drawn as ink), f_t the raw forward flow of input
    frame t -> t+1, R_t the mask of frame t grown by ``dilate`` px, G a Gaussian of sigma ``blur``.

    Args:
        sketch_frames: (T, 3, H, W) or (T, 1, H, W) float in [0, 1], T >= 2, white paper.
        clip: the input :class:`~vecsketch.video.Clip` (its frames give the flow, its masks the
            region), or None when ``flow`` is given as a field and ``masks`` (or none) as well.
        flow: ``"dis"`` (default: the flow the sketcher follows) or ``"farneback"`` (one it never
            sees), computed with :func:`vecsketch.flow.compute_flow` (cached); or a
            :class:`~vecsketch.flow.FlowField`; or a (T-1, 2, H, W) forward flow in pixels.
        masks: (T, 1, H, W) bool, overriding the clip's; none at all: the whole frame.
        dilate: pixels the masks grow by (8 in the issue).
        blur: sigma of G in pixels (1.5 in the issue: sub-pixel flow error on 1-px lines is not
            flicker); 0 compares raw ink.
        return_maps: also return the per-pixel difference maps.

    Returns:
        a :class:`FlickerRatioResult`, tensors on the sketch's device.
    """
    frames = check_frames("sketch_frames", sketch_frames, min_frames=2)
    if clip is not None and not isinstance(clip, Clip):
        raise TypeError(f"clip must be a vecsketch.video.Clip or None, got {describe(clip)}")
    t, _, h, w = frames.shape
    if clip is not None and (len(clip), clip.height, clip.width) != (t, h, w):
        raise ValueError(f"sketch_frames {tuple(frames.shape)} must match the clip: {len(clip)} "
                         f"frames of {clip.height}x{clip.width}")  # fmt: skip
    dilate = require_dilate("dilate", dilate)
    blur = _require_blur(blur)
    f = _forward_flow(flow, clip, t, h, w)
    same_device("flow", f, "sketch_frames", frames)
    region = _ratio_regions(clip.masks if masks is None and clip is not None else masks, dilate,
                            t, h, w, frames)  # fmt: skip
    with torch.no_grad():
        i = gaussian_blur(ink(frames.detach()), blur)
        carried = warp(i[1:], f.to(frames.dtype))  # frame t+1 read at x + f_t(x)
        diff = (i[:-1] - carried).abs()
        per_pair = _ratio(diff, i[:-1], region)
        if return_maps and region is not None:
            diff = diff * region.to(diff.dtype)
    return FlickerRatioResult(_nanmean(per_pair), per_pair, diff if return_maps else None)


@dataclass
class FlowFloorResult:
    """The flow floor of a clip (see :func:`flow_floor`).

    - ``mean``: mean of ``per_pair`` over pairs with edges in R_t (NaN if none).
    - ``per_pair``: (T-1,) float64 (NaN where the reference-warped edges miss R_t).
    """

    mean: float
    per_pair: torch.Tensor


def flow_floor(
    clip: Clip | torch.Tensor,
    masks: torch.Tensor | None = None,
    *,
    flows: tuple[object, object] = ("dis", "farneback"),
    edges: torch.Tensor | None = None,
    canny: tuple[float, float] = DEFAULT_CANNY,
    dilate: int = RATIO_DILATE,
    blur: float = RATIO_BLUR,
) -> FlowFloorResult:
    """How far two optical flows disagree where the object has edges: the lowest Farneback
    flicker (:func:`flicker_ratio`) that ink moving exactly with DIS can score.

    Canny's edges E_{t+1} of frame t+1, blurred as the flicker measure does (G), are warped to
    frame t once with each flow (a = reference, DIS; b = other, Farneback);
    ``per_pair[t] = sum_{R_t} |a - b| / sum_{R_t} a``, R_t the mask of frame t grown by ``dilate``.

    Args:
        clip: the input :class:`~vecsketch.video.Clip`, or its frames (T, 3, H, W) (then ``masks``
            or the whole frame).
        masks: (T, 1, H, W) bool, overriding the clip's.
        flows: (reference, other): each ``"dis"`` / ``"farneback"`` (computed from the frames,
            cached), a :class:`~vecsketch.flow.FlowField` or a (T-1, 2, H, W) forward flow.
        edges: (T, 1, H, W) bool or float in [0, 1] edge maps in place of Canny's (e.g. HED).
        canny: Canny's (low, high) thresholds on the 8-bit luma (whole frame, unmasked).
        dilate, blur: as in :func:`flicker_ratio` (8 px, sigma 1.5 px).

    Returns:
        a :class:`FlowFloorResult`: 0 when the two flows agree on every edge; a clip's
        Farneback flicker over this is the distance to the limit.
    """
    if isinstance(clip, Clip):
        frames, clip_masks = clip.frames, clip.masks
    elif isinstance(clip, torch.Tensor):
        frames, clip_masks = check_frames("clip", clip, min_frames=2), None
        if frames.shape[1] != 3:
            raise ValueError(f"clip must be a Clip or frames (T, 3, H, W), got {describe(clip)}")
    else:
        raise TypeError(f"clip must be a vecsketch.video.Clip or frames (T, 3, H, W), got "
                        f"{describe(clip)}")  # fmt: skip
    if frames.shape[0] < 2:
        raise ValueError(f"clip must have at least 2 frames, got {frames.shape[0]}")
    t, _, h, w = frames.shape
    if not isinstance(flows, tuple | list) or len(flows) != 2:
        raise TypeError(f"flows must be a pair (reference, other), got {describe(flows)}")
    dilate = require_dilate("dilate", dilate)
    blur = _require_blur(blur)
    fa = _forward_flow(flows[0], frames, t, h, w, "flows[0]")
    fb = _forward_flow(flows[1], frames, t, h, w, "flows[1]")
    if edges is None:
        e = canny_edges(frames, canny=canny).to(frames.dtype)
    else:
        require_tensor("edges", edges)
        if edges.dim() != 4 or tuple(edges.shape) != (t, 1, h, w):
            raise ValueError(f"edges must have shape ({t}, 1, {h}, {w}), got {describe(edges)}")
        e = edges.to(frames.dtype) if edges.dtype == torch.bool else require_float("edges", edges)
        same_device("edges", e, "the clip's frames", frames)
    region = _ratio_regions(clip_masks if masks is None else masks, dilate, t, h, w, frames)
    with torch.no_grad():
        g = gaussian_blur(e[1:].detach(), blur)
        a = warp(g, fa.to(g.dtype))
        b = warp(g, fb.to(g.dtype))
        per_pair = _ratio((a - b).abs(), a, region)
    return FlowFloorResult(_nanmean(per_pair), per_pair)

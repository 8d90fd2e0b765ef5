"""The motion of a clip: dense warp fields and a point map per frame pair.

The one home of :class:`Motion`, which every stage reads (the initialisation tracks strokes with
it, the temporal losses compare frames through it, the metrics judge coherence against it).

A :class:`Motion` describes how the content of a T-frame clip moves between consecutive frames
t -> t+1 (the T-1 "pairs"). It is built from

- ground truth: :func:`motion_from_affine` on a synthetic clip's ``foreground_affine`` (a point at
  pixel x of frame t is at ``A_{t+1} A_t^-1 x`` in frame t+1), exact;
- estimated optical flow: :func:`motion_from_flow` on a :class:`vecsketch.flow.FlowField`, kept
  only where the forward-backward check passed;
- any callable ``motion(src, dst, xy) -> xy'`` mapping pixel positions (..., 2) of frame ``src`` to
  frame ``dst``: :func:`motion_from_callable`;
- a clip, whichever it has: :func:`default_motion` (ground truth when there is one, else flow).

:func:`as_motion` turns any of these (or a ready :class:`Motion`) into one, which is what the
metrics call. :func:`warp` resamples an image with a backward field. :mod:`vecsketch.metrics`
re-exports all of these names.

Conventions: positions in pixels, x right, y down, pixel (i, j) has its centre at
(j + 0.5, i + 0.5); displacements (dx, dy) in pixels.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import torch
import torch.nn.functional as F

from vecsketch._checks import describe, require_float, require_tensor, same_device
from vecsketch.flow import FlowField, compute_flow, sample_bilinear
from vecsketch.imaging import nearest_pixel, pixel_centres
from vecsketch.video import Clip

__all__ = [
    "LAYERS",
    "Motion",
    "PointMap",
    "affine_point_map",
    "as_motion",
    "clip_motion",
    "default_motion",
    "motion_from_affine",
    "motion_from_callable",
    "motion_from_flow",
    "warp",
]

#: A point map: ``fn(src, dst, xy (..., 2)) -> (..., 2)`` positions in frame ``dst``.
PointMap = Callable[[int, int, torch.Tensor], torch.Tensor]

LAYERS = ("foreground", "background", "composite")


def warp(image: torch.Tensor, flow: torch.Tensor, *, padding: str = "zeros") -> torch.Tensor:
    """Backward warp: ``out(y) = image(y + flow(y))``, bilinear (``grid_sample``).

    Args:
        image: (B, C, H, W) float.
        flow: (B, 2, H, W) or (2, H, W) displacements (dx, dy) in pixels at the pixel centres of
            the *output*, pointing to where each output pixel is read in ``image``.
        padding: ``"zeros"`` (0 outside ``image``: no ink) or ``"border"``.

    Returns:
        (B, C, H, W), dtype and device of ``image``. A zero flow returns ``image`` (to rounding).
    """
    require_float("image", require_tensor("image", image))
    require_float("flow", require_tensor("flow", flow))
    if image.dim() != 4:
        raise ValueError(f"image must have shape (B, C, H, W), got {describe(image)}")
    b, _, h, w = image.shape
    if flow.dim() == 3:
        flow = flow[None].expand(b, -1, -1, -1)
    if flow.dim() != 4 or tuple(flow.shape) != (b, 2, h, w):
        raise ValueError(
            f"flow must have shape ({b}, 2, {h}, {w}) or (2, {h}, {w}) to match image, "
            f"got {describe(flow)}"
        )
    same_device("flow", flow, "image", image)
    if padding not in ("zeros", "border"):
        raise ValueError(f"padding must be 'zeros' or 'border', got {padding!r}")
    centres = pixel_centres(h, w, dtype=image.dtype, device=image.device)  # (H, W, 2)
    pos = centres[None] + flow.to(image.dtype).permute(0, 2, 3, 1)  # (B, H, W, 2)
    # align_corners=False: normalised -1 and 1 are the outer pixel edges, x = 0 and x = W.
    grid = torch.stack((pos[..., 0] * (2.0 / w) - 1.0, pos[..., 1] * (2.0 / h) - 1.0), dim=-1)
    return F.grid_sample(image, grid, mode="bilinear", padding_mode=padding, align_corners=False)


@dataclass
class Motion:
    """Motion between consecutive frames of a T-frame clip (pair t is frame t -> t+1).

    Attributes:
        backward: (T-1, 2, H, W) at the pixel centres y of frame t+1: where y was in frame t,
            as a displacement (``warp(frame_t, backward[t])`` predicts frame t+1).
        backward_valid: (T-1, 1, H, W) bool: the backward motion is known at y (and lands inside
            frame t).
        forward: (T-1, 2, H, W) at the pixel centres x of frame t: where x goes in frame t+1.
        forward_valid: (T-1, 1, H, W) bool.
        masks: (T, 1, H, W) bool foreground masks that come with the motion, or None.
        source: ``"affine"``, ``"flow"`` or ``"callable"`` (for reports).
        point_map: exact ``fn(src, dst, xy)`` when the motion is analytic; None: points are moved
            by sampling ``forward`` bilinearly.
    """

    backward: torch.Tensor
    backward_valid: torch.Tensor
    forward: torch.Tensor
    forward_valid: torch.Tensor
    masks: torch.Tensor | None = None
    source: str = ""
    point_map: PointMap | None = None

    def __post_init__(self) -> None:
        for name in ("backward", "forward"):
            f = require_float(name, require_tensor(name, getattr(self, name)))
            if f.dim() != 4 or f.shape[1] != 2:
                raise ValueError(f"{name} must have shape (T-1, 2, H, W), got {describe(f)}")
        p, _, h, w = self.backward.shape
        for name in ("forward", "backward_valid", "forward_valid"):
            x = getattr(self, name)
            require_tensor(name, x)
            want = (p, 2 if name == "forward" else 1, h, w)
            if tuple(x.shape) != want:
                raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")
            if name != "forward" and x.dtype != torch.bool:
                raise TypeError(f"{name} must be a bool tensor, got dtype {x.dtype}")
            same_device(name, x, "backward", self.backward)
        if self.masks is not None:
            require_tensor("masks", self.masks)
            if self.masks.dtype != torch.bool or tuple(self.masks.shape) != (p + 1, 1, h, w):
                raise ValueError(
                    f"masks must be a ({p + 1}, 1, {h}, {w}) bool tensor, "
                    f"got {describe(self.masks)}"
                )
            same_device("masks", self.masks, "backward", self.backward)

    def to(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> Motion:
        """This motion on ``device`` and/or with float fields in ``dtype``.

        Args:
            device: where every tensor goes (None: where it is).
            dtype: a floating dtype for ``backward`` and ``forward`` (None: keep theirs). The
                validity masks and ``masks`` stay bool whatever ``dtype`` says.

        Returns:
            a new :class:`Motion` with ``backward``/``forward`` (T-1, 2, H, W) float,
            ``backward_valid``/``forward_valid`` (T-1, 1, H, W) bool and ``masks``
            (T, 1, H, W) bool or None moved as :meth:`torch.Tensor.to` moves them: a tensor
            already on ``device`` in ``dtype`` is the same tensor, not a copy (so a motion on
            the CPU asked ``.to("cpu")`` shares its storage with this one; clone to own it).
            ``source`` and ``point_map`` are kept (a point map returns points on the device and
            in the dtype of the points it is given).
        """
        if dtype is not None and (
            not isinstance(dtype, torch.dtype) or not dtype.is_floating_point
        ):
            raise TypeError(f"dtype must be a floating torch.dtype or None, got {describe(dtype)}")
        if device is not None and not isinstance(device, (torch.device, str, int)):
            raise TypeError(
                f"device must be a torch.device, a device string or None, got {describe(device)}"
            )
        fields = {
            n: getattr(self, n).to(device=device, dtype=dtype) for n in ("backward", "forward")
        }
        flags = {n: getattr(self, n).to(device=device)
                 for n in ("backward_valid", "forward_valid")}  # fmt: skip
        masks = None if self.masks is None else self.masks.to(device=device)
        return replace(self, **fields, **flags, masks=masks)

    @property
    def num_pairs(self) -> int:
        return int(self.backward.shape[0])

    @property
    def num_frames(self) -> int:
        return self.num_pairs + 1

    @property
    def height(self) -> int:
        return int(self.backward.shape[2])

    @property
    def width(self) -> int:
        return int(self.backward.shape[3])

    def map_points(self, t: int, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Move points of frame ``t`` to frame ``t + 1``.

        Args:
            t: pair index, 0 <= t < T-1.
            xy: (M, 2) positions in frame t, pixels.

        Returns:
            ``(xy' (M, 2), known (M,) bool)``: predicted positions in frame t+1 (dtype of
            ``xy``), and whether the motion is known there (inside the frame and, for flow, at a
            forward-backward consistent pixel).
        """
        if not 0 <= t < self.num_pairs:
            raise IndexError(f"pair {t} out of range for {self.num_pairs} pairs")
        idx, inside = nearest_pixel(xy, self.height, self.width)
        known = inside & self.forward_valid[t, 0].reshape(-1)[idx]
        if self.point_map is not None:
            moved = self.point_map(t, t + 1, xy).to(xy.dtype)
        else:
            d = sample_bilinear(self.forward[t : t + 1].to(xy.dtype), xy[None])[0]
            moved = xy + d
        known = known & torch.isfinite(moved).all(-1)
        return moved, known


# ----------------------------------------------------------------------------- builders


def _fields_from_map(
    fn: PointMap, num_frames: int, height: int, width: int, *, dtype: torch.dtype, device
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Dense backward/forward fields and validity from a point map (at pixel centres)."""
    grid = pixel_centres(height, width, dtype=dtype, device=device).reshape(-1, 2)
    hi = torch.tensor([width, height], dtype=dtype, device=device)
    fields: dict[str, list[torch.Tensor]] = {"b": [], "bv": [], "f": [], "fv": []}
    for t in range(num_frames - 1):
        for key, src, dst in (("b", t + 1, t), ("f", t, t + 1)):
            out = fn(src, dst, grid)
            if not isinstance(out, torch.Tensor) or tuple(out.shape) != tuple(grid.shape):
                raise ValueError(
                    f"motion({src}, {dst}, xy) must return a tensor shaped like xy "
                    f"{tuple(grid.shape)}, got {describe(out)}"
                )
            out = out.to(dtype)
            # Valid where the mapped point is finite and lands inside the target frame: outside
            # it the target frame holds nothing to compare with.
            ok = torch.isfinite(out).all(-1) & (out >= 0).all(-1) & (out <= hi).all(-1)
            disp = (out - grid).nan_to_num(0.0).reshape(height, width, 2).permute(2, 0, 1)
            fields[key].append(disp)
            fields[key + "v"].append(ok.reshape(1, height, width))
    return tuple(torch.stack(fields[k]) for k in ("b", "bv", "f", "fv"))  # type: ignore[return-value]


def _affine3(a: torch.Tensor) -> torch.Tensor:
    """(T, 2, 3) -> (T, 3, 3) float64 homogeneous matrices (same device)."""
    out = torch.zeros(a.shape[0], 3, 3, dtype=torch.float64, device=a.device)
    out[:, :2] = a.to(torch.float64)
    out[:, 2, 2] = 1.0
    return out


def affine_point_map(affine: torch.Tensor) -> PointMap:
    """The point map of a layer with ground-truth affines ``affine`` (T, 2, 3).

    ``fn(src, dst, xy) = A_dst A_src^-1 xy`` (homogeneous), computed in float64.
    """
    a3 = _affine3(affine)
    inv = torch.linalg.inv(a3)

    def fn(src: int, dst: int, xy: torch.Tensor) -> torch.Tensor:
        # Only this 3 x 3 matrix crosses to the points' device (the affines stay where they are).
        m = (a3[dst] @ inv[src]).to(xy.device)
        p = xy.to(torch.float64)
        out = p @ m[:2, :2].T + m[:2, 2]
        return out.to(xy.dtype)

    return fn


def motion_from_affine(clip: Clip, *, layer: str = "foreground") -> Motion:
    """Exact motion of a synthetic clip from its ground-truth affines.

    Args:
        clip: a :class:`~vecsketch.video.Clip` with ``foreground_affine`` (and
            ``background_affine`` for ``layer="background"`` / ``"composite"``), T >= 2.
        layer: ``"foreground"`` (default): the object's motion everywhere, extrapolated past its
            silhouette, which is the motion of a sketch *of the object* (its outline ink lies
            partly outside the mask and moves with the object); ``"background"``: the camera's;
            ``"composite"``: the object's on its mask, the background's elsewhere (the motion of
            the video's pixels).

    Returns:
        a :class:`Motion` on the clip's device, in the dtype of ``clip.frames``, with
        ``clip.masks`` attached and an exact ``point_map``. Fields are valid wherever the mapped
        pixel lands inside the other frame.
    """
    if not isinstance(clip, Clip):
        raise TypeError(f"clip must be a vecsketch.video.Clip, got {describe(clip)}")
    if layer not in LAYERS:
        raise ValueError(f"layer must be one of {LAYERS}, got {layer!r}")
    if len(clip) < 2:
        raise ValueError(f"clip must have at least 2 frames for motion, got {len(clip)}")
    need = ["foreground_affine"] if layer == "foreground" else ["background_affine"]
    if layer == "composite":
        need.append("foreground_affine")
    for name in need:
        if getattr(clip, name) is None:
            raise ValueError(
                f"clip has no ground-truth {name} (layer={layer!r}); on real clips use "
                "motion_from_flow(vecsketch.flow.compute_flow(clip), clip.masks)"
            )
    device, dtype = clip.frames.device, clip.frames.dtype
    if layer == "composite" and clip.masks is None:
        raise ValueError("layer='composite' needs clip.masks to tell foreground from background")
    # The affines (and the composite's masks) were checked above: none is None here.
    fg_affine, bg_affine = clip.foreground_affine, clip.background_affine
    if layer == "foreground":
        assert fg_affine is not None
        fn = affine_point_map(fg_affine)
    elif layer == "background":
        assert bg_affine is not None
        fn = affine_point_map(bg_affine)
    else:
        assert fg_affine is not None and bg_affine is not None and clip.masks is not None
        fg = affine_point_map(fg_affine)
        bg = affine_point_map(bg_affine)
        masks = clip.masks

        def fn(src: int, dst: int, xy: torch.Tensor) -> torch.Tensor:
            idx, inside = nearest_pixel(xy, clip.height, clip.width)
            on_fg = inside & masks[src, 0].reshape(-1)[idx]
            return torch.where(on_fg[..., None], fg(src, dst, xy), bg(src, dst, xy))

    b, bv, f, fv = _fields_from_map(fn, len(clip), clip.height, clip.width, dtype=dtype,
                                    device=device)  # fmt: skip
    return Motion(b, bv, f, fv, masks=clip.masks, source=f"affine:{layer}", point_map=fn)


def _extend_from_masks(
    field: torch.Tensor, valid: torch.Tensor, masks: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Copy each pixel's motion from the nearest mask pixel (per frame; empty masks untouched)."""
    from scipy.ndimage import distance_transform_edt

    field, valid = field.clone(), valid.clone()
    for t in range(field.shape[0]):
        m = masks[t, 0].cpu().numpy()
        if not m.any() or m.all():
            continue
        _, (iy, ix) = distance_transform_edt(~m, return_indices=True)
        iy_t = torch.from_numpy(iy.astype(np.int64)).to(field.device)
        ix_t = torch.from_numpy(ix.astype(np.int64)).to(field.device)
        field[t] = field[t][:, iy_t, ix_t]
        valid[t] = valid[t][:, iy_t, ix_t]
    return field, valid


def motion_from_flow(
    flow: FlowField, masks: torch.Tensor | None = None, *, extend: bool = True
) -> Motion:
    """Motion from estimated optical flow, known only where the flow is consistent.

    Args:
        flow: a :class:`~vecsketch.flow.FlowField` (forward/backward (T-1, 2, H, W) and their
            forward-backward consistency masks).
        masks: (T, 1, H, W) bool foreground masks, or None.
        extend: with ``masks``, replace the flow outside each frame's mask (and its validity) by
            that of the nearest mask pixel. Why: the sketch's ink near the outline moves with the
            object, while the flow just outside the silhouette follows the background (or, on
            white-background crops, is undetermined); copying the object's motion outwards is
            the same choice ``motion_from_affine(layer="foreground")`` makes exactly.

    Returns:
        a :class:`Motion` on the flow's device: ``backward`` = ``flow.backward``,
        ``backward_valid`` = ``flow.backward_mask`` (extended as above), likewise forward; points
        are moved by sampling the forward flow bilinearly.
    """
    if not isinstance(flow, FlowField):
        raise TypeError(f"flow must be a vecsketch.flow.FlowField, got {describe(flow)}")
    b, bv = flow.backward, flow.backward_mask
    f, fv = flow.forward, flow.forward_mask
    if masks is not None:
        require_tensor("masks", masks)
        p, _, h, w = b.shape
        if masks.dtype != torch.bool or tuple(masks.shape) != (p + 1, 1, h, w):
            raise ValueError(
                f"masks must be a ({p + 1}, 1, {h}, {w}) bool tensor matching the flow, "
                f"got {describe(masks)}"
            )
        same_device("masks", masks, "flow.backward", b)
        if extend:
            b, bv = _extend_from_masks(b, bv, masks[1:])  # backward lives on frame t+1
            f, fv = _extend_from_masks(f, fv, masks[:-1])  # forward on frame t
    return Motion(b, bv, f, fv, masks=masks, source="flow")


def motion_from_callable(
    fn: PointMap,
    num_frames: int,
    height: int,
    width: int,
    *,
    masks: torch.Tensor | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Motion:
    """Motion from a point map ``fn(src, dst, xy (..., 2)) -> (..., 2)`` (pixels).

    ``fn`` is evaluated at every pixel centre for ``(t+1, t)`` (backward fields) and ``(t, t+1)``
    (forward); it is also used as the exact ``point_map``. Valid where the result is finite and
    inside the frame.
    """
    if not callable(fn):
        raise TypeError(f"fn must be callable (src, dst, xy) -> xy, got {describe(fn)}")
    if num_frames < 2:
        raise ValueError(f"num_frames must be >= 2 for motion, got {num_frames}")
    b, bv, f, fv = _fields_from_map(fn, num_frames, height, width, dtype=dtype,
                                    device=device)  # fmt: skip
    return Motion(b, bv, f, fv, masks=masks, source="callable", point_map=fn)


def default_motion(clip: Clip, *, flow_method: str = "dis", cache: bool = True) -> Motion:
    """The motion of a clip: exact affines when the clip has them, else optical flow.

    What :func:`vecsketch.metrics.evaluate` uses. Flow comes from
    :func:`vecsketch.flow.compute_flow` (cached on disk) and is extended from the masks
    (:func:`motion_from_flow`). Compute it once and pass it to every ``evaluate`` call of a
    benchmark, so all methods are judged against the same motion.

    Args:
        clip: a :class:`~vecsketch.video.Clip` of T >= 2 frames (T, 3, H, W).

    Returns:
        a :class:`Motion` of T frames of H x W on the clip's device.
    """
    if not isinstance(clip, Clip):
        raise TypeError(f"clip must be a vecsketch.video.Clip, got {describe(clip)}")
    if clip.foreground_affine is not None:
        return motion_from_affine(clip)
    return motion_from_flow(compute_flow(clip, method=flow_method, cache=cache), clip.masks)


def as_motion(
    motion: object,
    *,
    num_frames: int,
    height: int,
    width: int,
    masks: torch.Tensor | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
    name: str = "motion",
) -> Motion:
    """Turn a ``motion`` argument into a :class:`Motion` of ``num_frames`` frames of H x W.

    Accepts a :class:`Motion`, a :class:`~vecsketch.video.Clip` with ground-truth affines
    (foreground layer), a :class:`~vecsketch.flow.FlowField` (extended from ``masks`` when
    given), or a point map callable. Raises naming ``name`` when it is none of these or its size
    does not match.
    """
    if isinstance(motion, Motion):
        m = motion
    elif isinstance(motion, Clip):
        if motion.foreground_affine is None:
            raise ValueError(
                f"{name} is a Clip without ground-truth foreground_affine; for real clips pass "
                "vecsketch.flow.compute_flow(clip) (a FlowField) instead"
            )
        m = motion_from_affine(motion)
    elif isinstance(motion, FlowField):
        m = motion_from_flow(motion, masks)
    elif callable(motion):
        m = motion_from_callable(motion, num_frames, height, width, masks=masks, dtype=dtype,
                                 device=device)  # fmt: skip
    else:
        raise TypeError(
            f"{name} must be a Motion, a Clip with ground-truth affines, a FlowField or a "
            f"callable (src, dst, xy) -> xy, got {describe(motion)}"
        )
    if (m.num_frames, m.height, m.width) != (num_frames, height, width):
        raise ValueError(
            f"{name} describes {m.num_frames} frames of {m.height}x{m.width} but the sketch has "
            f"{num_frames} frames of {height}x{width}"
        )
    return m


def clip_motion(
    clip: Clip, method: str = "dis", *, device: torch.device | str | None = None,
    dtype: torch.dtype | None = None, progress: bool = False
) -> Motion:
    """The motion of a clip: forward-backward checked optical flow between neighbouring frames
    (:func:`~vecsketch.flow.compute_flow`, cached on disk), extended from the masks
    (:func:`motion_from_flow`), on ``device`` in ``dtype`` (default: the clip's); ``progress``
    shows a bar while the flow is computed.

    Returns:
        a :class:`Motion` with (T-1, 2, H, W) flows in pixels and (T-1, 1, H, W) bool validity.

    Example:
        >>> import torch
        >>> from vecsketch.data import synthetic_clip
        >>> from vecsketch.motion import clip_motion
        >>> m = clip_motion(synthetic_clip(frames=3, size=24), dtype=torch.float64)
        >>> tuple(m.forward.shape), m.forward.dtype
        ((2, 2, 24, 24), torch.float64)
    """
    device = clip.frames.device if device is None else torch.device(device)
    dtype = clip.frames.dtype if dtype is None else dtype
    flow = compute_flow(clip, method=method, progress=progress)
    masks = clip.masks.cpu() if clip.masks is not None else None
    return motion_from_flow(flow, masks).to(device, dtype)

"""Stroke initialisation: where strokes start, their initial shape, and how they span frames.

Cross-frame initialisation (the paper's): per frame t, score pixels by
``saliency_t * (1 - XDoG(frame_t))`` (times the foreground mask when masks are given, so strokes
start on the object whose atlas the losses use) and draw N candidate points
(:func:`~vecsketch.init.sampling.sample_points`). Of the N x T candidates, N are drawn uniformly
without replacement: stroke n's *source* is candidate c_n in frame f_n. Each stroke is built
around its point (:func:`random_walk_strokes`) and copied to every frame at the same (x, y); the
warm-up (:func:`~vecsketch.init.warmup.warmup`) then moves every copy to the corresponding
position through the atlas.

(The reference code instead gives stroke n the n-th candidate of a uniformly drawn frame, with
replacement over frames; both pick each source frame with probability 1/T.)

Frame-wise initialisation (the frame-wise baseline): each frame draws its own N points and
strokes, unrelated between frames.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from vecsketch._checks import (
    describe,
    require_float,
    require_positive_int,
    require_range,
    require_shape,
    require_tensor,
    same_device,
)
from vecsketch.contours import contour_map
from vecsketch.imaging import gaussian_blur
from vecsketch.init.saliency import clip_saliency, fallback_saliency
from vecsketch.init.sampling import sample_points
from vecsketch.init.xdog import xdog

__all__ = [
    "random_walk_strokes",
    "tangent_strokes",
    "contour_tangents",
    "stroke_probability",
    "cross_frame_init",
    "framewise_init",
]

#: Where strokes start and how they are shaped: ``"paper"`` - saliency x (1 - XDoG) and random
#: walks (CLIPasso, the paper); ``"contours"`` - saliency x contours (the silhouette and the
#: object's main edges, :func:`~vecsketch.contours.contour_map`) and straight strokes along them.
INIT_KINDS = ("paper", "contours")

SaliencyLike = (
    torch.Tensor | nn.Module | Callable[[torch.Tensor, torch.Tensor | None], torch.Tensor] | None
)


def random_walk_strokes(
    starts: torch.Tensor,
    *,
    height: int,
    width: int,
    step: float = 0.025,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Cubic strokes grown from their first control point by a random walk.

    ``P_0 = start``, ``P_{k+1} = P_k + (U(-step, step) * width, U(-step, step) * height)`` for
    k = 0, 1, 2 (the reference: ``radius 0.05 * (rand - 0.5)`` of the canvas per point).

    Args:
        starts: (N, 2) float, pixels (x right, y down).
        height, width: canvas size in pixels.
        step: largest move per point as a fraction of the canvas.
        generator: a ``torch.Generator`` on ``starts``' device.
    Returns:
        (N, 4, 2), starts' dtype and device.
    """
    starts = require_float("starts", require_tensor("starts", starts))
    require_shape("starts", starts, (None, 2), "(N, 2)")
    require_positive_int("height", height)
    require_positive_int("width", width)
    if not (isinstance(step, (int, float)) and math.isfinite(step) and step >= 0):
        raise ValueError(f"step must be a number >= 0, got {step!r}")
    n = starts.shape[0]
    u = torch.rand(n, 3, 2, generator=generator, device=starts.device, dtype=starts.dtype)
    scale = torch.tensor([width, height], dtype=starts.dtype, device=starts.device)
    moves = (2.0 * u - 1.0) * step * scale
    walk = torch.cumsum(moves, dim=1)
    return torch.cat([starts[:, None], starts[:, None] + walk], dim=1)


def tangent_strokes(
    starts: torch.Tensor, tangents: torch.Tensor, length: float | torch.Tensor
) -> torch.Tensor:
    """Straight cubic strokes centred on ``starts`` along ``tangents``, control points evenly
    spaced: ``P_k = start + (k / 3 - 1 / 2) * length * tangent``.

    Args:
        starts: (N, 2) float, pixels.
        tangents: (N, 2) unit directions.
        length: stroke length in pixels (a number or an (N,) tensor).
    Returns:
        (N, 4, 2), starts' dtype and device.
    """
    starts = require_float("starts", require_tensor("starts", starts))
    require_shape("starts", starts, (None, 2), "(N, 2)")
    require_shape("tangents", tangents, (starts.shape[0], 2), f"({starts.shape[0]}, 2)")
    k = torch.arange(4, dtype=starts.dtype, device=starts.device) / 3.0 - 0.5
    length = torch.as_tensor(length, dtype=starts.dtype, device=starts.device).reshape(-1, 1, 1)
    return starts[:, None] + k[None, :, None] * length * tangents.to(starts.dtype)[:, None]


def contour_tangents(
    contours: torch.Tensor, frames: torch.Tensor, xy: torch.Tensor, *, sigma: float = 2.0
) -> torch.Tensor:
    """Direction of the contour through each point: the structure tensor's minor eigenvector.

    ``J = G_sigma * (grad C grad C^T)`` of the contour map ``C`` of the point's frame, read at
    the point; the tangent is the eigenvector of J's smaller eigenvalue (across the gradient).

    Args:
        contours: (T, 1, H, W) contour maps in [0, 1].
        frames: (M,) int64 frame of each point.
        xy: (M, 2) pixels.
        sigma: integration scale, pixels.
    Returns:
        (M, 2) unit vectors (x right, y down); (1, 0) where the map is flat.
    """
    c = gaussian_blur(contours.to(xy.dtype), 1.0)
    p = F.pad(c, (1, 1, 1, 1), mode="replicate")
    gx = 0.5 * (p[..., 1:-1, 2:] - p[..., 1:-1, :-2])
    gy = 0.5 * (p[..., 2:, 1:-1] - p[..., :-2, 1:-1])
    j = gaussian_blur(torch.cat([gx * gx, gx * gy, gy * gy], 1), sigma)  # (T, 3, H, W)
    h, w = c.shape[-2:]
    col = xy[:, 0].floor().long().clamp(0, w - 1)
    row = xy[:, 1].floor().long().clamp(0, h - 1)
    a, b, d = (j[frames, i, row, col] for i in range(3))
    # Orientation of the dominant gradient: 0.5 atan2(2b, a - d); the tangent is across it.
    theta = 0.5 * torch.atan2(2.0 * b, a - d) + 0.5 * math.pi
    flat = (a + d) <= 1e-12
    t = torch.stack([torch.cos(theta), torch.sin(theta)], -1)
    return torch.where(flat[:, None], torch.tensor([1.0, 0.0], dtype=xy.dtype, device=xy.device), t)


def _check_frames(frames: object) -> torch.Tensor:
    frames = require_float("frames", require_tensor("frames", frames))
    require_shape("frames", frames, (None, 3, None, None), "(T, 3, H, W)")
    require_range("frames", frames, 0.0, 1.0)
    return frames


def _check_masks(masks: object, frames: torch.Tensor) -> torch.Tensor | None:
    if masks is None:
        return None
    masks = require_tensor("masks", masks)
    t, _, h, w = frames.shape
    if masks.dim() == 4 and masks.shape[1] == 1:  # a Clip's (T, 1, H, W) masks
        masks = masks[:, 0]
    require_shape("masks", masks, (t, h, w), f"(T, H, W) or (T, 1, H, W) = ({t}, {h}, {w})")
    same_device("masks", masks, "frames", frames)
    masks = masks.to(frames.dtype)
    require_range("masks", masks, 0.0, 1.0)
    return masks


def stroke_probability(
    frames: torch.Tensor,
    *,
    saliency: SaliencyLike = None,
    masks: torch.Tensor | None = None,
    use_xdog: bool = True,
    contours: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-frame sampling scores ``saliency * (1 - XDoG) * mask`` (or ``saliency * contours``).

    Args:
        frames: (T, 3, H, W) RGB in [0, 1].
        saliency: None (:func:`fallback_saliency`), a (T, H, W) tensor of precomputed maps, a ViT
            tower with ``cls_attention`` (:func:`clip_saliency`), or a callable
            ``f(image (3, H, W), mask (H, W) or None) -> (H, W)``.
        masks: (T, H, W) foreground masks in [0, 1], or None.
        use_xdog: multiply by ``1 - XDoG`` (the reference does).
        contours: (T, 1, H, W) contour maps to multiply by instead of ``1 - XDoG`` (then
            ``use_xdog`` is ignored): strokes start only on contours.
    Returns:
        (T, H, W) scores >= 0, frames' dtype and device.
    """
    frames = _check_frames(frames)
    masks = _check_masks(masks, frames)
    t, _, h, w = frames.shape
    if saliency is None:
        sal = fallback_saliency(frames, masks)
    elif isinstance(saliency, torch.Tensor):
        require_shape("saliency", saliency, (t, h, w), f"(T, H, W) = ({t}, {h}, {w})")
        same_device("saliency", saliency, "frames", frames)
        sal = saliency.to(frames.dtype)
        if bool((sal < 0).any()) or not bool(torch.isfinite(sal).all()):
            raise ValueError("saliency must be finite and >= 0")
    elif callable(getattr(saliency, "cls_attention", None)):
        sal = clip_saliency(frames, saliency, mask=masks)  # type: ignore[arg-type]  # has cls_attention: a ViT tower
    elif callable(saliency):
        maps = []
        for i in range(t):
            s = saliency(frames[i], None if masks is None else masks[i])
            if not isinstance(s, torch.Tensor) or s.shape != (h, w):
                raise ValueError(f"saliency(frame, mask) must return ({h}, {w}), got {describe(s)}")
            maps.append(s.to(frames.dtype))
        sal = torch.stack(maps)
    else:
        raise TypeError(
            "saliency must be None, a (T, H, W) tensor, a ViT tower or a callable, got "
            f"{describe(saliency)}"
        )
    prob = sal.clamp(min=0)
    if contours is not None:
        require_shape("contours", contours, (t, 1, h, w), f"(T, 1, H, W) = ({t}, 1, {h}, {w})")
        # A floor on the saliency: every contour can be drawn, the salient ones more often.
        prob = (0.25 + 0.75 * prob) * contours[:, 0].to(prob.dtype)
    elif use_xdog:
        prob = prob * (1.0 - xdog(frames))
    if masks is not None:
        prob = prob * masks
    return prob


def _sample_all(
    prob: torch.Tensor, n: int, temperature: float, generator: torch.Generator | None
) -> torch.Tensor:
    out = []
    for i in range(prob.shape[0]):
        try:
            out.append(sample_points(prob[i], n, temperature=temperature, generator=generator))
        except ValueError as exc:
            raise ValueError(f"frame {i}: {exc}") from exc
    return torch.stack(out)  # (T, n, 2)


def _candidates(
    frames, n, saliency, masks, generator, temperature, use_xdog, kind, given=None
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """What both initialisations share: ``(frames, contours or None, candidate start points
    (T, n, 2))``, n points sampled per frame from :func:`stroke_probability`.

    The generator draws only here and in what each caller does next, in that order, so both
    initialisations draw exactly what they drew when each had its own copy of these lines.
    """
    require_positive_int("n", n)
    frames = _check_frames(frames)
    contours = _contours(frames, masks, kind, given)
    prob = stroke_probability(frames, saliency=saliency, masks=masks, use_xdog=use_xdog,
                              contours=contours)  # fmt: skip
    return frames, contours, _sample_all(prob, n, temperature, generator)


def cross_frame_init(
    frames: torch.Tensor,
    n: int,
    *,
    saliency: SaliencyLike = None,
    masks: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    temperature: float = 0.3,
    step: float = 0.025,
    use_xdog: bool = True,
    kind: str = "paper",
    length: float = 0.08,
    contours: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The paper's cross-frame initialisation (module docstring), before the warm-up.

    Args:
        frames: (T, 3, H, W) RGB in [0, 1].
        n: number of strokes N.
        saliency, masks, use_xdog: see :func:`stroke_probability`.
        generator: a ``torch.Generator`` on ``frames``' device.
        temperature: sampling softmax temperature.
        step: random-walk step of :func:`random_walk_strokes` (``kind="paper"``).
        kind: ``"paper"`` (saliency x (1 - XDoG), random walks) or ``"contours"`` (saliency x
            contours, straight strokes along them): :data:`INIT_KINDS`.
        length: stroke length of ``kind="contours"``, a fraction of the canvas's long side.
        contours: (T, 1, H, W) contour maps in {0, 1} to use with ``kind="contours"`` (e.g.
            HED's, :func:`~vecsketch.contours.hed_maps`); None: :func:`contour_map` of the
            frames and masks.
    Returns:
        ``(source_points, source_frames, points)``: (N, 4, 2) strokes in their source frames,
        (N,) int64 source frame indices, and (T, N, 4, 2) the same strokes copied to every frame
        (an independent tensor, ready to warm up).
    """
    frames, contours, cand = _candidates(frames, n, saliency, masks, generator, temperature,
                                         use_xdog, kind, contours)  # fmt: skip
    t, _, h, w = frames.shape
    pick = torch.randperm(t * n, generator=generator, device=frames.device)[:n]
    source_frames = torch.div(pick, n, rounding_mode="floor")
    starts = cand.reshape(t * n, 2)[pick]
    source_points = _shape(starts, source_frames, contours, h, w, step, length, generator)
    points = source_points[None].expand(t, n, 4, 2).clone()
    return source_points, source_frames, points


def framewise_init(
    frames: torch.Tensor,
    n: int,
    *,
    saliency: SaliencyLike = None,
    masks: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    temperature: float = 0.3,
    step: float = 0.025,
    use_xdog: bool = True,
    kind: str = "paper",
    length: float = 0.08,
    contours: torch.Tensor | None = None,
) -> torch.Tensor:
    """Independent initialisation of every frame (the frame-wise baseline).

    Arguments as :func:`cross_frame_init`. Returns (T, N, 4, 2): stroke n of frame t starts at
    frame t's n-th sampled point; strokes of different frames are unrelated.
    """
    frames, contours, cand = _candidates(frames, n, saliency, masks, generator, temperature,
                                         use_xdog, kind, contours)  # fmt: skip
    t, _, h, w = frames.shape
    which = torch.arange(t, device=frames.device).repeat_interleave(n)
    strokes = _shape(cand.reshape(t * n, 2), which, contours, h, w, step, length, generator)
    return strokes.view(t, n, 4, 2)


def _contours(
    frames: torch.Tensor, masks: torch.Tensor | None, kind: str, given: torch.Tensor | None = None
) -> torch.Tensor | None:
    if kind not in INIT_KINDS:
        raise ValueError(f"kind must be one of {INIT_KINDS}, got {kind!r}")
    if kind == "paper":
        return None  # the paper's init samples on XDoG, not on contours
    if given is not None:
        t, _, h, w = frames.shape
        given = require_tensor("contours", given)
        require_shape("contours", given, (t, 1, h, w), f"(T, 1, H, W) = ({t}, 1, {h}, {w})")
        return given.to(frames.dtype)
    m = _check_masks(masks, frames)
    return contour_map(frames, None if m is None else (m > 0.5)[:, None])


def _shape(starts, frames, contours, h, w, step, length, generator) -> torch.Tensor:
    """Strokes around their start points: random walks (paper) or along the contours."""
    if contours is None:
        return random_walk_strokes(starts, height=h, width=w, step=step, generator=generator)
    if not (isinstance(length, (int, float)) and math.isfinite(length) and length > 0):
        raise ValueError(f"length must be a positive fraction of the canvas, got {length!r}")
    tangents = contour_tangents(contours, frames, starts)
    return tangent_strokes(starts, tangents, length * max(h, w))

"""Per-stroke visibility: a stroke fades out in the frames where it draws no contour.

The same N strokes live in every frame, but an object that turns shows different contours over
time: a stroke that outlines the near flank early on lies inside the body once the dog has
turned, where a person would not draw it. Rather than keep such a stroke on paper (a mark in
the middle of the body) or tear it across the body to the nearest contour (it would flicker),
its width fades to zero in those frames and back where it draws a contour again.

With ``d_n^t`` the mean distance (pixels) of stroke n's samples to the nearest contour in frame
t (contour maps from :func:`~vecsketch.contours.contour_map`)::

    a_n^t = clamp((threshold + softness - d_n^t) / (2 softness), 0, 1)    (1 on a contour, 0 far)
    v_n^t = min(a_n^t, (G_sigma * a_n)(t))                                 (smoothed along time)

and the widths become ``w_n^t v_n^t``. Smoothing over ``sigma`` frames turns a stroke's
disappearance into a fade over a few frames instead of a blink; the minimum keeps it invisible in
the frames where it draws nothing (a stroke left behind for one frame by fast motion is not shown
there at half strength). Strokes keep their positions, so
their identity and their motion are untouched.

Strokes with lifetimes (``SketchConfig.lifetimes``): where stroke n breaks at frame t (one mark
ends at t - 1, another begins at t; ``same_life[t, n]`` False), the smoothing runs within each
life (a break counts as invisible beyond it, so the old mark fades out and the new one in) and
the visibility is 0 at the two frames of the break, t - 1 and t (:func:`life_breaks`): no frame
shows the stroke jump from one mark to the other.
"""

from __future__ import annotations

import torch

from vecsketch._checks import (
    describe,
    require_float,
    require_number,
    require_shape,
    require_tensor,
)
from vecsketch.imaging import gaussian_kernel1d

__all__ = ["contour_distance", "stroke_visibility", "life_breaks"]


def contour_distance(points: torch.Tensor, distance: torch.Tensor, *, samples: int = 8) -> torch.Tensor:
    """Mean distance (pixels) of each stroke's samples to the nearest contour, per frame.

    Args:
        points: (T, N, 4, 2) control points, pixels.
        distance: (T, 1, H, W) distance field of the contours (0 on them).
        samples: samples per stroke, ends included (>= 2).
    Returns:
        (T, N) in points' dtype (no gradient).
    """
    from vecsketch.bezier import evaluate
    from vecsketch.flow import sample_bilinear

    points = require_float("points", require_tensor("points", points))
    require_shape("points", points, (None, None, 4, 2), "(T, N, 4, 2)")
    t_count, n = points.shape[:2]
    require_shape("distance", distance, (t_count, 1, None, None), f"({t_count}, 1, H, W)")
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 2:
        raise ValueError(f"samples must be an int >= 2, got {describe(samples)}")
    s = torch.linspace(0, 1, samples, dtype=points.dtype, device=points.device)
    with torch.no_grad():
        xy = evaluate(points.detach(), s).reshape(t_count, -1, 2)
        d = sample_bilinear(distance.to(points.dtype), xy)[..., 0]
    return d.reshape(t_count, n, samples).mean(-1)


def stroke_visibility(
    points: torch.Tensor,
    distance: torch.Tensor,
    *,
    threshold: float = 3.0,
    softness: float = 1.0,
    sigma: float = 2.0,
    same_life: torch.Tensor | None = None,
) -> torch.Tensor:
    """Visibility in [0, 1] of every stroke in every frame (module docstring).

    Args:
        points: (T, N, 4, 2) control points, pixels.
        distance: (T, 1, H, W) distance field of the contours.
        threshold: mean distance (pixels) at which a stroke is half visible.
        softness: half-width of the fade in pixels of distance (> 0).
        sigma: temporal smoothing in frames (0: none).
        same_life: (T, N) bool, strokes with lifetimes (module docstring), or None (one life
            per stroke).
    Returns:
        (T, N) in [0, 1], points' dtype (no gradient). Multiply the widths by it.
    """
    threshold = require_number("threshold", threshold, minimum=0)
    softness = require_number("softness", softness, minimum=0, exclusive_min=True)
    sigma = require_number("sigma", sigma, minimum=0)
    d = contour_distance(points, distance)
    if same_life is not None:
        require_shape("same_life", same_life, tuple(d.shape), f"({d.shape[0]}, {d.shape[1]})")
        if same_life.dtype != torch.bool:
            raise ValueError(f"same_life must be a bool tensor, got {describe(same_life)}")
    a = ((threshold + softness - d) / (2.0 * softness)).clamp(0.0, 1.0)
    raw = a
    if sigma > 0 and a.shape[0] > 1:
        k = gaussian_kernel1d(sigma, dtype=a.dtype, device=a.device)
        r = (k.numel() - 1) // 2
        x = _pad_edge(a.t()[:, None], r)  # (N, 1, T + 2r): each stroke along time
        a = torch.minimum(a, torch.nn.functional.conv1d(x, k.view(1, 1, -1))[:, 0].t())
        if same_life is not None:
            a = _smooth_lives(raw, a, same_life.to(a.device), k, r)
    if same_life is not None:
        a = a.masked_fill(life_breaks(same_life).to(a.device), 0.0)
    return a.clamp(0.0, 1.0)


def life_breaks(same_life: torch.Tensor) -> torch.Tensor:
    """The frames where strokes with lifetimes are hidden: both frames of every break (t - 1,
    where a mark ends, and t, where the next begins, for ``same_life[t, n]`` False, t >= 1).

    Args:
        same_life: (T, N) bool, True where stroke n of frame t is the mark of frame t - 1 (row 0
            is not read).
    Returns:
        (T, N) bool, True where the stroke must not be drawn.

    Example:
        >>> import torch
        >>> from vecsketch.visibility import life_breaks
        >>> same = torch.ones(5, 1, dtype=torch.bool); same[3, 0] = False
        >>> life_breaks(same)[:, 0].tolist()
        [False, False, True, True, False]
    """
    require_tensor("same_life", same_life)
    if same_life.dim() != 2 or same_life.dtype != torch.bool:
        raise ValueError(f"same_life must be a (T, N) bool tensor, got {describe(same_life)}")
    start = ~same_life
    start[:1] = False
    hidden = start.clone()
    hidden[:-1] |= start[1:]
    return hidden


def _smooth_lives(raw, smoothed, same_life, k, r):
    """The temporal smoothing of the strokes that break, redone within each of their lives,
    with zeros beyond a break (the mark fades towards it) and the clip's ends replicated."""
    out = smoothed.clone()
    t_count = raw.shape[0]
    start = ~same_life
    start[:1] = False
    for n in start.any(0).nonzero().flatten().tolist():
        cuts = [0, *start[:, n].nonzero().flatten().tolist(), t_count]
        for s, e in zip(cuts[:-1], cuts[1:], strict=False):
            seg = raw[s:e, n].view(1, 1, -1)
            left = seg[..., :1].expand(1, 1, r) if s == 0 else seg.new_zeros(1, 1, r)
            right = seg[..., -1:].expand(1, 1, r) if e == t_count else seg.new_zeros(1, 1, r)
            sm = torch.nn.functional.conv1d(torch.cat([left, seg, right], -1), k.view(1, 1, -1))
            out[s:e, n] = torch.minimum(raw[s:e, n], sm[0, 0])
    return out


def _pad_edge(x: torch.Tensor, r: int) -> torch.Tensor:
    """Replicate the first and last values r times (any r, also longer than the sequence)."""
    left = x[..., :1].expand(*x.shape[:-1], r)
    right = x[..., -1:].expand(*x.shape[:-1], r)
    return torch.cat([left, x, right], -1)

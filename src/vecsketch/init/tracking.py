"""Propagate strokes from their source frames to every frame along the video's motion.

The paper copies each sampled stroke to every frame at the same (x, y) and lets the warm-up pull
the copies through the atlas. When the object travels far (a dog walking across the frame, a
horse jumping) a copy starts tens of pixels from its twin, often on the background, where the
foreground mapping is meaningless, and the warm-up's L1 steps of about a pixel cannot bring it
back within 300 steps. Tracking the control points along the optical flow first puts every copy
at (or near) its twin, so the warm-up only corrects the drift of the chained flow:

    p^{t+1} = p^t + F_t(p^t)   for t >= f_n,       p^{t-1} = p^t + B_{t-1}(p^t)   for t <= f_n,

starting at the source stroke ``p^{f_n}`` in its source frame, with F and B the forward and
backward motion (:class:`~vecsketch.motion.Motion`, e.g. from
``motion_from_flow(compute_flow(clip), clip.masks)``), read bilinearly.
"""

from __future__ import annotations

import torch

from vecsketch._checks import describe, require_float, require_shape, require_tensor
from vecsketch.flow import FlowField, sample_bilinear
from vecsketch.motion import Motion, motion_from_flow

__all__ = ["track_strokes"]


def track_strokes(
    source_points: torch.Tensor,
    source_frames: torch.Tensor,
    motion: object,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Chain the motion from each stroke's source frame forwards and backwards.

    Args:
        source_points: (N, 4, 2) float, strokes in their source frames, pixels.
        source_frames: (N,) int64 source frame of each stroke.
        motion: a :class:`~vecsketch.motion.Motion` of the T-frame clip (or a
            :class:`~vecsketch.flow.FlowField`).
    Returns:
        ``(points, known)``: (T, N, 4, 2) tracked control points (the source copies exactly as
        given) and (T, N, 4) bool, True where every step of the chain from the source frame read
        valid (forward-backward consistent) motion. Where the chain broke (occlusion, the point
        left the frame) the point keeps following the motion field; the warm-up then corrects
        it through the atlas.
    """
    if isinstance(motion, FlowField):
        motion = motion_from_flow(motion)
    if not isinstance(motion, Motion):
        raise TypeError(f"motion must be a Motion or a FlowField, got {describe(motion)}")
    src = require_float("source_points", require_tensor("source_points", source_points))
    require_shape("source_points", src, (None, 4, 2), "(N, 4, 2)")
    fr = require_tensor("source_frames", source_frames)
    n = src.shape[0]
    t_count = motion.num_frames
    if fr.shape != (n,) or fr.dtype.is_floating_point or fr.dtype == torch.bool:
        raise ValueError(f"source_frames must be a ({n},) integer tensor, got {describe(fr)}")
    if n and (int(fr.min()) < 0 or int(fr.max()) >= t_count):
        raise ValueError(
            f"source_frames must lie in [0, {t_count - 1}] (the motion's frames), got values in "
            f"[{int(fr.min())}, {int(fr.max())}]"
        )
    dev, dt = src.device, src.dtype
    fr = fr.to(dev)
    fwd = motion.forward.to(device=dev, dtype=dt)
    bwd = motion.backward.to(device=dev, dtype=dt)
    fwd_ok = motion.forward_valid.to(device=dev, dtype=dt)
    bwd_ok = motion.backward_valid.to(device=dev, dtype=dt)
    h, w = motion.height, motion.width
    points = torch.zeros(t_count, n, 4, 2, dtype=dt, device=dev)
    known = torch.zeros(t_count, n, 4, dtype=torch.bool, device=dev)
    idx = torch.arange(n, device=dev)
    points[fr, idx] = src
    known[fr, idx] = True

    def step(field, ok, t_from, t_to, which):
        xy = points[t_from, which].reshape(1, -1, 2)
        moved = xy + sample_bilinear(field, xy)
        good = sample_bilinear(ok, xy)[..., 0] > 0.5
        inside = (xy[..., 0] >= 0) & (xy[..., 0] <= w) & (xy[..., 1] >= 0) & (xy[..., 1] <= h)
        points[t_to, which] = moved.reshape(-1, 4, 2)
        known[t_to, which] = known[t_from, which] & (good & inside).reshape(-1, 4)

    for t in range(t_count - 1):  # forwards from each source frame
        which = idx[fr <= t]
        if which.numel():
            step(fwd[t : t + 1], fwd_ok[t : t + 1], t, t + 1, which)
    for t in range(t_count - 1, 0, -1):  # backwards
        which = idx[fr >= t]
        if which.numel():
            step(bwd[t - 1 : t], bwd_ok[t - 1 : t], t, t - 1, which)
    return points, known

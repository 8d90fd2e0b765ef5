"""Temporal consistency measured in the frames: control points follow the video's motion.

The atlas consistency term (:class:`~vecsketch.losses.ConsistencyLoss`) ties every frame to one
shared atlas, which is right over long ranges but smooth: on legs, cloth and heads that turn, the
atlas mapping is only as good as its grid, and a stroke that straddles two parts moving
differently is torn between them. Optical flow between neighbouring frames is local and sharp
where the atlas is smooth, and the forward-backward check says where it cannot be trusted
(occlusions, disocclusions, motion blur). :class:`MotionConsistencyLoss` is the chain of flow
steps as a loss, beside the atlas term::

    L = sum_t sum_{n,k}  v_t(p) rho(p^{t+1} - sg[p^t + F_t(p^t)])                  (forward)
                       + u_t(p) rho(p^t - sg[p^{t+1} + B_t(p^{t+1})])              (backward)

    rho(d) = sum_xy (sqrt(d^2 + eps^2) - eps)      (Charbonnier: L1 far away, quadratic near 0)

with ``F_t`` the motion from frame t to t+1 read at the control point ``p^t = p^t_{n,k}``,
``B_t`` the motion back from t+1 to t read at ``p^{t+1}``, ``v_t`` / ``u_t`` in [0, 1] the
validity of those readings (bilinear in the forward-backward consistency mask: 0 where the flow
failed its check, e.g. where the point is occluded in the other frame) and ``sg`` a stop-gradient:
each term pulls the point of one frame onto where the motion carries its neighbour, and no
gradient flows through the (noisy) spatial derivative of the flow field itself.

Why Charbonnier and not a plain L1 (``epsilon=0``): an L1 term's gradient keeps its full size
however close a point is to consistent, so Adam, which scales every step to about the learning
rate, keeps kicking consistent points by ~lr pixels in alternating directions: at the paper's
lr = 1 px that chatter alone leaves ~0.9 px of jitter on perfectly tracked strokes. Within
``epsilon`` of consistency the Charbonnier gradient shrinks in proportion, so consistent points
stay put; far away it is the robust L1 (an occlusion's outliers pull no harder than 1 per
pixel).

The motion is a :class:`~vecsketch.motion.Motion`: from optical flow
(``motion_from_flow(compute_flow(clip), clip.masks)``: outside the object's mask the flow is
copied from the nearest mask pixel, because the ink of an outline moves with the object, not with
the background beside it), or any point map.
"""

from __future__ import annotations

import torch

from vecsketch._checks import describe
from vecsketch.flow import FlowField, sample_bilinear
from vecsketch.losses.base import LossContext, SketchLoss, _check_points, _check_reduction
from vecsketch.losses.consistency import check_same_life, pair_mask
from vecsketch.motion import Motion, motion_from_flow

__all__ = ["MotionConsistencyLoss"]


class MotionConsistencyLoss(SketchLoss):
    """Charbonnier distance (L1 with a smooth core of ``epsilon`` px) of each control point to
    where the motion carries it from the neighbour frame.

    Call with ``points`` (T, N, 4, 2) float, pixels. Returns a scalar; zero exactly when every
    control point of frame t + 1 is where the motion carries its twin of frame t (and back), at
    every pair where the motion is valid.

    Args:
        motion: a :class:`~vecsketch.motion.Motion` of the clip (T frames, H x W), or a
            :class:`~vecsketch.flow.FlowField` (then ``masks`` extends it from the object, as
            :func:`~vecsketch.motion.motion_from_flow`).
        masks: (T, 1, H, W) bool, only with a FlowField.
        reduction: ``"sum"`` (as the atlas terms: the weight then scales with T and N) or
            ``"mean"`` (per valid-weighted point pair and direction).
        both_directions: add the backward term (default); False keeps the forward one only.
        epsilon: the Charbonnier scale in pixels (0: plain L1).
        same_life: (T, N) bool or None: a stroke's pair (t - 1, t) counts only where
            ``same_life[t, n]`` (strokes with lifetimes: the term is cut at a break; see
            :mod:`vecsketch.losses.consistency`). Held by reference (updated in place by a run
            that breaks strokes). None: every pair, today's loss exactly.

    The fields are moved to the points' device and dtype on first use and kept there.
    """

    requires = ("points",)

    def __init__(
        self,
        motion: object,
        *,
        masks: torch.Tensor | None = None,
        reduction: str = "sum",
        both_directions: bool = True,
        epsilon: float = 0.5,
        same_life: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        self.same_life = check_same_life(same_life)
        if isinstance(epsilon, bool) or not isinstance(epsilon, (int, float)) or not epsilon >= 0:
            raise ValueError(f"epsilon must be a number of pixels >= 0, got {epsilon!r}")
        self.epsilon = float(epsilon)

        if isinstance(motion, FlowField):
            motion = motion_from_flow(motion, masks)
        elif masks is not None:
            raise ValueError("masks is only used with a FlowField motion")
        if not isinstance(motion, Motion):
            raise TypeError(
                f"motion must be a vecsketch.motion.Motion or a vecsketch.flow.FlowField, got "
                f"{describe(motion)}"
            )
        self.motion = motion
        self.reduction = _check_reduction(reduction)
        self.both_directions = bool(both_directions)
        self._fields: dict[tuple, tuple[torch.Tensor, ...]] = {}

    def _on(self, ref: torch.Tensor) -> tuple[torch.Tensor, ...]:
        key = (ref.device, ref.dtype)
        if key not in self._fields:
            m = self.motion
            self._fields = {
                key: tuple(
                    x.to(device=ref.device, dtype=ref.dtype)
                    for x in (m.forward, m.forward_valid, m.backward, m.backward_valid)
                )
            }
        return self._fields[key]

    def compute(self, ctx: LossContext) -> torch.Tensor:
        points = _check_points(ctx.points)
        t_count = points.shape[0]
        if t_count != self.motion.num_frames:
            raise ValueError(
                f"points has {t_count} frames but the motion describes {self.motion.num_frames}"
            )
        if t_count < 2:
            return (points * 0.0).sum()
        fwd, fwd_ok, bwd, bwd_ok = self._on(points)
        xy = points.reshape(t_count, -1, 2)  # (T, N*4, 2)
        src, dst = xy[:-1], xy[1:]
        with torch.no_grad():
            target = src + sample_bilinear(fwd, src)
            weight = _validity(fwd_ok, src)
            keep = None
            if self.same_life is not None:  # (T - 1, N) -> one per control point
                keep = pair_mask(self.same_life, points).repeat_interleave(4, dim=1)
                weight = weight * keep
        d = (self._rho(dst - target) * weight).sum()
        count = weight.sum()
        if self.both_directions:
            with torch.no_grad():
                target_b = dst + sample_bilinear(bwd, dst)
                weight_b = _validity(bwd_ok, dst)
                if keep is not None:
                    weight_b = weight_b * keep
            d = d + (self._rho(src - target_b) * weight_b).sum()
            count = count + weight_b.sum()
        if self.reduction == "mean":
            return d / count.clamp(min=1.0)
        return d


    def _rho(self, diff: torch.Tensor) -> torch.Tensor:
        """(..., 2) differences -> (...) Charbonnier (or L1) summed over x and y."""
        if self.epsilon == 0:
            return diff.abs().sum(-1)
        e = self.epsilon
        return ((diff.square() + e * e).sqrt() - e).sum(-1)


def _validity(valid: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Bilinear reading of a (P, 1, H, W) 0/1 validity field at (P, M, 2) points, 0 outside the
    frame: (P, M) in [0, 1]."""
    _, _, h, w = valid.shape
    v = sample_bilinear(valid, xy)[..., 0]
    inside = (xy[..., 0] >= 0) & (xy[..., 0] <= w) & (xy[..., 1] >= 0) & (xy[..., 1] <= h)
    return v * inside.to(v.dtype)

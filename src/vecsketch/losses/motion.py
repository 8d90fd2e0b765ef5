"""Temporal consistency measured in the frames: control points follow the video's motion.

The atlas consistency term (:class:`~vecsketch.losses.ConsistencyLoss`) ties every frame to one
shared atlas, which is right over long ranges but smooth: on legs, cloth and heads that turn, the
atlas mapping is only as good as its grid, and a stroke that straddles two parts moving
differently is torn between them. Optical flow between neighbouring frames is local and sharp
where the atlas is smooth, and the forward-backward check says where it cannot be trusted
(occlusions, disocclusions, motion blur). :class:`MotionConsistencyLoss` is the chain of flow
steps as a loss, beside the atlas term::

    L = sum_t sum_{n,k}  v_t(p) |p^{t+1} - sg[p^t + F_t(p^t)]|_1                  (forward)
                       + u_t(p) |p^t - sg[p^{t+1} + B_t(p^{t+1})]|_1              (backward)

with ``F_t`` the motion from frame t to t+1 read at the control point ``p^t = p^t_{n,k}``,
``B_t`` the motion back from t+1 to t read at ``p^{t+1}``, ``v_t`` / ``u_t`` in [0, 1] the
validity of those readings (bilinear in the forward-backward consistency mask: 0 where the flow
failed its check, e.g. where the point is occluded in the other frame) and ``sg`` a stop-gradient:
each term pulls the point of one frame onto where the motion carries its neighbour, and no
gradient flows through the (noisy) spatial derivative of the flow field itself.

The motion is a :class:`~vecsketch.metrics.Motion`: from optical flow
(``motion_from_flow(compute_flow(clip), clip.masks)``: outside the object's mask the flow is
copied from the nearest mask pixel, because the ink of an outline moves with the object, not with
the background beside it), or any point map.
"""

from __future__ import annotations

import torch

from vecsketch._checks import describe
from vecsketch.flow import FlowField, sample_bilinear
from vecsketch.losses.atlas import _check_points, _check_reduction
from vecsketch.losses.base import LossContext, SketchLoss

__all__ = ["MotionConsistencyLoss"]


class MotionConsistencyLoss(SketchLoss):
    """L1 distance of each control point to where the motion carries it from the neighbour frame.

    Call with ``points`` (T, N, 4, 2) float, pixels. Returns a scalar; zero exactly when every
    control point of frame t + 1 is where the motion carries its twin of frame t (and back), at
    every pair where the motion is valid.

    Args:
        motion: a :class:`~vecsketch.metrics.Motion` of the clip (T frames, H x W), or a
            :class:`~vecsketch.flow.FlowField` (then ``masks`` extends it from the object, as
            :func:`~vecsketch.metrics.motion_from_flow`).
        masks: (T, 1, H, W) bool, only with a FlowField.
        reduction: ``"sum"`` (as the atlas terms: the weight then scales with T and N) or
            ``"mean"`` (per valid-weighted point pair and direction).
        both_directions: add the backward term (default); False keeps the forward one only.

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
    ) -> None:
        super().__init__()
        from vecsketch.metrics.motion import Motion, motion_from_flow

        if isinstance(motion, FlowField):
            motion = motion_from_flow(motion, masks)
        elif masks is not None:
            raise ValueError("masks is only used with a FlowField motion")
        if not isinstance(motion, Motion):
            raise TypeError(
                f"motion must be a vecsketch.metrics.Motion or a vecsketch.flow.FlowField, got "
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
        d = ((dst - target).abs().sum(-1) * weight).sum()
        count = weight.sum()
        if self.both_directions:
            with torch.no_grad():
                target_b = dst + sample_bilinear(bwd, dst)
                weight_b = _validity(bwd_ok, dst)
            d = d + ((src - target_b).abs().sum(-1) * weight_b).sum()
            count = count + weight_b.sum()
        if self.reduction == "mean":
            return d / count.clamp(min=1.0)
        return d


def _validity(valid: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Bilinear reading of a (P, 1, H, W) 0/1 validity field at (P, M, 2) points, 0 outside the
    frame: (P, M) in [0, 1]."""
    _, _, h, w = valid.shape
    v = sample_bilinear(valid, xy)[..., 0]
    inside = (xy[..., 0] >= 0) & (xy[..., 0] <= w) & (xy[..., 1] >= 0) & (xy[..., 1] <= h)
    return v * inside.to(v.dtype)

"""Tie some frames' strokes to given positions: the overlap of consecutive chunks of a long clip.

A clip longer than one atlas holds is sketched in overlapping chunks of frames. The strokes of
chunk k+1's first frames must be the strokes chunk k ended with, or the sketch jumps at the seam;
:class:`AnchorLoss` holds them there (with the same robust Charbonnier penalty as the motion
term) while the rest of the chunk moves freely::

    L = sum_{f in F} sum_{n,k} rho(p^f_{n,k} - a^f_{n,k}),   rho(d) = sum_xy sqrt(d^2 + eps^2) - eps

with F the anchored frames (indices into this chunk) and a their given control points.
"""

from __future__ import annotations

import torch

from vecsketch._checks import describe, require_float, require_shape, require_tensor
from vecsketch.losses.base import LossContext, SketchLoss, _check_points

__all__ = ["AnchorLoss"]


class AnchorLoss(SketchLoss):
    """Charbonnier distance of the anchored frames' control points to the given ones.

    Call with ``points`` (T, N, 4, 2). Zero exactly when every anchored frame holds its anchor.

    Args:
        frames: (K,) int64 indices of the anchored frames (into ``points``' T).
        anchor: (K, N, 4, 2) their control points, pixels.
        epsilon: the Charbonnier scale in pixels (0: L1).
    """

    requires = ("points",)

    def __init__(self, frames: torch.Tensor, anchor: torch.Tensor, *, epsilon: float = 0.5) -> None:
        super().__init__()
        fr = require_tensor("frames", frames)
        if fr.dim() != 1 or fr.dtype.is_floating_point or fr.dtype == torch.bool or fr.numel() == 0:
            raise ValueError(f"frames must be a non-empty (K,) integer tensor, got {describe(fr)}")
        a = require_float("anchor", require_tensor("anchor", anchor))
        require_shape("anchor", a, (fr.numel(), None, 4, 2), f"({fr.numel()}, N, 4, 2)")
        if not bool(torch.isfinite(a).all()):
            raise ValueError("anchor must be finite")
        if isinstance(epsilon, bool) or not isinstance(epsilon, (int, float)) or not epsilon >= 0:
            raise ValueError(f"epsilon must be a number of pixels >= 0, got {epsilon!r}")
        self.register_buffer("frames", fr.to(torch.long).clone(), persistent=False)
        self.register_buffer("anchor", a.detach().clone(), persistent=False)
        self.epsilon = float(epsilon)

    def compute(self, ctx: LossContext) -> torch.Tensor:
        points = _check_points(ctx.points)
        if int(self.frames.max()) >= points.shape[0] or int(self.frames.min()) < 0:
            raise ValueError(
                f"the anchored frames {self.frames.tolist()} do not all index the {points.shape[0]} "
                "frames of points"
            )
        if points.shape[1:] != self.anchor.shape[1:]:
            raise ValueError(
                f"points must have N = {self.anchor.shape[1]} strokes like the anchor, got "
                f"{tuple(points.shape)}"
            )
        d = points[self.frames.to(points.device)] - self.anchor.to(points)
        if self.epsilon == 0:
            return d.abs().sum()
        e = self.epsilon
        return ((d.square() + e * e).sqrt() - e).sum()

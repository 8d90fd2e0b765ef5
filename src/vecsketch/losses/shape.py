"""A prior on the shape of each stroke: smooth curves, not scribbles or dots.

Nothing in an image-matching loss prefers one long stroke along a contour to a few short ones
scribbled over it, and a cubic whose control polygon folds back draws a loop. For each stroke
with control points P_0..P_3 (d_k = P_{k+1} - P_k, polygon length l = sum_k |d_k|)::

    bend  = (|d_1 - d_0|^2 + |d_2 - d_1|^2) / (l^2 + 1)      (0 for evenly spaced straight points;
                                                                 scale-free: a loop costs ~1)
    short = relu(min_length - l)                                (pixels a stroke is too short by)
    long  = relu(l - max_length)                                (pixels a stroke is too long by)
    L     = sum_{t, n}  bend_weight * bend + short + long

``bend`` is the squared discrete second derivative of the control polygon divided by its squared
length, so it measures turning, not size: an arc of a quarter circle costs about 0.3, a folded
polygon (a loop or a hook) 1-4. The ``+ 1`` (pixel^2) keeps collapsed strokes finite.
``long`` stops a stroke whose ends are carried apart (its control points tracked onto two parts of
the body that move differently, a leg and the other leg) from stretching across the gap.
"""

from __future__ import annotations

import math

import torch

from vecsketch.losses.base import LossContext, SketchLoss, _check_points, _check_reduction

__all__ = ["StrokeShapeLoss"]


def _number(name: str, v: object) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
        raise ValueError(f"{name} must be a number >= 0, got {v!r}")
    return float(v)


class StrokeShapeLoss(SketchLoss):
    """Bending and minimum-length prior on every stroke (module docstring).

    Call with ``points`` (T, N, 4, 2) float, pixels. Zero for strokes whose control points are
    evenly spaced on a line at least ``min_length`` pixels long.

    Args:
        bend_weight: weight of the bending term (>= 0).
        min_length: control-polygon length in pixels below which a stroke is penalised (>= 0).
        max_length: control-polygon length in pixels above which a stroke is penalised (None:
            no limit; else >= min_length).
        reduction: ``"sum"`` over frames and strokes, or ``"mean"``.
    """

    requires = ("points",)

    def __init__(
        self,
        *,
        bend_weight: float = 1.0,
        min_length: float = 0.0,
        max_length: float | None = None,
        reduction: str = "sum",
    ) -> None:
        super().__init__()
        self.bend_weight = _number("bend_weight", bend_weight)
        self.min_length = _number("min_length", min_length)
        self.max_length = None if max_length is None else _number("max_length", max_length)
        if self.max_length is not None and self.max_length < self.min_length:
            raise ValueError(
                f"max_length ({max_length!r}) must be >= min_length ({min_length!r})"
            )
        self.reduction = _check_reduction(reduction)

    def compute(self, ctx: LossContext) -> torch.Tensor:
        points = _check_points(ctx.points)
        d = points[..., 1:, :] - points[..., :-1, :]  # (T, N, 3, 2)
        # sqrt(x + tiny): differentiable at coincident points
        length = (d.square().sum(-1) + 1e-12).sqrt().sum(-1)  # (T, N)
        dd = d[..., 1:, :] - d[..., :-1, :]
        bend = dd.square().sum((-1, -2)) / (length.square() + 1.0)
        value = self.bend_weight * bend + torch.relu(self.min_length - length)
        if self.max_length is not None:
            value = value + torch.relu(length - self.max_length)
        return value.sum() if self.reduction == "sum" else value.mean()

"""Keep the ink on the object: a penalty on stroke samples outside the object's region.

The paper sketches the object alone (its frames are whitened outside the mask), yet nothing in
L_semantic + L_consistency stops a stroke from being dragged off the object when the
correspondence is wrong for a few frames: on real motion (a leg swinging, a head turning, the
object shrinking as it walks away) such strokes are left behind as marks on empty paper.
:class:`ObjectRegionLoss` says where the object is::

    L = sum_t sum_n sum_s  relu(D_t(c_n^t(s_j)) - margin)

with ``c_n^t(s_j)`` J samples along stroke n in frame t (ends included) and ``D_t`` the Euclidean
distance (pixels) from a pixel to the object's region in frame t (0 inside), read bilinearly.
Ink may reach ``margin`` pixels past the silhouette (an outline stroke sits on it) for free; past
that the pull grows linearly, so a stray stroke is drawn back to the nearest part of the object
with a constant force, whatever how far it strayed.

The region is a (T, 1, H, W) mask: the clip's masks, or the atlas's foreground alpha > 0.5 when
there are none (:func:`region_from_alpha`).
"""

from __future__ import annotations

import math

import torch

from vecsketch._checks import require_positive_int
from vecsketch.bezier import evaluate

# Re-exported: the region and its distance have their own home (init/ and visibility use them).
from vecsketch.contours import distance_to_region, object_region, region_from_alpha
from vecsketch.flow import sample_bilinear
from vecsketch.losses.base import LossContext, SketchLoss, _check_points, _check_reduction

__all__ = ["ObjectRegionLoss", "distance_to_region", "region_from_alpha", "object_region"]


class ObjectRegionLoss(SketchLoss):
    """Penalty on stroke samples farther than ``margin`` pixels from the object's region.

    Call with ``points`` (T, N, 4, 2) float, pixels (T must match the masks). Zero exactly when
    every sample of every stroke lies within ``margin`` of the region in its frame.

    Args:
        masks: (T, 1, H, W) or (T, H, W) bool region of the object per frame.
        margin: free distance past the region, pixels (>= 0).
        samples: samples per stroke, ends included (>= 2).
        reduction: ``"sum"`` or ``"mean"`` (over T x N x samples).
    """

    requires = ("points",)

    def __init__(
        self,
        masks: torch.Tensor,
        *,
        margin: float = 2.0,
        samples: int = 8,
        reduction: str = "sum",
    ) -> None:
        super().__init__()
        if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not (
            math.isfinite(margin) and margin >= 0
        ):
            raise ValueError(f"margin must be a number >= 0, got {margin!r}")
        self.margin = float(margin)
        self.samples = require_positive_int("samples", samples, minimum=2)
        self.reduction = _check_reduction(reduction)
        self.register_buffer("distance", distance_to_region(masks), persistent=False)
        self.register_buffer(
            "s", torch.linspace(0.0, 1.0, self.samples, dtype=torch.float64), persistent=False
        )

    def compute(self, ctx: LossContext) -> torch.Tensor:
        points = _check_points(ctx.points)
        t_count, _, h, w = self.distance.shape
        if points.shape[0] != t_count:
            raise ValueError(f"points has {points.shape[0]} frames but the masks have {t_count}")
        if points.device != self.distance.device:
            raise ValueError(
                f"points are on {points.device} but the masks on {self.distance.device}"
            )
        curve = evaluate(points, self.s.to(points.dtype))  # (T, N, J, 2)
        xy = curve.reshape(t_count, -1, 2)
        d = sample_bilinear(self.distance.to(points.dtype), xy)[..., 0]  # (T, N*J)
        # Outside the frame the border value is read; add how far past the frame edge it is.
        lo = xy.new_zeros(())
        past = (
            torch.maximum(-xy[..., 0], lo) + torch.maximum(xy[..., 0] - w, lo)
            + torch.maximum(-xy[..., 1], lo) + torch.maximum(xy[..., 1] - h, lo)
        )  # fmt: skip
        excess = torch.relu(d + past - self.margin)
        return excess.sum() if self.reduction == "sum" else excess.mean()

"""Sketch losses: one call convention (:class:`SketchLoss`), mixed with :class:`CombinedLoss`.

- :class:`SemanticLoss` - CLIP feature distance between rendered sketches and target frames
  (:meth:`SemanticLoss.reference` is the reference setting); :func:`semantic_loss` builds it from
  CLIP weights, or falls back to :class:`EdgeStructureLoss` (no weights needed) with a warning.
- :class:`EdgeStructureLoss` - multi-scale structure of sketch ink vs target edges.
- :class:`ConsistencyLoss`, :class:`WarmupLoss` - atlas-space L1 between neighbouring frames /
  to the sampled source strokes.
- :class:`MotionConsistencyLoss` - control points follow the optical flow between neighbours.
- :class:`ObjectRegionLoss` - ink stays on the object (masks, or the atlas alpha).
- :class:`StrokeShapeLoss` - smooth strokes of a minimum length (no scribbles, no dots).
- :mod:`vecsketch.losses.augment` - the differentiable perspective + crop augmentation.

Every loss is called as ``loss(points=..., rendered=..., targets=..., frames=..., ...)`` or
``loss(LossContext(...))`` and returns a scalar tensor (see :mod:`vecsketch.losses.base`).
"""

from vecsketch.losses.anchor import AnchorLoss
from vecsketch.losses.augment import (
    AugmentParams,
    apply_augment,
    draw_augment_params,
    homography_from_points,
)
from vecsketch.losses.base import CombinedLoss, LossContext, SketchLoss
from vecsketch.losses.chunked import StepResult, backward_step, frame_chunks
from vecsketch.losses.consistency import ConsistencyLoss, WarmupLoss, map_points
from vecsketch.losses.motion import MotionConsistencyLoss
from vecsketch.losses.region import (
    ObjectRegionLoss,
    distance_to_region,
    object_region,
    region_from_alpha,
)
from vecsketch.losses.semantic import SemanticLoss, clip_normalize, semantic_loss
from vecsketch.losses.shape import StrokeShapeLoss
from vecsketch.losses.structure import EdgeStructureLoss, edge_map, ink_map
from vecsketch.losses.terms import check_requires, loss_terms, route_terms, semantic_weight

__all__ = [
    "LossContext",
    "SketchLoss",
    "CombinedLoss",
    "backward_step",
    "frame_chunks",
    "StepResult",
    "SemanticLoss",
    "semantic_loss",
    "clip_normalize",
    "EdgeStructureLoss",
    "edge_map",
    "ink_map",
    "ConsistencyLoss",
    "WarmupLoss",
    "map_points",
    "MotionConsistencyLoss",
    "ObjectRegionLoss",
    "distance_to_region",
    "region_from_alpha",
    "object_region",
    "loss_terms",
    "route_terms",
    "check_requires",
    "semantic_weight",
    "StrokeShapeLoss",
    "AnchorLoss",
    "AugmentParams",
    "draw_augment_params",
    "apply_augment",
    "homography_from_points",
]

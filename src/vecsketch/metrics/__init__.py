"""Proxies for the quality of a sketch video (the paper only ran a user study).

- temporal coherence: :func:`flicker` (ink change after motion compensation) and
  :func:`stroke_jitter` (control points vs the motion of the object under them), against a
  :class:`Motion` (re-exported from :mod:`vecsketch.motion`) from ground-truth affines (:func:`motion_from_affine`), optical flow
  (:func:`motion_from_flow`) or any point map (:func:`motion_from_callable`);
- placement: :func:`on_object` (the share of the ink on the object, per frame);
- fidelity: :func:`chamfer_fidelity` (distance between ink and Canny edges of the object, and
  the edge recall: object edges within 3 px of ink) and
  :func:`clip_similarity` (CLIP embeddings, when weights are available);
- issue 16's measures against a chosen optical flow: :func:`flicker_ratio` (``flow="dis"`` or
  ``"farneback"``) and the physical limit :func:`flow_floor`; jitter over the strokes drawn in
  both frames of a pair (:func:`visible_strokes`, the default of :func:`stroke_jitter` with
  ``widths``); worst-frame edge recall (``FidelityResult.worst_edge_recall``);
- the "Canny edges per frame" baseline :func:`canny_sketch` and the HED one :func:`hed_sketch`,
  and :func:`edge_sketch` for any detector's per-frame edge maps;
- :func:`evaluate` (every metric that applies, as floats) and :func:`format_table`.

Definitions, what each rewards and misses: ``docs/metrics.md``.
"""

from vecsketch.metrics.baselines import canny_sketch, edge_sketch, hed_sketch
from vecsketch.metrics.fidelity import (
    DEFAULT_CANNY,
    DEFAULT_ON_OBJECT_DILATE,
    FidelityResult,
    OnObjectResult,
    canny_edges,
    chamfer_fidelity,
    chamfer_from_masks,
    clip_similarity,
    edge_recall_from_masks,
    on_object,
)
from vecsketch.metrics.region import DEFAULT_DILATE, dilate_masks, ink
from vecsketch.metrics.report import METRICS, evaluate, format_table
from vecsketch.metrics.temporal import (
    DEFAULT_FLICKER_BLUR,
    DEFAULT_VISIBLE_RATIO,
    RATIO_BLUR,
    RATIO_DILATE,
    FlickerRatioResult,
    FlickerResult,
    FlowFloorResult,
    JitterResult,
    flicker,
    flicker_ratio,
    flow_floor,
    stroke_jitter,
    visible_strokes,
)

# The motion has its own home (every stage uses it); the metrics keep exporting it.
from vecsketch.motion import (
    Motion,
    affine_point_map,
    as_motion,
    default_motion,
    motion_from_affine,
    motion_from_callable,
    motion_from_flow,
    warp,
)

__all__ = [
    "DEFAULT_CANNY",
    "DEFAULT_DILATE",
    "DEFAULT_FLICKER_BLUR",
    "DEFAULT_VISIBLE_RATIO",
    "RATIO_BLUR",
    "RATIO_DILATE",
    "FlickerRatioResult",
    "FlowFloorResult",
    "edge_sketch",
    "flicker_ratio",
    "flow_floor",
    "visible_strokes",
    "METRICS",
    "DEFAULT_ON_OBJECT_DILATE",
    "FidelityResult",
    "OnObjectResult",
    "edge_recall_from_masks",
    "on_object",
    "FlickerResult",
    "JitterResult",
    "Motion",
    "affine_point_map",
    "as_motion",
    "canny_edges",
    "canny_sketch",
    "chamfer_fidelity",
    "chamfer_from_masks",
    "clip_similarity",
    "default_motion",
    "dilate_masks",
    "evaluate",
    "flicker",
    "format_table",
    "hed_sketch",
    "ink",
    "motion_from_affine",
    "motion_from_callable",
    "motion_from_flow",
    "stroke_jitter",
    "warp",
]

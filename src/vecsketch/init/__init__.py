"""Stroke initialisation: XDoG edges, saliency, point sampling, cross-frame strokes, warm-up and
the per-frame width scale.

Typical use (``frames`` (T, 3, H, W) in [0, 1], ``atlas`` a trained, frozen LayeredAtlas)::

    src, src_frames, points = cross_frame_init(frames, 64, masks=masks, generator=g)
    points = warmup(points, atlas.map_foreground, src, src_frames, steps=300)
    widths = stroke_widths(points, 1.5)          # (T, N)
"""

from vecsketch.init.initial import InitialStrokes, initial_strokes, new_stroke_length
from vecsketch.init.reanchor import (
    Contours,
    ReanchorPolicy,
    RenewResult,
    reanchor_strokes,
    renew_strokes,
    stroke_usefulness,
    uncovered_contours,
)
from vecsketch.init.saliency import clip_saliency, fallback_saliency
from vecsketch.init.sampling import sample_points, sampling_probabilities
from vecsketch.init.strokes import (
    INIT_KINDS,
    contour_tangents,
    cross_frame_init,
    framewise_init,
    random_walk_strokes,
    stroke_probability,
    tangent_strokes,
)
from vecsketch.init.tracking import track_strokes
from vecsketch.init.warmup import warmup
from vecsketch.init.widths import stroke_widths, width_scale
from vecsketch.init.xdog import otsu_threshold, xdog

__all__ = [
    "xdog",
    "otsu_threshold",
    "clip_saliency",
    "fallback_saliency",
    "sample_points",
    "sampling_probabilities",
    "random_walk_strokes",
    "tangent_strokes",
    "contour_tangents",
    "INIT_KINDS",
    "stroke_probability",
    "cross_frame_init",
    "framewise_init",
    "track_strokes",
    "reanchor_strokes",
    "renew_strokes",
    "RenewResult",
    "ReanchorPolicy",
    "Contours",
    "initial_strokes",
    "InitialStrokes",
    "new_stroke_length",
    "stroke_usefulness",
    "uncovered_contours",
    "warmup",
    "width_scale",
    "stroke_widths",
]

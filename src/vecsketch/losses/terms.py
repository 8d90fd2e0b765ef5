"""The loss terms of a sketch run, and the contract between a loss and the composer.

A run minimises ``sum_k w_k L_k``. :func:`loss_terms` lists the terms a
:class:`~vecsketch.SketchConfig` asks for, by name::

    semantic     w_semantic     L_semantic (CLIP, or the weights-free edge fallback)
    consistency  w_consistency  sum |M_f(p_t) - M_f(p_t+1)|_1 through the atlas
    motion       w_motion       the points follow the flow chain
    region       w_region       ink off the object
    shape        w_shape        the stroke prior
    anchor       (StrokeAnchor) the previous chunk's strokes

**The contract.** A loss declares what it reads in ``requires``: names of
:class:`~vecsketch.losses.LossContext` fields. The composer supplies every one of them and
routes the term by them:

- ``"rendered"``, ``"targets"``, ``"frames"``, ``"seeds"`` or ``"masks"`` (per image): a *frame
  term*, evaluated on the step's rendered frames (a mean over its images);
- otherwise a *point term* (``"points"``, ``"widths"``, ``"atlas"``, ``"motion"``, ``"step"``,
  ``"generator"``), evaluated once per step on the control points.

A loss that declares nothing, or a field that does not exist, or one the run cannot supply (the
atlas in the frame-wise baseline, the motion of a one-frame clip, masks of a clip without) is
refused before the first step with a line that names the loss and the field: never routed by
guess. A user's own loss is therefore ten lines (docs/method.md)::

    class StayInside(SketchLoss):
        requires = ("points", "atlas")
        def compute(self, ctx):
            uv = ctx.atlas.map_foreground(ctx.points.reshape(-1, 2), 0)
            return (uv.abs() - 1).clamp(min=0).sum()

    VideoSketcher(config, extra_losses={"inside": (StayInside(), 0.1)})
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any

import torch

from vecsketch._checks import describe
from vecsketch.losses.base import CombinedLoss, LossContext, SketchLoss

__all__ = [
    "FRAME_FIELDS",
    "POINT_FIELDS",
    "RESERVED_TERMS",
    "loss_terms",
    "semantic_weight",
    "route_terms",
    "check_requires",
]

#: Fields that are per rendered image: a loss that requires one is a frame term.
FRAME_FIELDS = ("rendered", "targets", "frames", "seeds", "masks")
#: Fields of the whole step: a loss that requires only these is a point term.
POINT_FIELDS = ("points", "widths", "atlas", "motion", "step", "generator")
#: Names of the terms the composer makes itself (extra losses may not take them).
RESERVED_TERMS = ("semantic", "consistency", "motion", "region", "shape", "anchor")

Terms = dict[str, tuple[SketchLoss, float]]


def check_requires(name: str, loss: object) -> tuple[str, ...]:
    """The fields ``loss`` declares, checked: a :class:`SketchLoss` whose ``requires`` is a
    non-empty tuple of :class:`LossContext` field names (``extras`` is always supplied and never
    needs declaring). Raises ``TypeError``/``ValueError`` naming the term otherwise.

    Example:
        >>> from vecsketch.losses import ConsistencyLoss
        >>> from vecsketch.losses.terms import check_requires
        >>> check_requires("consistency", ConsistencyLoss(lambda xy, t: xy))
        ('points',)
    """
    if not isinstance(loss, SketchLoss):
        raise TypeError(f"the loss term {name!r} must be a SketchLoss, got {describe(loss)}")
    req = getattr(loss, "requires", ())
    if isinstance(req, str) or not isinstance(req, (tuple, list)):
        raise TypeError(f"{type(loss).__name__}.requires (term {name!r}) must be a tuple of "
                        f"field names, got {describe(req)}")  # fmt: skip
    if not req:
        raise ValueError(
            f"{type(loss).__name__} (term {name!r}) declares no requires: set requires to the "
            f"LossContext fields it reads, e.g. ('points',) for a term on the control points or "
            f"('rendered', 'targets') for one on the rendered frames; the fields are "
            f"{list(FRAME_FIELDS + POINT_FIELDS)}"
        )
    known = set(LossContext.field_names())
    unknown = [r for r in req if r not in known or r == "extras"]
    if unknown:
        raise ValueError(f"{type(loss).__name__} (term {name!r}) requires {unknown}, which the "
                         f"composer does not supply; the fields are "
                         f"{list(FRAME_FIELDS + POINT_FIELDS)}")  # fmt: skip
    return tuple(req)


def route_terms(terms: Mapping[str, tuple[SketchLoss, float]], *, available: Mapping[str, bool]
                ) -> tuple[dict[str, tuple[SketchLoss, float]], dict[str, tuple[SketchLoss, float]]]:
    """Split ``terms`` into ``(frame_terms, point_terms)`` by what each requires (see the module
    docstring), after checking that the run can supply it.

    Args:
        terms: name -> (loss, weight).
        available: field -> whether this run has it (e.g. ``{"atlas": False}`` in the
            frame-wise baseline); fields not named are available.
    Returns:
        two dicts name -> (loss, weight), in the order of ``terms``.

    Example:
        >>> from vecsketch.losses import StrokeShapeLoss
        >>> from vecsketch.losses.terms import route_terms
        >>> frame, point = route_terms({"shape": (StrokeShapeLoss(), 0.05)}, available={})
        >>> list(frame), list(point)
        ([], ['shape'])
    """
    frame_terms: Terms = {}
    point_terms: Terms = {}
    for name, (loss, weight) in terms.items():
        req = check_requires(name, loss)
        missing = [r for r in req if not available.get(r, True)]
        if missing:
            why = {"atlas": "this run has no atlas (the frame-wise baseline)",
                   "motion": "this run has no motion (the frame-wise baseline, or one frame)",
                   "masks": "the clip has no masks"}  # fmt: skip
            raise ValueError(f"{type(loss).__name__} (term {name!r}) requires {missing[0]}, but "
                             f"{why.get(missing[0], 'this run does not have it')}")  # fmt: skip
        target = frame_terms if set(req) & set(FRAME_FIELDS) else point_terms
        target[name] = (loss, weight)
    return frame_terms, point_terms


def combined(terms: Mapping[str, tuple[SketchLoss, float]]) -> CombinedLoss | None:
    """One :class:`CombinedLoss` of the terms (None when there are none)."""
    if not terms:
        return None
    return CombinedLoss({k: v[0] for k, v in terms.items()}, {k: v[1] for k, v in terms.items()})


def semantic_weight(config: Any, loss: SketchLoss) -> float:
    """``config.w_semantic``, or the semantic loss's tuned ``default_weight`` when it is None.

    A weight tuned for the CLIP loss given to another semantic loss, or a loss without a tuned
    weight, is said in a ``UserWarning``.

    Example:
        >>> from vecsketch import SketchConfig
        >>> from vecsketch.losses import EdgeStructureLoss
        >>> from vecsketch.losses.terms import semantic_weight
        >>> semantic_weight(SketchConfig(), EdgeStructureLoss()) == EdgeStructureLoss.default_weight
        True
    """
    from vecsketch.losses.semantic import SemanticLoss

    tuned = getattr(loss, "default_weight", None)
    w = config.w_semantic
    if w is not None:
        clip_tuned = w == SemanticLoss.default_weight
        if clip_tuned and not isinstance(loss, SemanticLoss) and tuned != w:
            warnings.warn(
                f"w_semantic={w:g} is the weight tuned for the CLIP loss, but the "
                f"semantic term is {type(loss).__name__}"
                + (f" (its tuned weight is {tuned:g}; w_semantic=None uses it)" if tuned else ""),
                UserWarning,
                stacklevel=3,
            )
        return float(w)
    if tuned is None:
        warnings.warn(
            f"the semantic loss {type(loss).__name__} has no default_weight, so it gets "
            f"w_semantic={SemanticLoss.default_weight:g}, the weight tuned for the CLIP loss; "
            "set SketchConfig.w_semantic (or the loss's default_weight)",
            UserWarning,
            stacklevel=3,
        )
        return float(SemanticLoss.default_weight)
    return float(tuned)


def loss_terms(
    config: Any,
    *,
    height: int,
    width: int,
    num_frames: int,
    semantic: SketchLoss | None,
    atlas: Any = None,
    motion: Any = None,
    region: torch.Tensor | None = None,
    consistency: SketchLoss | None = None,
    extra: Mapping[str, tuple[SketchLoss, float]] | None = None,
    anchor: Any = None,
    same_life: torch.Tensor | None = None,
) -> Terms:
    """name -> (loss, weight) of every term of ``config`` with a non-zero weight.

    Args:
        config: a :class:`~vecsketch.SketchConfig`.
        height, width, num_frames: the clip's canvas and length.
        semantic: the semantic term (None: no semantic term). Its weight is
            :func:`semantic_weight`.
        atlas: the trained atlas (its ``map_foreground`` drives the consistency term), or None.
        motion: the clip's :class:`~vecsketch.motion.Motion` (the flow-chain term), or None.
        region: (T, 1, H, W) bool region of the object (the region term), or None.
        consistency: a loss to use instead of ``ConsistencyLoss(atlas.map_foreground)``.
        extra: more terms, name -> (loss, weight); weight 0 leaves a term out.
        anchor: a :class:`~vecsketch.StrokeAnchor` (the :class:`AnchorLoss` that holds its
            frames), or None.
        same_life: (T, N) bool, strokes with lifetimes: the consistency and flow-chain terms
            leave out the pairs across a stroke's break (held by reference, so a run that
            breaks strokes updates them in place); None: one life per stroke.

    Example:
        >>> from vecsketch import SketchConfig
        >>> from vecsketch.losses.terms import loss_terms
        >>> terms = loss_terms(SketchConfig(frame_wise=True), height=32, width=32, num_frames=4,
        ...                    semantic=None)
        >>> sorted(terms)
        ['shape']
    """
    from vecsketch.config import new_stroke_length
    from vecsketch.losses.anchor import AnchorLoss
    from vecsketch.losses.consistency import ConsistencyLoss
    from vecsketch.losses.motion import MotionConsistencyLoss
    from vecsketch.losses.region import ObjectRegionLoss
    from vecsketch.losses.shape import StrokeShapeLoss

    c = config
    terms: Terms = {}
    if semantic is not None and (c.w_semantic is None or c.w_semantic > 0):
        w = semantic_weight(c, semantic)
        if w > 0:
            terms["semantic"] = (semantic, w)
    if not c.frame_wise and c.w_consistency > 0:
        if consistency is not None:
            terms["consistency"] = (consistency, c.w_consistency)
        elif atlas is not None:
            terms["consistency"] = (ConsistencyLoss(atlas.map_foreground, same_life=same_life),
                                    c.w_consistency)  # fmt: skip
    if not c.frame_wise and c.w_motion > 0 and motion is not None and num_frames > 1:
        terms["motion"] = (MotionConsistencyLoss(motion, same_life=same_life), c.w_motion)
    if c.w_region > 0 and region is not None:
        terms["region"] = (ObjectRegionLoss(region, margin=c.region_margin), c.w_region)
    if c.w_shape > 0:
        # strokes may bend, but not grow past a few times their initial length
        start = new_stroke_length(c, height, width)
        terms["shape"] = (StrokeShapeLoss(max_length=c.max_length_factor * start), c.w_shape)
    for name, (loss, weight) in (extra or {}).items():
        if weight:
            terms[name] = (loss, float(weight))
    if anchor is not None:
        points = anchor.points
        terms["anchor"] = (AnchorLoss(anchor.frames, points), float(anchor.weight))
    return terms

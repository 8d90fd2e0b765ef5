"""The call convention every sketch loss follows, and a weighted sum of losses.

A sketcher calls every loss the same way, with keyword arguments (or one :class:`LossContext`)::

    value = loss(points=points, rendered=rendered, targets=targets, frames=frames, step=step)
    value = loss(LossContext(points=points, rendered=rendered, ...))   # the same

and gets a scalar tensor back. Each loss reads the fields it needs and ignores the others, so one
context can be handed to all of them; ``loss.requires`` names the fields a loss cannot do without
(a sketcher that sees no loss requiring ``"rendered"`` can skip rendering). A field a loss
requires but that is missing raises ``ValueError`` naming it; an unknown keyword raises
``TypeError`` (put free-form data in ``extras``).

Fields (all optional):

- ``points``: (T, N, 4, 2) float, every frame's control points, pixels, x right, y down.
- ``rendered``: (B, 3, H, W) float in [0, 1], rendered sketch frames (white background).
- ``targets``: (B, 3, H, W) float in [0, 1], the video frames ``rendered`` should resemble.
- ``frames``: (B,) int64, the frame index (into ``points``' T) of each rendered/target image;
  ``None`` means ``0 .. B-1``. Losses that cache per-frame data key the cache by it.
- ``widths``: (T, N) float, stroke widths in pixels.
- ``masks``: (B, 1, H, W) bool, the object in each target image, or None.
- ``step``: int, the optimisation step (for schedules).
- ``seeds``: (B,) int64, one random seed per rendered image, drawn by the sketcher's generator.
  A loss that draws random numbers per image (augmentations) seeds them from its image's seed,
  so an image's draws do not depend on which other images share the call: a step evaluated in
  chunks of frames, or split over several processes, draws exactly what the whole step draws.
- ``generator``: a ``torch.Generator`` for any other random draw of the step (the sketcher's
  own, whose state it checkpoints, so a resumed run draws what the uninterrupted one would).
- ``extras``: dict, anything else a custom loss wants.
- ``atlas``: the run's trained :class:`~vecsketch.atlas.LayeredAtlas` (frozen; its
  ``map_foreground(xy, t)`` gives atlas coordinates), or None in the frame-wise baseline.
- ``motion``: the clip's :class:`~vecsketch.motion.Motion` (checked optical flow between
  neighbouring frames), or None.

Losses whose value depends on the images (they require ``rendered``) return the *mean* over the
B images (each image weighs the same); that is what lets a step be split into chunks of frames,
each weighted by its share of the images, with gradients equal to the whole step's.

Losses that need only ``points`` (:class:`~vecsketch.losses.ConsistencyLoss`, ...) may also be
called with the points as their one positional argument: ``loss(points)``.

To write a loss, subclass :class:`SketchLoss`, set ``requires`` and implement
``compute(self, ctx) -> Tensor``. ``requires`` is also the contract with the composer
(:mod:`vecsketch.losses.terms`): it supplies every field a term declares (the atlas and the
motion included) and refuses, before the first step, a term that declares nothing or something
the run does not have. The input checks every loss of the package shares (points,
rendered/target images, the reduction) are here too, so that all losses accept and refuse the
same things with the same messages.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from torch import nn

from vecsketch._checks import describe, require_float, require_shape, require_tensor, same_device

__all__ = ["LossContext", "SketchLoss", "CombinedLoss"]


def _check_reduction(reduction: str) -> str:
    """``"sum"`` or ``"mean"``, else a ValueError naming ``reduction``."""
    if reduction not in ("sum", "mean"):
        raise ValueError(f"reduction must be 'sum' or 'mean', got {reduction!r}")
    return reduction


def _check_points(points: object, name: str = "points") -> torch.Tensor:
    """A (T, N, 4, 2) float tensor of control points, else a TypeError/ValueError naming it."""
    points = require_float(name, require_tensor(name, points))
    require_shape(name, points, (None, None, 4, 2), "(T, N, 4, 2)")
    return points


def _check_image_inputs(ctx: LossContext) -> tuple[torch.Tensor, torch.Tensor]:
    """``(rendered, targets)`` of an image loss: both (B, 3, H, W) float, same shape and device."""
    rendered = require_float("rendered", require_tensor("rendered", ctx.rendered))
    targets = require_float("targets", require_tensor("targets", ctx.targets))
    require_shape("rendered", rendered, (None, 3, None, None), "(B, 3, H, W)")
    if targets.shape != rendered.shape:
        raise ValueError(
            f"targets must have the shape of rendered {tuple(rendered.shape)}, "
            f"got {tuple(targets.shape)}"
        )
    same_device("targets", targets, "rendered", rendered)
    return rendered, targets


@dataclass
class LossContext:
    """Everything a loss may look at in one optimisation step (see the module docstring).

    Shapes: points (T, N, 4, 2); rendered and targets (B, 3, H, W) in [0, 1]; frames (B,) int64;
    widths (T, N); seeds (B,) int64; atlas and motion: the run's objects.
    """

    points: torch.Tensor | None = None
    rendered: torch.Tensor | None = None
    targets: torch.Tensor | None = None
    frames: torch.Tensor | None = None
    widths: torch.Tensor | None = None
    masks: torch.Tensor | None = None
    step: int | None = None
    seeds: torch.Tensor | None = None
    generator: torch.Generator | None = None
    extras: dict[str, Any] = field(default_factory=dict)
    atlas: Any = None
    motion: Any = None

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    def replace(self, **changes: Any) -> LossContext:
        """A copy with some fields replaced (the tensors are shared, not copied)."""
        return dataclasses.replace(self, **changes)


def _build_context(
    context: LossContext | torch.Tensor | None,
    fields: Mapping[str, Any],
    positional_points: bool = False,
) -> LossContext:
    if isinstance(context, torch.Tensor) and positional_points:
        if "points" in fields:
            raise TypeError("points given twice: as the positional argument and as points=")
        fields = dict(fields, points=context)
        context = None
    if context is not None and not isinstance(context, LossContext):
        also = " or the points tensor" if positional_points else ""
        raise TypeError(
            f"a loss takes keyword arguments or one LossContext{also} as its only positional "
            f"argument, got {describe(context)}"
        )
    names = LossContext.field_names()
    unknown = sorted(set(fields) - set(names))
    if unknown:
        raise TypeError(
            f"unknown loss argument(s) {unknown}; the fields are {list(names)} "
            "(pass anything else in extras={...})"
        )
    if context is None:
        return LossContext(**fields)
    return context.replace(**fields) if fields else context


class SketchLoss(nn.Module):
    """Base class of the sketch losses: ``loss(ctx)`` or ``loss(**fields)`` -> scalar tensor.

    Subclasses set the class attribute ``requires`` (names of :class:`LossContext` fields that
    must not be ``None``) and implement :meth:`compute`. Calling the module builds the context,
    checks ``requires`` and calls ``compute``. The result is a 0-dim tensor on the inputs' device
    (float64 when the inputs are float64).
    """

    requires: ClassVar[tuple[str, ...]] = ()
    #: The weight a sketcher gives this loss when the user sets none (the weight it was tuned
    #: at); ``None`` for losses without a tuned weight.
    default_weight: ClassVar[float | None] = None

    def forward(
        self, context: LossContext | torch.Tensor | None = None, /, **fields: Any
    ) -> torch.Tensor:
        # Point-only losses were named as ``loss(points)``: a positional tensor is the points.
        positional_points = "points" in self.requires and not (
            {"rendered", "targets"} & set(self.requires)
        )
        ctx = _build_context(context, fields, positional_points)
        for name in self.requires:
            if getattr(ctx, name) is None:
                raise ValueError(
                    f"{type(self).__name__} needs {name}=...; it was not given "
                    f"(it requires {list(self.requires)})"
                )
        return self.compute(ctx)

    def compute(self, ctx: LossContext) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError(f"{type(self).__name__} must implement compute(ctx)")


class CombinedLoss(SketchLoss):
    """Weighted sum of named losses: ``sum_k weight_k * loss_k(ctx)``.

    Args:
        losses: name -> :class:`SketchLoss` (ordered; the names label :attr:`breakdown`).
        weights: name -> float; missing names weigh 1. A weight of 0 skips the loss entirely
            (it is not computed, so it costs nothing).

    After each call :attr:`breakdown` holds every term's unweighted value (floats, detached) for
    logging and :attr:`seconds` the time each term took (forward only). ``requires`` is the union
    of the terms' requirements.
    """

    def __init__(
        self, losses: Mapping[str, SketchLoss], weights: Mapping[str, float] | None = None
    ) -> None:
        super().__init__()
        if not isinstance(losses, Mapping) or not losses:
            raise TypeError(
                f"losses must be a non-empty mapping name -> SketchLoss, got {describe(losses)}"
            )
        for name, loss in losses.items():
            if not isinstance(loss, SketchLoss):
                raise TypeError(f"losses[{name!r}] must be a SketchLoss, got {describe(loss)}")
        weights = dict(weights or {})
        unknown = sorted(set(weights) - set(losses))
        if unknown:
            raise ValueError(f"weights names {unknown} that are not in losses {list(losses)}")
        self.terms = nn.ModuleDict(dict(losses))
        self.weights: dict[str, float] = {}
        for name in losses:
            w = weights.get(name, 1.0)
            if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w):
                raise TypeError(f"weights[{name!r}] must be a finite number, got {describe(w)}")
            self.weights[name] = float(w)
        req: list[str] = []
        for name, loss in losses.items():
            if self.weights[name] != 0.0:
                req += [r for r in loss.requires if r not in req]
        self.requires = tuple(req)  # instance attribute shadows the class default
        self.breakdown: dict[str, float] = {}
        self.seconds: dict[str, float] = {}

    def weighted_breakdown(self) -> dict[str, float]:
        """The last call's terms times their weights (what each added to the total)."""
        return {name: self.weights[name] * v for name, v in self.breakdown.items()}

    def compute(self, ctx: LossContext) -> torch.Tensor:
        total: torch.Tensor | None = None
        self.breakdown, self.seconds = {}, {}
        for name, loss in self.terms.items():
            w = self.weights[name]
            if w == 0.0:
                continue
            t0 = time.perf_counter()
            value = loss(ctx)
            self.seconds[name] = time.perf_counter() - t0
            self.breakdown[name] = float(value.detach())
            total = w * value if total is None else total + w * value
        if total is None:
            raise ValueError("every weight of this CombinedLoss is 0; nothing to compute")
        return total

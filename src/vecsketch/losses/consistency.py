"""Sketch losses measured in the foreground atlas: temporal consistency and the initial warm-up.

These are terms of the *sketch* optimisation that read a trained atlas (its mapping); the atlas's
own training objectives are :mod:`vecsketch.atlas.losses`. (This module was
``vecsketch.losses.atlas``, a name that said the opposite; that path still works.)

Both take a *mapping* ``mapping(xy, t) -> uv``: ``xy`` (..., 2) pixel coordinates (x right,
y down), ``t`` (...) frame indices (an int64 tensor of the shape of ``xy[..., 0]``), ``uv``
(..., 2) atlas coordinates, differentiable in ``xy``. ``LayeredAtlas.map_foreground`` is one; an
analytic motion (``uv = A_t^{-1} xy``) is another. The mapping is held by reference (not
registered as a submodule: the loss never trains, saves or moves it). Freeze the atlas
(``atlas.requires_grad_(False)``) so backward does not accumulate gradients in it.

With ``M_t = mapping(., t)`` and ``p_{n,k}^t`` control point k of stroke n in frame t:

- :class:`ConsistencyLoss`: ``sum_t sum_n sum_k |M_t(p^t) - M_{t+1}(p^{t+1})|_1``, each neighbour
  pair counted in both directions (t -> t+1 and t+1 -> t, as the paper and reference code write
  it: twice the one-way sum, same minimiser) unless ``both_directions=False``.
- :class:`WarmupLoss`: ``sum_t sum_n sum_k |M_t(p^t) - M_{f_n}(p_n)|_1`` with ``p_n`` the
  sampled source stroke of frame ``f_n``; the targets ``M_{f_n}(p_n)`` are computed once, without
  gradient.

Strokes with lifetimes (``SketchConfig.lifetimes``): a stroke index may end one mark and begin
another within the clip. ``same_life`` (T, N) bool says, for every frame t >= 1, whether stroke
n of frame t is the same mark as in frame t - 1; the pair (t - 1, t) of a stroke counts only
where it is (row 0 is not read). None (default) is one life per index, today's loss exactly.

``reduction="sum"`` (default, the paper's and reference's) keeps published weights meaningful;
``"mean"`` divides by the number of terms (control points x frame pairs, per direction), so the
weight no longer depends on the number of frames and strokes.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from vecsketch._checks import (
    describe,
    require_finite,
    require_float,
    require_shape,
    require_tensor,
    same_device,
)
from vecsketch.losses.base import LossContext, SketchLoss, _check_points, _check_reduction

__all__ = ["ConsistencyLoss", "WarmupLoss", "map_points", "pair_mask"]

Mapping = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def _check_mapping(mapping: object) -> Mapping:
    if not callable(mapping):
        raise TypeError(f"mapping must be a callable mapping(xy, t) -> uv, got {describe(mapping)}")
    return mapping  # type: ignore[return-value]


def map_points(mapping: Mapping, xy: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Call ``mapping(xy, t)`` with ``t`` expanded to ``xy[..., 0]``'s shape; check the result.

    Args:
        xy: (..., 2) pixel coordinates.
        t: frame indices broadcastable to (...).
    Returns:
        uv: (..., 2).
    """
    t = t.expand(xy.shape[:-1])
    uv = mapping(xy, t)
    if not isinstance(uv, torch.Tensor) or uv.shape != xy.shape:
        raise ValueError(
            f"mapping(xy, t) must return uv of the shape of xy {tuple(xy.shape)}, "
            f"got {describe(uv)}"
        )
    return uv


def check_same_life(same_life: object) -> torch.Tensor | None:
    """A (T, N) bool ``same_life`` mask (module docstring) or None, else a ValueError/TypeError."""
    if same_life is None:
        return None
    m = require_tensor("same_life", same_life)
    if m.dtype != torch.bool or m.dim() != 2:
        raise ValueError(f"same_life must be a (T, N) bool tensor, got {describe(m)}")
    return m


def pair_mask(same_life: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Which neighbour pairs (t, t + 1) of each stroke are one mark: (T - 1, N) in points' dtype
    and device, 1 where ``same_life[t + 1, n]`` (module docstring), else 0.

    Args:
        same_life: (T, N) bool.
        points: (T, N, 4, 2) the points the pairs are of.

    Example:
        >>> import torch
        >>> from vecsketch.losses.consistency import pair_mask
        >>> same = torch.ones(3, 2, dtype=torch.bool); same[2, 1] = False   # stroke 1 breaks at 2
        >>> pair_mask(same, torch.zeros(3, 2, 4, 2)).tolist()
        [[1.0, 1.0], [1.0, 0.0]]
    """
    if tuple(same_life.shape) != tuple(points.shape[:2]):
        raise ValueError(f"same_life must have shape {tuple(points.shape[:2])} (T, N of the "
                         f"points), got {tuple(same_life.shape)}")  # fmt: skip
    return same_life[1:].to(device=points.device, dtype=points.dtype)


class ConsistencyLoss(SketchLoss):
    """L1 atlas distance of each control point between neighbouring frames.

    Call with ``points`` (T, N, 4, 2) float, pixels. Returns a scalar; zero exactly when every
    control point maps to the same atlas position in frames t and t + 1 for all t (and for
    T = 1).

    Args:
        mapping: ``mapping(xy, t) -> uv`` (module docstring).
        reduction: ``"sum"`` (paper) or ``"mean"`` (over (T - 1) * N * 4 point pairs; the value
            is then the mean L1 per pair whatever ``both_directions``).
        both_directions: count each pair from both ends (paper, reference): doubles the sum.
        same_life: (T, N) bool or None (module docstring): pairs across a stroke's break are
            left out (``"mean"`` then averages over the pairs kept). Held by reference: a run
            that breaks strokes updates it in place.
    """

    requires = ("points",)

    mapping: Mapping  # held by reference (__dict__), not a submodule

    def __init__(
        self,
        mapping: Mapping,
        *,
        reduction: str = "sum",
        both_directions: bool = True,
        same_life: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        self.__dict__["mapping"] = _check_mapping(mapping)  # by reference, not a submodule
        self.reduction = _check_reduction(reduction)
        self.both_directions = bool(both_directions)
        self.same_life = check_same_life(same_life)

    def compute(self, ctx: LossContext) -> torch.Tensor:
        points = _check_points(ctx.points)
        t_count = points.shape[0]
        if t_count < 2:
            return (points * 0.0).sum()  # no neighbours; keeps the graph connected
        t = torch.arange(t_count, device=points.device).view(t_count, 1, 1)
        uv = map_points(self.mapping, points, t)
        d = (uv[1:] - uv[:-1]).abs().sum(dim=-1)  # (T - 1, N, 4)
        if self.same_life is not None:
            keep = pair_mask(self.same_life, points)  # (T - 1, N)
            d = d * keep[..., None]
            if self.reduction == "mean":
                return d.sum() / (4.0 * keep.sum()).clamp(min=1.0)
        if self.reduction == "mean":
            return d.mean()
        return d.sum() * (2.0 if self.both_directions else 1.0)


class WarmupLoss(SketchLoss):
    """L1 atlas distance between propagated strokes and their source stroke.

    Args:
        mapping: ``mapping(xy, t) -> uv``.
        source_points: (N, 4, 2) float, the stroke sampled in its source frame, pixels.
        source_frames: (N,) integer frame index of each source stroke.
        reduction: ``"sum"`` (paper) or ``"mean"`` (over T * N * 4 control points).

    Call with ``points`` (T, N, 4, 2): point k of stroke n in frame t is pulled to the atlas
    position ``mapping(source_points[n, k], source_frames[n])`` (buffer ``target_uv``, (N, 4, 2),
    computed once without gradient); only ``points`` receive gradients.
    """

    requires = ("points",)

    mapping: Mapping  # held by reference (__dict__), not a submodule
    target_uv: torch.Tensor  # a buffer

    def __init__(
        self,
        mapping: Mapping,
        source_points: torch.Tensor,
        source_frames: torch.Tensor,
        *,
        reduction: str = "sum",
    ) -> None:
        super().__init__()
        self.__dict__["mapping"] = _check_mapping(mapping)
        self.reduction = _check_reduction(reduction)
        src = require_float("source_points", require_tensor("source_points", source_points))
        require_shape("source_points", src, (None, 4, 2), "(N, 4, 2)")
        require_finite("source_points", src)
        fr = require_tensor("source_frames", source_frames)
        if fr.shape != (src.shape[0],) or fr.dtype == torch.bool or fr.is_complex():
            raise ValueError(
                f"source_frames must be a ({src.shape[0]},) tensor of frame indices, "
                f"got {describe(fr)}"
            )
        same_device("source_frames", fr, "source_points", src)
        with torch.no_grad():
            target = map_points(self.mapping, src.detach(), fr.view(-1, 1))
        self.register_buffer("target_uv", target.detach().clone())
        self.num_strokes = int(src.shape[0])

    def compute(self, ctx: LossContext) -> torch.Tensor:
        points = _check_points(ctx.points)
        if points.shape[1] != self.num_strokes:
            raise ValueError(
                f"points must have N = {self.num_strokes} strokes (as source_points), "
                f"got shape {tuple(points.shape)}"
            )
        same_device("points", points, "source_points", self.target_uv)
        t_count = points.shape[0]
        t = torch.arange(t_count, device=points.device).view(t_count, 1, 1)
        uv = map_points(self.mapping, points, t)
        d = (uv - self.target_uv.to(uv.dtype)).abs()
        return d.sum() if self.reduction == "sum" else d.sum(-1).mean()

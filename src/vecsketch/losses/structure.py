"""A semantic-loss fallback that needs no pretrained weights: multi-scale edge structure.

This is not a semantic loss: it knows nothing of objects, only where the target's edges are. It
exists so that the sketcher does something sensible (strokes drawn to image edges) when no CLIP
weights are available. With ``s`` the sketch's ink and ``e`` the target's edge map::

    s = 1 - luma(sketch)                                  (ink: 1 on black strokes, 0 on paper)
    e = min(1, |grad(G_1 * luma(target))| / q99)          (q99: the 99th percentile of it)
    s_0 = G_sigma0 * s,  s_{l+1} = pool2(G_1 * s_l)        (a Gaussian pyramid, likewise e_l)
    L = mean_frames sum_l w_l * mean((s_l - e_l)^2) / (mean(e_l^2) + eps)

Each level is normalised by the target's own energy there, so coarse levels (where both maps are
faint) weigh as much as fine ones. The coarse levels are what let a stroke far from any edge
feel it: at level l a stroke "sees" edges about ``sigma0 * 2^l`` pixels away, so with the
default 5 levels gradients reach strokes from a few tens of pixels.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from vecsketch._checks import describe, require_float, require_positive_int, require_tensor

# Re-exported: the contours have their own home (the initialisation and visibility use them).
from vecsketch.contours import contour_map, hed_maps, silhouette
from vecsketch.imaging import gaussian_blur, gradient_magnitude, luma
from vecsketch.imaging import ink as ink_map  # the metrics' ink too: one definition of ink
from vecsketch.losses.base import LossContext, SketchLoss, _check_image_inputs

#: What EdgeStructureLoss compares the ink with (``target=``).
_TARGETS = ("contours", "gradient", "hed", "hed_soft")

__all__ = ["EdgeStructureLoss", "edge_map", "contour_map", "silhouette", "ink_map"]


def edge_map(images: torch.Tensor, *, sigma: float = 1.0, quantile: float = 0.99) -> torch.Tensor:
    """Edge strength in [0, 1]: gradient magnitude of the blurred grey image, divided by its
    ``quantile``-th value per image (so the strongest 1 % of edge pixels saturate at 1).

    Args:
        images: (B, 3, H, W) or (B, 1, H, W) in [0, 1].
    Returns:
        (B, 1, H, W).
    """
    g = gradient_magnitude(gaussian_blur(luma(images), sigma))
    q = torch.quantile(g.flatten(1), quantile, dim=1).clamp(min=1e-3)  # flat images: no edges
    return (g / q.view(-1, 1, 1, 1)).clamp(max=1.0)


class EdgeStructureLoss(SketchLoss):
    """Multi-scale L2 between a sketch's ink and the target's edge map (no CLIP needed).

    Call with ``rendered`` (B, 3, H, W) and ``targets`` (B, 3, H, W) in [0, 1], and optionally
    ``masks`` (B, 1, H, W) bool (the object in each target: its silhouette joins the
    contours). Zero for a sketch whose ink equals the target's edge map; differentiable w.r.t.
    ``rendered``.

    Args:
        levels: pyramid levels (each halves the resolution; stops early at 4 pixels).
        level_weights: one weight per level (default all 1).
        sigma0: blur of level 0, in pixels.
        edge_sigma: pre-blur of the target before its gradient, in pixels.
        eps: added to each level's normaliser (keeps edge-free targets finite).
        target: ``"contours"`` (default: :func:`contour_map`, thin lines where a person would
            draw, the silhouette included), ``"gradient"`` (:func:`edge_map`: every
            gradient, fur and texture included, as strokes of grey), ``"hed"`` (HED's 1-px
            contours plus the silhouette, :func:`~vecsketch.contours.hed_maps`) or
            ``"hed_soft"`` (HED's soft map, zeroed off the object when masks are given).
            HED costs about 0.5 s per 224x224 frame: a sketch run computes it once per clip
            and hands the maps over (:meth:`with_target_maps`); without them the loss runs
            the network on every call (the HED weights: one line naming the install command
            when they are missing).

    Attributes:
        target_maps: (T, 1, H, W) precomputed target maps of a clip's frames, indexed by the
            context's ``frames`` (None: computed from ``targets`` on every call): HED's with
            ``SketchConfig(contour_target="hed")``, the atlas texture's contours with
            ``SketchConfig(contour_source="atlas")``.
    """

    requires = ("rendered", "targets")
    default_weight = 200.0

    def __init__(
        self,
        *,
        levels: int = 5,
        level_weights: Sequence[float] | None = None,
        sigma0: float = 1.0,
        edge_sigma: float = 1.0,
        eps: float = 1e-4,
        target: str = "contours",
    ) -> None:
        super().__init__()
        self.levels = require_positive_int("levels", levels)
        if level_weights is None:
            level_weights = [1.0] * self.levels
        if len(level_weights) != self.levels or not all(
            isinstance(w, (int, float)) and math.isfinite(w) and w >= 0 for w in level_weights
        ):
            raise ValueError(
                f"level_weights must be {self.levels} finite numbers >= 0, got {level_weights!r}"
            )
        self.level_weights = [float(w) for w in level_weights]
        for name, v in (("sigma0", sigma0), ("edge_sigma", edge_sigma), ("eps", eps)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        self.sigma0, self.edge_sigma, self.eps = float(sigma0), float(edge_sigma), float(eps)
        if target not in _TARGETS:
            raise ValueError(f"target must be one of {list(_TARGETS)}, got {target!r}")
        self.target = target
        self.target_maps: torch.Tensor | None = None
        self._hed: dict = {}  # (dtype, device) -> HED, loaded on first use (not a submodule)

    def with_target_maps(self, maps: torch.Tensor) -> EdgeStructureLoss:
        """A copy of this loss that compares with ``maps`` (T, 1, H, W) in [0, 1], one per
        frame of the clip, instead of computing its target from the step's images (HED once
        per clip rather than per step). This loss is left as it was."""
        maps = require_float("maps", require_tensor("maps", maps))
        if maps.dim() != 4 or maps.shape[1] != 1:
            raise ValueError(f"maps must have shape (T, 1, H, W), got {describe(maps)}")
        out = copy.copy(self)
        out.target_maps = maps.detach()
        return out

    def target_map(self, targets: torch.Tensor, masks: torch.Tensor | None = None) -> torch.Tensor:
        """What the sketch's ink should look like: (B, 1, H, W) in [0, 1], no gradient."""
        if self.target == "contours":
            return contour_map(targets, masks, sigma=self.edge_sigma)
        if self.target == "gradient":
            return edge_map(targets, sigma=self.edge_sigma)
        from vecsketch.edges import load_hed  # lazily: the network and its weights

        key = (targets.dtype, targets.device)
        if key not in self._hed:
            self._hed[key] = load_hed(dtype=targets.dtype, device=targets.device)
        ridges, soft = hed_maps(targets, masks, model=self._hed[key])
        return soft if self.target == "hed_soft" else ridges

    def _stored_maps(self, ctx: LossContext, like: torch.Tensor) -> torch.Tensor:
        """The precomputed maps of the context's frames, checked against the images."""
        maps = self.target_maps
        assert maps is not None
        frames = ctx.frames
        if frames is None:
            frames = torch.arange(like.shape[0], device=maps.device)
        frames = frames.to(maps.device)
        if frames.numel() and (int(frames.min()) < 0 or int(frames.max()) >= maps.shape[0]):
            raise ValueError(f"frames {frames.tolist()} index past the {maps.shape[0]} target maps")
        if tuple(maps.shape[2:]) != tuple(like.shape[2:]):
            raise ValueError(f"target_maps are {tuple(maps.shape[2:])} pixels, the rendered "
                             f"images {tuple(like.shape[2:])}")  # fmt: skip
        return maps[frames].to(like.dtype)

    def pyramid(self, maps: torch.Tensor) -> list[torch.Tensor]:
        """(B, 1, H, W) -> list of blurred levels, level l at resolution H / 2^l."""
        out = [gaussian_blur(maps, self.sigma0)]
        while len(out) < self.levels and min(out[-1].shape[-2:]) >= 8:
            out.append(F.avg_pool2d(gaussian_blur(out[-1], 1.0), 2))
        return out

    def compute(self, ctx: LossContext) -> torch.Tensor:
        rendered, targets = _check_image_inputs(ctx)
        masks = ctx.masks
        if masks is not None and tuple(masks.shape) != (rendered.shape[0], 1, *rendered.shape[2:]):
            raise ValueError(
                f"masks must have shape {(rendered.shape[0], 1, *rendered.shape[2:])}, got "
                f"{tuple(masks.shape)}"
            )
        with torch.no_grad():
            if self.target_maps is not None:
                tgt = self.pyramid(self._stored_maps(ctx, rendered))
            else:
                tgt = self.pyramid(self.target_map(targets.to(rendered.dtype), masks))
        ink = self.pyramid(ink_map(rendered))
        total = rendered.new_zeros(())
        # The pyramid can stop early on small images: zip drops the unused weights.
        for w, s, e in zip(self.level_weights, ink, tgt, strict=False):
            if w == 0:
                continue
            err = (s - e).square().flatten(1).mean(1)
            norm = e.square().flatten(1).mean(1) + self.eps
            total = total + w * (err / norm).mean()
        return total

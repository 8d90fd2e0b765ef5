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

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from vecsketch._checks import require_float, require_positive_int, require_shape, require_tensor
from vecsketch.imaging import gaussian_blur, gradient_magnitude, luma
from vecsketch.imaging import ink as ink_map  # the metrics' ink too: one definition of ink
from vecsketch.losses.base import LossContext, SketchLoss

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


def silhouette(masks: torch.Tensor) -> torch.Tensor:
    """The outline of bool masks (B, 1, H, W): mask pixels with a 4-neighbour outside the mask
    (the frame's border does not count as outside). Returns (B, 1, H, W) bool."""
    require_tensor("masks", masks)
    if masks.dim() != 4 or masks.shape[1] != 1:
        raise ValueError(f"masks must have shape (B, 1, H, W), got {tuple(masks.shape)}")
    m = masks.bool()
    p = F.pad(m.to(torch.uint8), (1, 1, 1, 1), mode="replicate").bool()
    inner = p[..., 1:-1, :-2] & p[..., 1:-1, 2:] & p[..., :-2, 1:-1] & p[..., 2:, 1:-1]
    return m & ~inner


def contour_map(
    images: torch.Tensor,
    masks: torch.Tensor | None = None,
    *,
    sigma: float = 1.0,
    quantile: float = 0.8,
    low_ratio: float = 0.4,
) -> torch.Tensor:
    """Thin contours of images, as a person would draw them: 1 on a contour, 0 elsewhere.

    Canny edges (OpenCV) of the blurred luma with thresholds chosen per image, so that faint
    objects (a white dog on white paper) get their contours as well as contrasty ones: the high
    threshold is the ``quantile`` of the Sobel gradient magnitude over the pixels that have any
    gradient (inside the masks, when given), the low one ``low_ratio`` times it. With masks the
    silhouette (:func:`silhouette`) is added, and edges are kept only on the masks grown by two
    pixels.

    Args:
        images: (B, 3, H, W) or (B, 1, H, W) in [0, 1].
        masks: (B, 1, H, W) bool object masks, or None.
        sigma: Gaussian blur before the edge detector, pixels.
        quantile: in (0, 1): the share of gradient pixels below the high threshold.
        low_ratio: in (0, 1]: low threshold / high threshold (hysteresis).
    Returns:
        (B, 1, H, W) in {0, 1}, the images' dtype and device (no gradient).
    """
    import cv2
    import numpy as np

    x = require_float("images", require_tensor("images", images))
    require_shape("images", x, (None, None, None, None), "(B, C, H, W)")
    if not (0.0 < quantile < 1.0):
        raise ValueError(f"quantile must be in (0, 1), got {quantile!r}")
    if not (0.0 < low_ratio <= 1.0):
        raise ValueError(f"low_ratio must be in (0, 1], got {low_ratio!r}")
    b, _, h, w = x.shape
    if masks is not None:
        require_tensor("masks", masks)
        if tuple(masks.shape) != (b, 1, h, w):
            raise ValueError(f"masks must have shape {(b, 1, h, w)}, got {tuple(masks.shape)}")
        masks = masks.bool()
    with torch.no_grad():
        grey = gaussian_blur(luma(x.detach().to(torch.float64)), sigma) if sigma > 0 else luma(x)
        u8 = (grey[:, 0].clamp(0, 1) * 255.0 + 0.5).floor().to(torch.uint8).cpu().numpy()
        region = None
        if masks is not None:
            grown = F.max_pool2d(masks.to(torch.float32), 5, stride=1, padding=2) > 0
            region = grown[:, 0].cpu().numpy()
        out = np.zeros((b, h, w), dtype=bool)
        for i in range(b):
            g = u8[i]
            gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
            gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
            mag = np.hypot(gx, gy)
            sel = mag > 4.0  # more than about one grey level per pixel: any gradient at all
            if region is not None:
                sel &= region[i]
            if not sel.any():
                continue
            # below the strongest edge: on clean step edges every edge pixel has the maximum
            high = max(min(float(np.quantile(mag[sel], quantile)), 0.75 * float(mag.max())), 8.0)
            edges = cv2.Canny(g, low_ratio * high, high, L2gradient=True) > 0
            out[i] = edges if region is None else edges & region[i]
        result = torch.from_numpy(out)[:, None].to(x.device)
        if masks is not None:
            result |= silhouette(masks)
    return result.to(x.dtype)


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
            draw, the silhouette included) or ``"gradient"`` (:func:`edge_map`: every
            gradient, fur and texture included, as strokes of grey).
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
        if target not in ("contours", "gradient"):
            raise ValueError(f"target must be 'contours' or 'gradient', got {target!r}")
        self.target = target

    def target_map(self, targets: torch.Tensor, masks: torch.Tensor | None = None) -> torch.Tensor:
        """What the sketch's ink should look like: (B, 1, H, W) in [0, 1], no gradient."""
        if self.target == "contours":
            return contour_map(targets, masks, sigma=self.edge_sigma)
        return edge_map(targets, sigma=self.edge_sigma)

    def pyramid(self, maps: torch.Tensor) -> list[torch.Tensor]:
        """(B, 1, H, W) -> list of blurred levels, level l at resolution H / 2^l."""
        out = [gaussian_blur(maps, self.sigma0)]
        while len(out) < self.levels and min(out[-1].shape[-2:]) >= 8:
            out.append(F.avg_pool2d(gaussian_blur(out[-1], 1.0), 2))
        return out

    def compute(self, ctx: LossContext) -> torch.Tensor:
        rendered = require_float("rendered", require_tensor("rendered", ctx.rendered))
        targets = require_float("targets", require_tensor("targets", ctx.targets))
        require_shape("rendered", rendered, (None, 3, None, None), "(B, 3, H, W)")
        if targets.shape != rendered.shape:
            raise ValueError(
                f"targets must have the shape of rendered {tuple(rendered.shape)}, "
                f"got {tuple(targets.shape)}"
            )
        masks = ctx.masks
        if masks is not None and tuple(masks.shape) != (rendered.shape[0], 1, *rendered.shape[2:]):
            raise ValueError(
                f"masks must have shape {(rendered.shape[0], 1, *rendered.shape[2:])}, got "
                f"{tuple(masks.shape)}"
            )
        with torch.no_grad():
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

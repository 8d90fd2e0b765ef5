"""Saliency maps that steer where strokes start.

- :func:`clip_saliency` - CLIPasso's map: the attention of the CLS token to the image patches,
  averaged over heads and over the ViT's layers (12 for ViT-B/32), reshaped to the patch grid,
  upsampled bicubically to the image and min-max normalised to [0, 1].
- :func:`fallback_saliency` - when no ViT tower (or no weights) is at hand: local edge density
  (the gradient magnitude blurred over about a CLIP patch), times a softly dilated foreground
  mask when one is given, normalised to [0, 1]. It favours textured, structured regions of the
  object; it knows nothing of semantics.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from vecsketch._checks import describe, require_float, require_range, require_tensor, same_device
from vecsketch.clip import normalize as clip_normalize
from vecsketch.imaging import gaussian_blur, gradient_magnitude, luma

__all__ = ["clip_saliency", "fallback_saliency"]


def _images(image: object, name: str = "image") -> tuple[torch.Tensor, bool]:
    image = require_float(name, require_tensor(name, image))
    if image.dim() == 3 and image.shape[0] == 3:
        return image[None], True
    if image.dim() == 4 and image.shape[1] == 3:
        return image, False
    raise ValueError(f"{name} must have shape (3, H, W) or (B, 3, H, W), got {tuple(image.shape)}")


def _masks(mask: object, images: torch.Tensor) -> torch.Tensor | None:
    if mask is None:
        return None
    mask = require_tensor("mask", mask)
    b, _, h, w = images.shape
    if mask.dim() == 2:
        mask = mask[None].expand(b, *mask.shape)  # one mask for every image
    if mask.dim() == 4 and mask.shape[1] == 1:  # a Clip's (T, 1, H, W) masks
        mask = mask[:, 0]
    if mask.shape != (b, h, w):
        raise ValueError(
            f"mask must have shape ({h}, {w}) or ({b}, {h}, {w}), got {tuple(mask.shape)}"
        )
    same_device("mask", mask, "image", images)
    mask = mask.to(images.dtype)
    require_range("mask", mask, 0.0, 1.0)
    return mask[:, None]


def _minmax(x: torch.Tensor) -> torch.Tensor:
    flat = x.flatten(1)
    lo = flat.min(1, keepdim=True).values
    span = flat.max(1, keepdim=True).values - lo
    flat = torch.where(span > 0, (flat - lo) / span.clamp(min=1e-30), torch.zeros_like(flat))
    return flat.view_as(x)


def clip_saliency(
    image: torch.Tensor, tower: nn.Module, *, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """CLIPasso saliency from a ViT tower's CLS attention.

    Args:
        image: (3, H, W) or (B, 3, H, W) RGB in [0, 1].
        tower: a ViT CLIP tower with ``cls_attention(images) -> (B, L, heads, P)`` (e.g.
            ``vecsketch.clip.create_visual("ViT-B/32")`` with loaded weights); ``P`` must be a
            square number of patches.
        mask: (H, W) or (B, H, W) in [0, 1]: the image is composited on white outside it
            before the tower sees it (CLIPasso's ``mask_object_attention``).
    Returns:
        (H, W) or (B, H, W) in [0, 1], image dtype and device.
    """
    images, single = _images(image)
    if not callable(getattr(tower, "cls_attention", None)):
        raise TypeError(
            "tower must be a ViT CLIP tower with cls_attention(images) (e.g. "
            f"create_visual('ViT-B/32')), got {describe(tower)}; use fallback_saliency otherwise"
        )
    m = _masks(mask, images)
    if m is not None:
        images = images * m + (1.0 - m)
    b, _, h, w = images.shape
    r = int(getattr(tower, "input_resolution", 224))
    params = list(tower.parameters())
    dtype = params[0].dtype if params else images.dtype
    if params:
        same_device("image", images, "the tower's parameters", params[0])
    x = images.to(dtype)
    if (h, w) != (r, r):
        x = F.interpolate(
            x, size=(r, r), mode="bilinear", align_corners=False, antialias=h > r or w > r
        )
    with torch.no_grad():
        att = tower.cls_attention(clip_normalize(x))
    if not isinstance(att, torch.Tensor) or att.dim() != 4 or att.shape[0] != b:
        raise ValueError(f"tower.cls_attention must return (B, L, heads, P), got {describe(att)}")
    p = att.shape[-1]
    g = math.isqrt(p)
    if g * g != p:
        raise ValueError(f"cls_attention returned {p} patches, not a square grid")
    # clamp(min=0) as CLIPasso (softmax weights are >= 0 anyway), mean over layers and heads.
    rel = att.clamp(min=0).mean(dim=(1, 2)).view(b, 1, g, g).to(images.dtype)
    rel = F.interpolate(rel, size=(h, w), mode="bicubic", align_corners=False)
    rel = _minmax(rel)[:, 0]
    return rel[0] if single else rel


def fallback_saliency(
    image: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    sigma: float | None = None,
) -> torch.Tensor:
    """Weight-free saliency: blurred edge density, times a dilated mask (module docstring).

    ``S = minmax(G_sigma * |grad(G_1 * luma)|) * min(1, 2 G_{s_m} * mask)`` with ``sigma``
    default ``min(H, W) / 14`` (16 px at 224 px: half a ViT-B/32 patch) and
    ``s_m = min(H, W) / 100``; the factor 2 makes the silhouette itself count fully. Min-max
    normalised to [0, 1] at the end.

    Args:
        image: (3, H, W) or (B, 3, H, W) RGB in [0, 1].
        mask: (H, W) or (B, H, W) foreground in [0, 1], or None.
        sigma: density blur in pixels.
    Returns:
        (H, W) or (B, H, W) in [0, 1].
    """
    images, single = _images(image)
    m = _masks(mask, images)
    h, w = images.shape[-2:]
    s = float(sigma) if sigma is not None else min(h, w) / 14.0
    if not (math.isfinite(s) and s > 0):
        raise ValueError(f"sigma must be a positive number, got {sigma!r}")
    density = gaussian_blur(gradient_magnitude(gaussian_blur(luma(images), 1.0)), s)
    sal = _minmax(density)
    if m is not None:
        soft = (2.0 * gaussian_blur(m, max(min(h, w) / 100.0, 0.5))).clamp(max=1.0)
        sal = _minmax(sal * soft)
    sal = sal[:, 0]
    return sal[0] if single else sal

"""eXtended Difference of Gaussians (XDoG) edge maps.

With ``g`` the grey image (Rec. 709 luma) and ``G_s`` a Gaussian blur of standard deviation s::

    D = G_sigma * g - gamma * G_{k sigma} * g
    T = 1                              where D >= epsilon
    T = 1 + tanh(phi * (D - epsilon))  where D <  epsilon

(Winnemoeller, Kyprianidis and Olsen, "XDoG: an eXtended difference-of-Gaussians compendium",
2012, eq. 5 with tau = gamma). Polarity: **1 is paper, 0 is ink** - a pixel goes towards 0 when
it is darker than ``gamma`` times its wide surround by more than ``-epsilon`` (with the
reference parameters: the dark side of a contrast edge, ~1.3 k sigma pixels wide, and thin dark
lines). CLIPasso weighs stroke sampling by ``1 - XDoG``.

``variant="clipasso"`` reproduces the reference code instead: it swaps the branches
(``T = 1`` where ``D < epsilon``, ``1 + tanh(phi * D)`` elsewhere, no ``- epsilon`` shift),
min-max normalises per image and binarises with Otsu's threshold. On a step edge that marks a
band *beside* the strong-contrast zone as ink and the zone itself as mid-grey; we keep it only
for comparison with the reference.
"""

from __future__ import annotations

import math

import torch

from vecsketch._checks import require_finite, require_float, require_tensor
from vecsketch.imaging import gaussian_blur, luma

__all__ = ["xdog", "otsu_threshold"]


def _as_batch(image: torch.Tensor, name: str) -> tuple[torch.Tensor, tuple[int, ...]]:
    """(H, W) / (C, H, W) / (B, C, H, W), C in {1, 3} -> (B, C, H, W) and the output shape."""
    if image.dim() == 2:
        return image[None, None], tuple(image.shape)
    if image.dim() == 3 and image.shape[0] in (1, 3):
        return image[None], tuple(image.shape[1:])
    if image.dim() == 4 and image.shape[1] in (1, 3):
        return image, (image.shape[0], *image.shape[2:])
    raise ValueError(
        f"{name} must have shape (H, W), (3, H, W) or (B, 3, H, W) (or 1 channel), "
        f"got {tuple(image.shape)}"
    )


def otsu_threshold(values: torch.Tensor, bins: int = 256) -> torch.Tensor:
    """Otsu's threshold of each row: (B, P) -> (B,), the bin centre maximising the
    between-class variance (as ``skimage.filters.threshold_otsu``)."""
    lo = values.min(dim=1).values
    hi = values.max(dim=1).values
    out = []
    for v, a, b in zip(values, lo.tolist(), hi.tolist(), strict=True):
        if b <= a:
            out.append(torch.as_tensor(a, dtype=values.dtype, device=values.device))
            continue
        hist = torch.histc(v, bins=bins, min=a, max=b)
        centres = a + (torch.arange(bins, dtype=values.dtype, device=values.device) + 0.5) * (
            (b - a) / bins
        )
        # class 0 = bins <= i, class 1 = bins > i: weights and means from either end
        w0 = torch.cumsum(hist, 0)
        w1_rev = torch.cumsum(hist.flip(0), 0)
        w1 = w1_rev.flip(0)
        m0 = torch.cumsum(hist * centres, 0) / w0.clamp(min=1e-12)
        m1 = (torch.cumsum((hist * centres).flip(0), 0) / w1_rev.clamp(min=1e-12)).flip(0)
        var = w0[:-1] * w1[1:] * (m0[:-1] - m1[1:]) ** 2
        out.append(centres[int(torch.argmax(var))])
    return torch.stack(out)


def xdog(
    image: torch.Tensor,
    *,
    gamma: float = 0.98,
    phi: float = 200.0,
    epsilon: float = -0.1,
    sigma: float = 0.8,
    k: float = 10.0,
    variant: str = "winnemoller",
    binarize: bool | None = None,
) -> torch.Tensor:
    """XDoG edge map (module docstring): 1 = paper, 0 = edge ink.

    Args:
        image: (H, W) grey, (3, H, W) RGB or (B, 3, H, W) RGB (or 1-channel), float in [0, 1].
        gamma, phi, epsilon, sigma, k: the XDoG parameters (defaults: the reference's).
        variant: ``"winnemoller"`` (the published formula, default) or ``"clipasso"`` (the
            reference code's variant, for comparison).
        binarize: threshold the result (0.5 for winnemoller, Otsu for clipasso); default False
            for winnemoller, True for clipasso (as the reference).
    Returns:
        (H, W) or (B, H, W) in [0, 1], image dtype and device.
    """
    require_tensor("image", image)
    require_float("image", image)
    require_finite("image", image)
    batch, out_shape = _as_batch(image, "image")
    for name, v in (("sigma", sigma), ("k", k), ("phi", phi)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive number, got {v!r}")
    if variant not in ("winnemoller", "clipasso"):
        raise ValueError(f"variant must be 'winnemoller' or 'clipasso', got {variant!r}")
    grey = luma(batch)
    d = gaussian_blur(grey, sigma) - gamma * gaussian_blur(grey, sigma * k)
    if variant == "winnemoller":
        t = torch.where(d >= epsilon, torch.ones_like(d), 1.0 + torch.tanh(phi * (d - epsilon)))
        if binarize:
            t = (t >= 0.5).to(t.dtype)
    else:
        t = torch.where(d < epsilon, torch.ones_like(d), 1.0 + torch.tanh(phi * d))
        flat = t.flatten(1)
        lo = flat.min(dim=1, keepdim=True).values
        span = (flat.max(dim=1, keepdim=True).values - lo).clamp(min=1e-12)
        flat = (flat - lo) / span
        if binarize is None or binarize:
            flat = (flat >= otsu_threshold(flat)[:, None]).to(flat.dtype)
        t = flat.view_as(t)
    return t.reshape(out_shape)

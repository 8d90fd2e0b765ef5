"""Small differentiable image filters the losses and the initialisation share.

- :func:`gaussian_blur`: separable Gaussian convolution with edge-replicating borders.
- :func:`luminance`: Rec. 709 grey value of RGB images (as skimage's rgb2gray).
- :func:`gradient_magnitude`: central-difference gradient magnitude of a grey image.

Images are ``(B, C, H, W)`` float tensors; every function keeps dtype and device and is
differentiable through plain autograd.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from vecsketch._checks import require_float, require_tensor

__all__ = ["gaussian_kernel1d", "gaussian_blur", "luminance", "gradient_magnitude"]

# Rec. 709 luma weights, the ones skimage's rgb2gray applies (the reference XDoG uses rgb2gray).
_LUMA = (0.2125, 0.7154, 0.0721)


def gaussian_kernel1d(
    sigma: float, *, truncate: float = 4.0, dtype: torch.dtype, device: torch.device | str
) -> torch.Tensor:
    """Normalised sampled Gaussian of standard deviation ``sigma`` pixels.

    Returns a ``(2r + 1,)`` kernel with radius ``r = int(truncate * sigma + 0.5)``, the rule of
    ``scipy.ndimage.gaussian_filter`` (so results can be compared with it).
    """
    if not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a positive finite number, got {sigma!r}")
    radius = max(int(truncate * float(sigma) + 0.5), 1)
    x = torch.arange(-radius, radius + 1, dtype=dtype, device=device)
    k = torch.exp(-0.5 * (x / float(sigma)) ** 2)
    return k / k.sum()


def gaussian_blur(images: torch.Tensor, sigma: float, *, truncate: float = 4.0) -> torch.Tensor:
    """Blur every channel with a separable Gaussian; borders replicate the edge pixel.

    Args:
        images: (B, C, H, W) float32/float64.
        sigma: standard deviation in pixels (> 0).
        truncate: kernel radius in standard deviations (scipy's default 4).
    Returns:
        (B, C, H, W), same dtype and device. Equals
        ``scipy.ndimage.gaussian_filter(x, (0, 0, sigma, sigma), mode="nearest")``.
    """
    require_tensor("images", images)
    require_float("images", images)
    if images.dim() != 4:
        raise ValueError(f"images must have shape (B, C, H, W), got {tuple(images.shape)}")
    b, c, h, w = images.shape
    k = gaussian_kernel1d(sigma, truncate=truncate, dtype=images.dtype, device=images.device)
    r = (k.numel() - 1) // 2
    x = images.reshape(b * c, 1, h, w)
    # Replicate padding works for any radius (reflect needs pad < size) and adds no false edges.
    x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1))
    x = F.conv2d(F.pad(x, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1))
    return x.reshape(b, c, h, w)


def luminance(images: torch.Tensor) -> torch.Tensor:
    """Grey value of RGB images (Rec. 709 weights, as ``skimage.color.rgb2gray``).

    Args:
        images: (B, 3, H, W) RGB, or (B, 1, H, W) already grey (returned as is).
    Returns:
        (B, 1, H, W).
    """
    if images.dim() != 4 or images.shape[1] not in (1, 3):
        raise ValueError(
            f"images must have shape (B, 3, H, W) or (B, 1, H, W), got {tuple(images.shape)}"
        )
    if images.shape[1] == 1:
        return images
    wts = torch.tensor(_LUMA, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
    return (images * wts).sum(dim=1, keepdim=True)


def gradient_magnitude(grey: torch.Tensor, *, eps: float = 1e-12) -> torch.Tensor:
    """Central-difference gradient magnitude ``sqrt(gx^2 + gy^2 + eps) - sqrt(eps)``.

    Args:
        grey: (B, 1, H, W).
    Returns:
        (B, 1, H, W), in grey-levels per pixel (a 0 -> 1 step gives 0.5 on both sides).
    """
    p = F.pad(grey, (1, 1, 1, 1), mode="replicate")
    gx = 0.5 * (p[..., 1:-1, 2:] - p[..., 1:-1, :-2])
    gy = 0.5 * (p[..., 2:, 1:-1] - p[..., :-2, 1:-1])
    # eps keeps the square root differentiable at flat pixels.
    return torch.sqrt(gx * gx + gy * gy + eps) - math.sqrt(eps)

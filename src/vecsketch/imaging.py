"""Pixel images: the pixel-centre grid, luma and ink, Gaussian blur, gradient magnitude.

The one home of these building blocks; the losses, the initialisation, the metrics, the flow and
the atlas all import them from here.

- :func:`pixel_centres`: (H, W, 2) centres (x, y) = (j + 0.5, i + 0.5) of pixel (i, j);
  :func:`nearest_pixel`: the other way, the pixel that contains a point.
- :func:`luma` / :func:`ink`: grey value of RGB images (Rec. 709 weights) and ``1 - luma``.
- :func:`gaussian_kernel1d` / :func:`gaussian_blur`: separable Gaussian, edge-replicating borders.
- :func:`gradient_magnitude`: central-difference gradient magnitude of a grey image.

Images are ``(B, C, H, W)`` float tensors; every function keeps dtype and device and is
differentiable through plain autograd. This module imports nothing else of vecsketch but
:mod:`vecsketch._checks`, so any module can import it without an import cycle.
"""

from __future__ import annotations

import math
import operator

import torch
import torch.nn.functional as F

from vecsketch._checks import describe, require_float, require_tensor

__all__ = [
    "LUMA_WEIGHTS",
    "pixel_centres",
    "nearest_pixel",
    "luma",
    "ink",
    "gaussian_kernel1d",
    "gaussian_blur",
    "gradient_magnitude",
]

#: (R, G, B) weights of :func:`luma`: Rec. 709 as ``skimage.color.rgb2gray`` rounds them.
#: Why Rec. 709 and not Rec. 601 (OpenCV's ``cvtColor`` weights): the frames are sRGB, whose
#: primaries are Rec. 709's; the reference XDoG computes its grey image with ``rgb2gray``; and
#: OpenCV's flow, Canny and ECC only need both frames converted alike, not a particular weighting.
#: For grey strokes on white paper the two agree exactly (the weights sum to 1).
LUMA_WEIGHTS = (0.2125, 0.7154, 0.0721)


def pixel_centres(
    height: int, width: int, *, dtype: torch.dtype = torch.float32, device=None
) -> torch.Tensor:
    """Centres of the pixels of an image of ``height`` x ``width`` pixels.

    Returns:
        (H, W, 2) with ``[i, j] = (x, y) = (j + 0.5, i + 0.5)``: x right, y down, in pixels
        (pixel (i, j) covers x in [j, j + 1), y in [i, i + 1)).
    """
    for name, v in (("height", height), ("width", width)):
        try:  # ints, numpy and 0-d torch integers
            n = -1 if isinstance(v, bool) else operator.index(v)
        except TypeError:
            n = -1
        if n < 0:
            raise ValueError(f"{name} must be an int number of pixels >= 0, got {describe(v)}")
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device) + 0.5,
        torch.arange(width, dtype=dtype, device=device) + 0.5,
        indexing="ij",
    )
    return torch.stack((xs, ys), dim=-1)


def nearest_pixel(xy: torch.Tensor, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel (row, col) containing each point of ``xy`` (..., 2), and whether it is in the frame.

    Pixel (i, j) covers x in [j, j+1), y in [i, i+1). Returns ``(flat index (...,) long, inside
    (...,) bool)``; the index of a point outside the frame is clamped (use ``inside``).
    """
    col = torch.floor(xy[..., 0])
    row = torch.floor(xy[..., 1])
    inside = (col >= 0) & (col < width) & (row >= 0) & (row < height) & torch.isfinite(xy).all(-1)
    col = col.nan_to_num(0).clamp(0, width - 1).long()
    row = row.nan_to_num(0).clamp(0, height - 1).long()
    return row * width + col, inside


def _check_images(images: object) -> torch.Tensor:
    x = require_float("images", require_tensor("images", images))
    if x.dim() != 4 or x.shape[1] not in (1, 3):
        raise ValueError(f"images must have shape (B, 3, H, W) or (B, 1, H, W), got {describe(x)}")
    return x


def luma(images: torch.Tensor) -> torch.Tensor:
    """Grey value of RGB images, weighted by :data:`LUMA_WEIGHTS` (Rec. 709; see there why).

    Args:
        images: (B, 3, H, W) RGB, or (B, 1, H, W) already grey (returned as is), float.
    Returns:
        (B, 1, H, W), same dtype and device.
    """
    x = _check_images(images)
    if x.shape[1] == 1:
        return x
    w = torch.tensor(LUMA_WEIGHTS, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return (x * w).sum(dim=1, keepdim=True)


def ink(images: torch.Tensor) -> torch.Tensor:
    """Ink of a sketch on white paper: ``1 - luma`` (the losses' and the metrics' one ink).

    Computed as the weighted sum of ``1 - channel``, so white paper gives exactly 0. Not clamped:
    for images in [0, 1] it lies in [0, 1] anyway (to rounding), and a clamp would cut the
    gradient that the losses need at paper and full-ink pixels.

    Args:
        images: (B, 3, H, W) RGB or (B, 1, H, W) grey, float in [0, 1].
    Returns:
        (B, 1, H, W), same dtype and device: 0 on white paper, 1 on black ink.
    """
    x = _check_images(images)
    if x.shape[1] == 1:
        return 1.0 - x
    w = torch.tensor(LUMA_WEIGHTS, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return ((1.0 - x) * w).sum(dim=1, keepdim=True)


def gaussian_kernel1d(
    sigma: float, *, truncate: float = 4.0, dtype: torch.dtype, device: torch.device | str
) -> torch.Tensor:
    """Normalised sampled Gaussian of standard deviation ``sigma`` pixels.

    Returns a ``(2r + 1,)`` kernel with radius ``r = max(1, int(truncate * sigma + 0.5))``, the
    rule of ``scipy.ndimage.gaussian_filter`` (so results can be compared with it).
    """
    if not (_is_number(sigma) and math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a positive finite number, got {sigma!r}")
    if not (_is_number(truncate) and math.isfinite(truncate) and truncate > 0):
        raise ValueError(f"truncate must be a positive finite number of sigmas, got {truncate!r}")
    radius = max(int(truncate * float(sigma) + 0.5), 1)
    x = torch.arange(-radius, radius + 1, dtype=dtype, device=device)
    k = torch.exp(-0.5 * (x / float(sigma)) ** 2)
    return k / k.sum()


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def gaussian_blur(images: torch.Tensor, sigma: float, *, truncate: float = 4.0) -> torch.Tensor:
    """Blur every channel with a separable Gaussian; borders replicate the edge pixel.

    Args:
        images: (B, C, H, W) float32/float64.
        sigma: standard deviation in pixels, >= 0; 0 returns ``images`` itself (a Gaussian of
            zero width is the identity; the flicker metric's ``blur=0`` means no blur).
        truncate: kernel radius in standard deviations (scipy's default 4).
    Returns:
        (B, C, H, W), same dtype and device. Equals
        ``scipy.ndimage.gaussian_filter(x, (0, 0, sigma, sigma), mode="nearest",
        truncate=truncate)``; a constant image stays constant (to rounding: the kernel sums
        to 1 within an ulp or so).
    """
    require_tensor("images", images)
    require_float("images", images)
    if images.dim() != 4:
        raise ValueError(f"images must have shape (B, C, H, W), got {tuple(images.shape)}")
    if _is_number(sigma) and sigma == 0:
        return images
    b, c, h, w = images.shape
    k = gaussian_kernel1d(sigma, truncate=truncate, dtype=images.dtype, device=images.device)
    r = (k.numel() - 1) // 2
    x = images.reshape(b * c, 1, h, w)
    # Replicate padding works for any radius (reflect needs pad < size) and adds no false edges.
    x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1))
    x = F.conv2d(F.pad(x, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1))
    return x.reshape(b, c, h, w)


def gradient_magnitude(grey: torch.Tensor, *, eps: float = 1e-12) -> torch.Tensor:
    """Central-difference gradient magnitude ``sqrt(gx^2 + gy^2 + eps) - sqrt(eps)``.

    Args:
        grey: (B, 1, H, W).
    Returns:
        (B, 1, H, W), in grey-levels per pixel (a 0 -> 1 step gives 0.5 on both sides).
    """
    require_tensor("grey", grey)
    require_float("grey", grey)
    if grey.dim() != 4 or grey.shape[1] != 1:
        raise ValueError(f"grey must have shape (B, 1, H, W), got {tuple(grey.shape)}")
    p = F.pad(grey, (1, 1, 1, 1), mode="replicate")
    gx = 0.5 * (p[..., 1:-1, 2:] - p[..., 1:-1, :-2])
    gy = 0.5 * (p[..., 2:, 1:-1] - p[..., :-2, 1:-1])
    # eps keeps the square root differentiable at flat pixels.
    return torch.sqrt(gx * gx + gy * gy + eps) - math.sqrt(eps)

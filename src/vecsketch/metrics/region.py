"""Which pixels a metric looks at, and what counts as ink.

Every metric of :mod:`vecsketch.metrics` judges the sketch of the *foreground object*: strokes are
drawn on the object, and their ink spills a few pixels past its silhouette (stroke width plus the
rasterizer's 2.15 px prefilter), so the regions are the foreground masks grown by a disc of
``dilate`` pixels. Ink is ``1 - luma`` of the sketch frame (:func:`vecsketch.imaging.ink`, the
losses' ink too), so white paper is 0 and black ink 1 whatever the stroke colours.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from vecsketch._checks import describe, require_float, require_tensor

# Re-exported: the metrics' ink, blur and pixel lookup are the ones of vecsketch.imaging.
from vecsketch.imaging import gaussian_blur, ink, nearest_pixel

__all__ = [
    "DEFAULT_DILATE",
    "check_frames",
    "dilate_masks",
    "disc",
    "gaussian_blur",
    "ink",
    "nearest_pixel",
    "require_dilate",
]

#: Default mask dilation in pixels: a 2-3 px stroke centred on the outline reaches about
#: 1.5 px + 1.1 px (prefilter) past it; 4 px also covers small mask errors of real clips.
DEFAULT_DILATE = 4


def require_dilate(name: str, value: object) -> int:
    """A non-negative int number of pixels."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int number of pixels >= 0, got {describe(value)}")
    if value < 0:
        raise ValueError(f"{name} must be >= 0 pixels, got {value}")
    return value


def check_frames(name: str, frames: object, *, min_frames: int = 1) -> torch.Tensor:
    """Validate sketch/video frames: (T, 3, H, W) or (T, 1, H, W) float in [0, 1], finite."""
    x = require_float(name, require_tensor(name, frames))
    if x.dim() != 4 or x.shape[1] not in (1, 3) or x.shape[0] < min_frames:
        raise ValueError(
            f"{name} must have shape (T, 3, H, W) or (T, 1, H, W) with T >= {min_frames}, "
            f"got {describe(x)}"
        )
    if x.numel():
        lo, hi = (float(v) for v in x.detach().aminmax())
        if not (lo == lo and hi == hi) or lo < -1e-3 or hi > 1 + 1e-3:  # NaN fails both
            raise ValueError(
                f"{name} must be images with values in [0, 1], got values in [{lo:.6g}, {hi:.6g}]"
            )
    return x


def disc(radius: int, *, dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    """(2r+1, 2r+1) disc structuring element: offsets (dx, dy) with dx^2 + dy^2 <= r^2."""
    r = torch.arange(-radius, radius + 1, dtype=torch.float64)
    d2 = r[:, None] ** 2 + r[None, :] ** 2
    return (d2 <= radius * radius + 1e-9).to(dtype=dtype, device=device)


def dilate_masks(masks: torch.Tensor, radius: int) -> torch.Tensor:
    """Grow bool masks by a disc of ``radius`` pixels.

    Args:
        masks: (T, 1, H, W) bool.
        radius: pixels, >= 0 (0 returns ``masks`` unchanged).

    Returns:
        (T, 1, H, W) bool on the device of ``masks``: pixels within ``radius`` of a mask pixel
        (centre to centre, Euclidean).
    """
    require_tensor("masks", masks)
    if masks.dtype != torch.bool or masks.dim() != 4 or masks.shape[1] != 1:
        raise ValueError(f"masks must be a (T, 1, H, W) bool tensor, got {describe(masks)}")
    radius = require_dilate("radius", radius)
    if radius == 0:
        return masks
    k = disc(radius, device=masks.device)[None, None]
    # A convolution with the disc counts mask pixels under it; > 0.5 means at least one
    # (float32 sums of 0/1 are exact at these sizes).
    grown = F.conv2d(masks.float(), k, padding=radius)
    return grown > 0.5

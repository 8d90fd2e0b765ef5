"""CLIP's input normalisation.

The visual towers were trained on RGB images scaled to [0, 1] and then standardised per channel
with the statistics below, so every image must go through :func:`normalize` (after resizing or
cropping to the tower's ``input_resolution``) before it is fed to a tower.
"""

from __future__ import annotations

import torch

from .._checks import require_shape, require_tensor

#: Per-channel mean of CLIP's training images, in RGB order.
CLIP_MEAN: tuple[float, float, float] = (0.48145466, 0.4578275, 0.40821073)
#: Per-channel standard deviation of CLIP's training images, in RGB order.
CLIP_STD: tuple[float, float, float] = (0.26862954, 0.26130258, 0.27577711)

# Renderers and resamplers overshoot [0, 1] by rounding error; a larger excursion is almost
# always a 0-255 image or an image that was normalised twice.
_RANGE_SLACK = 1e-3


def normalize(images: torch.Tensor) -> torch.Tensor:
    """Standardise RGB images with CLIP's channel statistics.

    Args:
        images: ``(B, 3, H, W)`` float tensor, RGB channel order (not BGR), values in [0, 1].
            Any floating dtype and device; differentiable.

    Returns:
        ``(B, 3, H, W)`` tensor ``(images - CLIP_MEAN) / CLIP_STD`` with the dtype and device of
        ``images``.

    Raises:
        TypeError: ``images`` is not a floating-point tensor (e.g. uint8: divide by 255 first).
        ValueError: wrong shape, or values outside [0, 1] (beyond a 1e-3 rounding slack).

    Example:
        >>> import torch
        >>> from vecsketch.clip import normalize
        >>> normalize(torch.ones(2, 3, 224, 224)).shape
        torch.Size([2, 3, 224, 224])
    """
    require_tensor("images", images)
    if not images.is_floating_point():
        raise TypeError(
            f"images must be a floating-point tensor with values in [0, 1], got dtype "
            f"{images.dtype}; for 8-bit images use images.float() / 255"
        )
    require_shape("images", images, (None, 3, None, None), "(B, 3, H, W) RGB")
    if images.numel():
        lo_t, hi_t = images.detach().aminmax()  # detached: a check, not part of the graph
        lo, hi = float(lo_t), float(hi_t)
        if lo < -_RANGE_SLACK or hi > 1 + _RANGE_SLACK:
            raise ValueError(
                f"images must be RGB values in [0, 1], got values in [{lo:.6g}, {hi:.6g}] "
                "(divide 8-bit images by 255; do not normalise twice)"
            )
    mean = torch.tensor(CLIP_MEAN, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
    std = torch.tensor(CLIP_STD, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
    return (images - mean) / std

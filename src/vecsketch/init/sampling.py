"""Sampling stroke start points from a score map (CLIPasso's rule).

For scores ``s_ij >= 0`` (saliency x (1 - XDoG)) the probability of pixel (i, j) is::

    p_ij = exp(s_ij / tau) / sum_{s_kl > 0} exp(s_kl / tau)   if s_ij > 0,   else 0

(a softmax with temperature ``tau`` over the positive pixels only; zero-score pixels are never
drawn) and N pixels are drawn without replacement. Points are returned at pixel centres
``(j + 0.5, i + 0.5)`` (CLIPasso uses the pixel corner ``(j, i)``).
"""

from __future__ import annotations

import math

import torch

from vecsketch._checks import (
    require_finite,
    require_float,
    require_positive_int,
    require_shape,
    require_tensor,
)

__all__ = ["sample_points", "sampling_probabilities"]


def sampling_probabilities(prob_map: torch.Tensor, *, temperature: float = 0.3) -> torch.Tensor:
    """The per-pixel probability of the first draw (module docstring).

    Args:
        prob_map: (H, W) float scores >= 0.
    Returns:
        (H, W) summing to 1 (zero where ``prob_map`` is 0).
    """
    prob_map = require_float("prob_map", require_tensor("prob_map", prob_map))
    require_shape("prob_map", prob_map, (None, None), "(H, W)")
    require_finite("prob_map", prob_map)
    if bool((prob_map < 0).any()):
        raise ValueError(f"prob_map must be >= 0, got a minimum of {float(prob_map.min()):.4g}")
    if (
        isinstance(temperature, bool)
        or not isinstance(temperature, (int, float))
        or not (math.isfinite(temperature) and temperature > 0)
    ):
        raise ValueError(f"temperature must be a positive number, got {temperature!r}")
    pos = prob_map > 0
    if not bool(pos.any()):
        raise ValueError("prob_map has no positive pixel to sample from")
    logits = torch.where(pos, prob_map / temperature, torch.full_like(prob_map, -math.inf))
    return torch.softmax(logits.flatten(), 0).view_as(prob_map)


def sample_points(
    prob_map: torch.Tensor,
    n: int,
    *,
    temperature: float = 0.3,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Draw ``n`` distinct pixels with the softmax-of-scores probabilities (module docstring).

    Args:
        prob_map: (H, W) float scores >= 0 (e.g. saliency * (1 - xdog)); at least ``n``
            positive.
        n: number of points.
        temperature: softmax temperature (reference 0.3; lower = greedier).
        generator: a ``torch.Generator`` on ``prob_map``'s device.
    Returns:
        (n, 2) float, ``prob_map``'s dtype and device: (x, y) pixel centres, x right, y down.
    """
    require_positive_int("n", n)
    p = sampling_probabilities(prob_map, temperature=temperature)
    available = int((p > 0).sum())  # after the softmax: an underflowed pixel cannot be drawn
    if n > available:
        raise ValueError(
            f"n={n} points requested but prob_map has only {available} pixels of positive "
            "probability (points are drawn without replacement)"
        )
    idx = torch.multinomial(p.flatten(), n, replacement=False, generator=generator)
    w = prob_map.shape[1]
    x = (idx % w).to(prob_map.dtype) + 0.5
    y = torch.div(idx, w, rounding_mode="floor").to(prob_map.dtype) + 0.5
    return torch.stack([x, y], dim=-1)

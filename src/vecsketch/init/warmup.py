"""Warm-up: move the propagated strokes to their source strokes' atlas positions.

Minimises :class:`~vecsketch.losses.WarmupLoss` over the (T, N, 4, 2) points with Adam. The loss
is an L1, so Adam moves each coordinate by about the learning rate per step whatever the
distance; the learning rate therefore decays (cosine, to ``final_lr_fraction * lr``) so that the
points settle to sub-pixel precision instead of oscillating by ``lr`` around the optimum.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from vecsketch._checks import require_float, require_positive_int, require_shape, require_tensor
from vecsketch.losses.consistency import WarmupLoss

__all__ = ["warmup"]


def warmup(
    points: torch.Tensor,
    mapping: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    source_points: torch.Tensor,
    source_frames: torch.Tensor,
    *,
    steps: int = 300,
    lr: float = 1.0,
    final_lr_fraction: float = 0.01,
    progress: bool = True,
) -> torch.Tensor:
    """Warm the propagated strokes up through the atlas (module docstring).

    Args:
        points: (T, N, 4, 2) float, pixels: the initial copies (e.g. from ``cross_frame_init``).
        mapping: ``mapping(xy, t) -> uv`` (e.g. ``atlas.map_foreground``; freeze the atlas).
        source_points: (N, 4, 2) strokes in their source frames.
        source_frames: (N,) integer source frame indices.
        steps: Adam steps (reference 300).
        lr: initial Adam learning rate, in pixels per step.
        final_lr_fraction: the cosine schedule ends at ``lr * final_lr_fraction``.
        progress: show a tqdm progress bar.
    Returns:
        (T, N, 4, 2) warmed-up points, a new tensor without gradient history; stroke n's copy in
        its source frame ``source_frames[n]`` is left exactly as it was (only the propagated
        copies move).
    """
    points = require_float("points", require_tensor("points", points))
    require_shape("points", points, (None, None, 4, 2), "(T, N, 4, 2)")
    require_positive_int("steps", steps, minimum=0)
    for name, v in (("lr", lr), ("final_lr_fraction", final_lr_fraction)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive number, got {v!r}")
    loss_fn = WarmupLoss(mapping, source_points, source_frames)
    x = points.detach().clone().requires_grad_(True)
    if int(source_frames.max()) >= points.shape[0] or int(source_frames.min()) < 0:
        raise ValueError(
            f"source_frames must index the {points.shape[0]} frames of points, got values in "
            f"[{int(source_frames.min())}, {int(source_frames.max())}]"
        )
    # The source copies are the sampled strokes themselves: they must not move (their loss is
    # ~0, but an L1 gradient of rounding noise would still make Adam step them by ~lr).
    frozen = (
        source_frames.to(device=points.device, dtype=torch.long),
        torch.arange(points.shape[1], device=points.device),
    )
    opt = torch.optim.Adam([x], lr=lr)
    total = max(steps, 1)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt,
        lambda i: (
            final_lr_fraction
            + (1.0 - final_lr_fraction) * 0.5 * (1.0 + math.cos(math.pi * min(i, total) / total))
        ),
    )
    it = range(steps)
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(it, desc="warm-up", leave=False)
    for _ in it:
        opt.zero_grad(set_to_none=True)
        loss = loss_fn(points=x)
        loss.backward()
        assert x.grad is not None  # x requires grad: backward() filled it
        x.grad[frozen] = 0.0
        opt.step()
        sched.step()
    return x.detach()

"""Baselines for the benchmark, rendered like a sketch so that every metric applies.

:func:`canny_sketch` is the "Canny edges per frame" baseline: each frame's edges drawn
independently as 1-px black lines on white. It is faithful to the frame by construction (its
chamfer fidelity is 0 with the same Canny settings) and has no temporal model at all, so it marks
the flicker a method gets when it ignores coherence. :func:`hed_sketch` is the same with HED's
1-px contours (:func:`vecsketch.edges.hed_contours`) in place of Canny's edges.
"""

from __future__ import annotations

import torch

from vecsketch._checks import describe
from vecsketch.edges import HED, hed_contours
from vecsketch.metrics.fidelity import canny_edges
from vecsketch.metrics.region import DEFAULT_DILATE, dilate_masks, require_dilate
from vecsketch.video import Clip


def canny_sketch(
    clip: Clip,
    *,
    low: float = 100,
    high: float = 200,
    masked: bool = True,
    dilate: int = DEFAULT_DILATE,
    blur: float = 0.0,
) -> torch.Tensor:
    """Canny edges of every frame as black 1-px lines on white.

    Args:
        clip: the input :class:`~vecsketch.video.Clip`.
        low, high: Canny hysteresis thresholds on the 8-bit luma.
        masked: keep only edges inside the clip's masks grown by ``dilate`` pixels (the object's
            edges, like a sketch of the object); needs ``clip.masks``. False: all edges.
        dilate: mask growth in pixels (match the metrics' ``dilate`` so that fidelity is 0).
        blur: Gaussian sigma before Canny.

    Returns:
        (T, 3, H, W) in {0, 1}, dtype and device of ``clip.frames``: 0 (black) on edges.
    """
    if not isinstance(clip, Clip):
        raise TypeError(f"clip must be a vecsketch.video.Clip, got {describe(clip)}")
    if masked and clip.masks is None:
        raise ValueError("clip has no masks; pass masked=False to keep edges of the whole frame")
    masks = clip.masks if masked else torch.ones_like(clip.frames[:, :1], dtype=torch.bool)
    edges = canny_edges(clip.frames, canny=(low, high), masks=masks, dilate=dilate, blur=blur)
    white = 1.0 - edges.to(clip.frames.dtype)
    return white.expand(-1, 3, -1, -1).contiguous()


def hed_sketch(
    clip: Clip,
    *,
    threshold: float = 0.5,
    masked: bool = True,
    dilate: int = DEFAULT_DILATE,
    model: HED | None = None,
    path: str | None = None,
    batch: int = 4,
) -> torch.Tensor:
    """HED's 1-px contours of every frame as black lines on white (the "HED per frame" row).

    Args:
        clip: the input :class:`~vecsketch.video.Clip`.
        threshold: minimum edge probability after non-maximum suppression
            (:func:`vecsketch.edges.hed_contours`).
        masked: keep only contours inside the clip's masks grown by ``dilate`` pixels; needs
            ``clip.masks``. False: all contours.
        dilate: mask growth in pixels.
        model, path, batch: as for :func:`vecsketch.edges.hed_edges` (no weights:
            FileNotFoundError naming the install command).

    Returns:
        (T, 3, H, W) in {0, 1}, dtype and device of ``clip.frames``: 0 (black) on contours.
    """
    if not isinstance(clip, Clip):
        raise TypeError(f"clip must be a vecsketch.video.Clip, got {describe(clip)}")
    if masked and clip.masks is None:
        raise ValueError("clip has no masks; pass masked=False to keep contours of the whole frame")
    dilate = require_dilate("dilate", dilate)
    edges = hed_contours(clip.frames, threshold, model=model, path=path, batch=batch)
    if masked:
        edges = edges & dilate_masks(clip.masks, dilate)
    white = 1.0 - edges.to(clip.frames.dtype)
    return white.expand(-1, 3, -1, -1).contiguous()

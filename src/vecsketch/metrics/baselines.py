"""Baselines for the benchmark, rendered like a sketch so that every metric applies.

:func:`canny_sketch` is the "Canny edges per frame" baseline: each frame's edges drawn
independently as 1-px black lines on white. It is faithful to the frame by construction (its
chamfer fidelity is 0 with the same Canny settings) and has no temporal model at all, so it marks
the flicker a method gets when it ignores coherence. :func:`hed_sketch` is the same with HED's
1-px contours (:func:`vecsketch.edges.hed_contours`) in place of Canny's edges.

:func:`edge_sketch` draws any per-frame edge maps the same way, so that another detector plugs in
as a baseline row beside Canny.
"""

from __future__ import annotations

import torch

from vecsketch._checks import describe, require_tensor, same_device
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


def edge_sketch(
    edges: torch.Tensor,
    *,
    masks: torch.Tensor | None = None,
    dilate: int = DEFAULT_DILATE,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Per-frame edge maps drawn as a sketch: black ink on white, one frame per map.

    The hook for edge-detector baselines: ``canny_sketch(clip)`` equals
    ``edge_sketch(canny_edges(clip.frames), masks=clip.masks)``, and an HED contour map (or any
    detector's) goes in the same way.

    Args:
        edges: (T, 1, H, W) bool edge pixels, or float in [0, 1] (a soft map, drawn as ink of that
            strength).
        masks: (T, 1, H, W) bool; keep only edges inside the masks grown by ``dilate`` px (the
            object's edges, like a sketch of the object). None: every edge.
        dilate: mask growth in pixels.
        dtype: float dtype of the result (for bool edges; float edges keep theirs).

    Returns:
        (T, 3, H, W) in [0, 1] on the device of ``edges``: 1 - edge strength.
    """
    require_tensor("edges", edges)
    if edges.dim() != 4 or edges.shape[1] != 1:
        raise ValueError(f"edges must have shape (T, 1, H, W), got {describe(edges)}")
    if edges.dtype == torch.bool:
        strength = edges.to(dtype)
    elif edges.is_floating_point():
        strength = edges.detach()
        if strength.numel() and not bool(((strength >= 0) & (strength <= 1)).all()):
            raise ValueError("edges must be bool, or float with values in [0, 1]")
    else:
        raise TypeError(f"edges must be a bool or float tensor, got {describe(edges)}")
    if masks is not None:
        require_tensor("masks", masks)
        if masks.dtype != torch.bool or tuple(masks.shape) != tuple(edges.shape):
            raise ValueError(
                f"masks must be a {tuple(edges.shape)} bool tensor, got {describe(masks)}"
            )
        same_device("masks", masks, "edges", edges)
        strength = strength * dilate_masks(masks, dilate).to(strength.dtype)
    return (1.0 - strength).expand(-1, 3, -1, -1).contiguous()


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
        assert clip.masks is not None  # checked above
        edges = edges & dilate_masks(clip.masks, dilate)
    white = 1.0 - edges.to(clip.frames.dtype)
    return white.expand(-1, 3, -1, -1).contiguous()

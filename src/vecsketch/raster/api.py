"""Public entry point of the rasterizer."""

from __future__ import annotations

import torch

from vecsketch.raster.fast import RenderStrokesFunction
from vecsketch.raster.inputs import prepare_scene


def render_strokes(
    points: torch.Tensor,
    widths: torch.Tensor | float,
    colors: torch.Tensor | None = None,
    *,
    height: int,
    width: int,
    background: float | torch.Tensor = 1.0,
) -> torch.Tensor:
    """Render cubic Bézier strokes, differentiably, for a batch of frames in one call.

    Args:
        points: (B, N, 4, 2) or (N, 4, 2) float32/float64 control points in pixels; x right,
            y down; pixel (i, j) has its centre at (j + 0.5, i + 0.5).
        widths: (B, N), (N,) or a float: full stroke width in pixels (= SVG ``stroke-width``).
        colors: (B, N, 4), (N, 4) or None: straight RGBA in [0, 1]; None = opaque black.
        height, width: canvas size in pixels (>= 1).
        background: a float (grey level), (3,) RGB, (3, H, W) or (B, 3, H, W): what the strokes
            are composited over, in index order, with "over".
    Returns:
        (B, 3, H, W), or (3, H, W) for unbatched points; same dtype and device as ``points``.

    Strokes follow SVG's model (points within width/2 of the curve, round caps) prefiltered by a
    fixed 2.15-px kernel (docs/rasterizer.md). Differentiable w.r.t. points, widths, colors and a
    tensor background, through a hand-written backward; cost grows with the area the strokes
    touch, not with H x W x N.

    Example:
        >>> import torch
        >>> from vecsketch import render_strokes
        >>> pts = torch.tensor([[[8.0, 24.0], [16.0, 4.0], [24.0, 44.0], [40.0, 24.0]]])
        >>> img = render_strokes(pts, 3.0, height=48, width=48)
        >>> img.shape, float(img.min()) < 0.01, float(img[:, 0, 0].min()) == 1.0
        (torch.Size([3, 48, 48]), True, True)
    """
    scene = prepare_scene(points, widths, colors, height, width, background)
    if scene.num_strokes == 0:
        out = scene.background_image().clone()
    else:
        out = RenderStrokesFunction.apply(
            scene.points,
            scene.widths,
            scene.colors,
            scene.bg_color,
            scene.bg_image,
            scene.height,
            scene.width,
        )
    return out if scene.batched else out[0]

"""The executable specification of the rasterizer: dense, short, pure autograd.

Every pixel is tested against every stroke (no culling), the closest point comes from the robust
:func:`vecsketch.bezier.closest_point`, and autograd does the differentiation. It is slow and
memory-hungry by design; the tests compare :func:`vecsketch.render_strokes` against it.
"""

from __future__ import annotations

import torch

from vecsketch.bezier import closest_point
from vecsketch.raster.inputs import prepare_scene, require_canvas_fits
from vecsketch.raster.profile import coverage


def pixel_centers(height: int, width: int, dtype, device) -> torch.Tensor:
    """(H, W, 2) pixel centres (x, y) = (j + 0.5, i + 0.5)."""
    ys = torch.arange(height, dtype=dtype, device=device) + 0.5
    xs = torch.arange(width, dtype=dtype, device=device) + 0.5
    return torch.stack(torch.meshgrid(xs, ys, indexing="xy"), dim=-1)


def render_strokes_reference(
    points: torch.Tensor,
    widths: torch.Tensor | float,
    colors: torch.Tensor | None = None,
    *,
    height: int,
    width: int,
    background: float | torch.Tensor = 1.0,
) -> torch.Tensor:
    """Same inputs, outputs and maths as :func:`vecsketch.render_strokes`, computed densely.

    Memory is O(B x N x H x W); meant for tests and small scenes.
    """
    scene = prepare_scene(points, widths, colors, height, width, background)
    B, N = scene.batch, scene.num_strokes
    require_canvas_fits(B, height, width, scene.points.dtype, scene.points.device)
    P, w, c = scene.points, scene.widths, scene.colors
    img = scene.background_image()
    if N > 0:
        q = pixel_centers(height, width, P.dtype, P.device).reshape(1, 1, -1, 2)
        # (B, N, HW): distance of every pixel centre to every stroke's curve
        dist = closest_point(P.unsqueeze(2), q).distance
        alpha = coverage(dist, w.unsqueeze(-1)) * c[..., 3:4]
        alpha = alpha.reshape(B, N, 1, height, width)
        rgb = c[..., :3].reshape(B, N, 3, 1, 1)
        for n in range(N):  # "over", in index order
            img = img * (1.0 - alpha[:, n]) + rgb[:, n] * alpha[:, n]
    else:
        img = img.clone()
    return img if scene.batched else img[0]

"""Rasterizing fills: the region SVG fills for ``M p0 C p1 p2 p3`` (closed by the chord p3 -> p0).

Not differentiable (fills are an export-time application). The method:

1. **Polygonise** the cubic at equal parameter steps, with enough chords that the polygon is
   within ``flatness`` (0.02 px) of the curve: a chord over a parameter step h deviates from the
   curve by at most h^2/8 max|c''|, and max|c''| <= 6 max_i |P_i - 2 P_(i+1) + P_(i+2)|. The
   chord back to p0 closes it, as SVG closes a filled open path.
2. **Inside test** at each pixel centre (j + 0.5, i + 0.5): the winding number of the polygon
   (half-open crossing rule, so a vertex exactly on a scanline counts once); ``"nonzero"``:
   winding != 0, ``"evenodd"``: winding odd.
3. **Anti-aliasing by coverage from the distance to the outline**: with d the distance from the
   pixel centre to the nearest polygon edge, coverage = min(1, 0.5 + d) inside and
   max(0, 0.5 - d) outside. That is the exact area coverage of a 1-px box pixel cut by a
   straight axis-aligned edge, and close to it for any smooth edge, which is what resvg and
   browsers compute (analytic area coverage). It needs one sample per pixel instead of the 16+
   of supersampling, and it has no sampling noise; it overestimates slivers thinner than a pixel.

Only the bounding box of each polygon (plus a pixel) is evaluated, in chunks of bounded memory.
"""

from __future__ import annotations

import math

import torch

from vecsketch._checks import require_float, require_positive_int, require_tensor

__all__ = ["polygonize", "fill_coverage", "paint_fills"]

FLATNESS = 0.02  # px: the polygon's largest distance from the curve
_MAX_SEGMENTS = 2048
_CHUNK = 1 << 22  # pixel x edge pairs evaluated at once (~100 MB of float64 temporaries)


def _segments(p: torch.Tensor) -> int:
    """Chords needed for all curves p (B, 4, 2) to be within FLATNESS of their polygon."""
    if p.numel() == 0:
        return 1
    second = (p[:, :2] - 2 * p[:, 1:3] + p[:, 2:]).norm(dim=-1).max()
    bound = 6.0 * float(second)
    return int(min(_MAX_SEGMENTS, max(8, math.ceil(math.sqrt(bound / (8.0 * FLATNESS))))))


def polygonize(points: torch.Tensor, segments: int | None = None) -> torch.Tensor:
    """Points along cubics at equal parameter steps.

    Args:
        points: (..., 4, 2) control points.
        segments: chords per curve; default: enough for a 0.02-px flatness (8 to 2048).
    Returns:
        (..., segments + 1, 2) in the points' dtype; the first is p0 and the last p3.
    """
    require_float("points", require_tensor("points", points))
    if points.shape[-2:] != (4, 2):
        raise ValueError(f"points must have shape (..., 4, 2), got {tuple(points.shape)}")
    p = points.detach()
    if segments is None:
        segments = _segments(p.reshape(-1, 4, 2).double())
    segments = require_positive_int("segments", segments)
    t = torch.linspace(0.0, 1.0, segments + 1, dtype=p.dtype, device=p.device)[:, None]
    s = 1.0 - t
    basis = torch.cat([s**3, 3 * s * s * t, 3 * s * t * t, t**3], 1)  # (S+1, 4)
    return torch.einsum("sk,...kd->...sd", basis, p)


def _coverage_one(poly: torch.Tensor, height: int, width: int, rule: str) -> torch.Tensor:
    """Coverage (H, W) float64 of one closed polygon (M, 2) float64."""
    out = torch.zeros(height, width, dtype=torch.float64, device=poly.device)
    lo = poly.min(0).values
    hi = poly.max(0).values
    # Pixels whose centre is within 0.5 px of the box can have coverage > 0.
    j0, j1 = max(0, math.floor(float(lo[0]) - 1.0)), min(width, math.ceil(float(hi[0]) + 1.0))
    i0, i1 = max(0, math.floor(float(lo[1]) - 1.0)), min(height, math.ceil(float(hi[1]) + 1.0))
    if j0 >= j1 or i0 >= i1:
        return out
    a = poly
    b = torch.roll(poly, -1, 0)  # edge k: a[k] -> a[k+1], the last one is the closing chord
    ab = b - a
    len2 = (ab * ab).sum(-1).clamp_min(1e-300)
    xs = torch.arange(j0, j1, dtype=torch.float64, device=poly.device) + 0.5
    ys = torch.arange(i0, i1, dtype=torch.float64, device=poly.device) + 0.5
    rows_per_chunk = max(1, _CHUNK // max(1, (j1 - j0) * a.shape[0]))
    for r in range(0, len(ys), rows_per_chunk):
        py = ys[r : r + rows_per_chunk][:, None, None]  # (h, 1, 1)
        px = xs[None, :, None]  # (1, w, 1)
        # Winding number: edges crossing the horizontal line through the centre, to its right.
        up = (a[:, 1] <= py) & (b[:, 1] > py)
        down = (b[:, 1] <= py) & (a[:, 1] > py)
        dy = torch.where(ab[:, 1] == 0, torch.ones_like(ab[:, 1]), ab[:, 1])
        x_cross = a[:, 0] + (py - a[:, 1]) * ab[:, 0] / dy
        right = x_cross > px
        wind = ((up & right).to(torch.int64) - (down & right).to(torch.int64)).sum(-1)
        inside = (wind % 2 == 1) if rule == "evenodd" else (wind != 0)
        # Distance to the nearest edge.
        u = (((px - a[:, 0]) * ab[:, 0] + (py - a[:, 1]) * ab[:, 1]) / len2).clamp(0.0, 1.0)
        dist = torch.hypot(a[:, 0] + u * ab[:, 0] - px, a[:, 1] + u * ab[:, 1] - py).min(-1).values
        cov = torch.where(inside, (0.5 + dist).clamp(max=1.0), (0.5 - dist).clamp(min=0.0))
        out[i0 + r : i0 + r + cov.shape[0], j0:j1] = cov
    return out


def fill_coverage(
    points: torch.Tensor,
    *,
    height: int,
    width: int,
    rule: str = "evenodd",
    segments: int | None = None,
) -> torch.Tensor:
    """Anti-aliased coverage of the fill region of cubics (see the module docstring).

    Args:
        points: (B, 4, 2) or (4, 2) float control points in pixels (x right, y down).
        height, width: canvas size in pixels.
        rule: ``"evenodd"`` or ``"nonzero"`` (SVG ``fill-rule``).
        segments: chords per curve (default: 0.02-px flatness).
    Returns:
        (B, H, W) or (H, W) coverage in [0, 1], in the points' dtype and device.
    """
    require_float("points", require_tensor("points", points))
    if points.dim() not in (2, 3) or points.shape[-2:] != (4, 2):
        raise ValueError(f"points must have shape (B, 4, 2) or (4, 2), got {tuple(points.shape)}")
    if rule not in ("evenodd", "nonzero"):
        raise ValueError(f"rule must be 'evenodd' or 'nonzero', got {rule!r}")
    height = require_positive_int("height", height)
    width = require_positive_int("width", width)
    batched = points.dim() == 3
    p = points.detach().double().reshape(-1, 4, 2)
    if not bool(torch.isfinite(p).all()):
        raise ValueError("points must be finite")
    poly = polygonize(p, segments)
    cov = (
        torch.stack([_coverage_one(q, height, width, rule) for q in poly])
        if len(p)
        else (torch.zeros(0, height, width, dtype=torch.float64, device=p.device))
    )
    cov = cov.to(points.dtype)
    return cov if batched else cov[0]


def paint_fills(
    image: torch.Tensor,
    points: torch.Tensor,
    color: torch.Tensor,
    *,
    rule: str = "evenodd",
) -> torch.Tensor:
    """Composite one fill per image over it with "over" (straight alpha), as SVG paints a fill.

    Args:
        image: (B, 3, H, W) float in [0, 1], what lies below.
        points: (B, 4, 2) the filled cubic in each image.
        color: (4,) straight RGBA of the fill.
        rule: SVG ``fill-rule``.
    Returns:
        (B, 3, H, W) new images (``image`` is not modified).
    """
    B, _, H, W = image.shape
    cov = fill_coverage(points.to(image.dtype), height=H, width=W, rule=rule)  # (B, H, W)
    alpha = (cov * color[3].to(image.dtype))[:, None]
    return image * (1.0 - alpha) + color[:3].to(image.dtype).view(1, 3, 1, 1) * alpha

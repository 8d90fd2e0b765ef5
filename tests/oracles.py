"""Independent ground truth used by several test files (not part of the package)."""

from __future__ import annotations

import math

import torch


def bernstein_eval(points: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """c(t) straight from the Bernstein definition (no power basis): (..., 4, 2), (...,) -> (..., 2)."""
    t = t[..., None]
    s = 1 - t
    p0, p1, p2, p3 = points.unbind(-2)
    return s**3 * p0 + 3 * s * s * t * p1 + 3 * s * t * t * p2 + t**3 * p3


def dense_closest_distance(
    points: torch.Tensor, query: torch.Tensor, samples: int = 4000
) -> torch.Tensor:
    """Oracle: dense sampling, then golden-section refinement around the best sample, float64.

    points (Q, 4, 2), query (Q, 2) -> (Q,) distances.
    """
    points, query = points.double(), query.double()
    t = torch.linspace(0, 1, samples + 1, dtype=torch.float64)
    pts = bernstein_eval(points[:, None], t[None, :])  # (Q, S, 2)
    d = ((pts - query[:, None, :]) ** 2).sum(-1)
    i = d.argmin(-1)
    lo = (i - 1).clamp_min(0).double() / samples
    hi = (i + 1).clamp_max(samples).double() / samples

    def f(tv):
        return ((bernstein_eval(points, tv) - query) ** 2).sum(-1)

    gr = (math.sqrt(5.0) - 1.0) / 2.0
    for _ in range(60):
        m1 = hi - gr * (hi - lo)
        m2 = lo + gr * (hi - lo)
        left = f(m1) < f(m2)
        hi = torch.where(left, m2, hi)
        lo = torch.where(left, lo, m1)
    return torch.minimum(f(0.5 * (lo + hi)), d.min(-1).values).sqrt()


def polyline_length(points: torch.Tensor, samples: int = 200_000) -> torch.Tensor:
    """Length of a fine polyline through the curve: (4, 2) -> scalar (float64)."""
    t = torch.linspace(0, 1, samples + 1, dtype=torch.float64)
    pts = bernstein_eval(points.double()[None], t)
    return (pts[1:] - pts[:-1]).norm(dim=-1).sum()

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


def far_curve_distance(
    points: torch.Tensor,
    query: torch.Tensor,
    reach: float,
    box: tuple[float, float, float, float],
    tol: float = 1e-7,
) -> torch.Tensor:
    """Oracle for curves whose control points may lie as far as float64 allows: dense float64
    sampling, no subdivision of control points.

    points (4, 2), query (Q, 2) -> (Q,) distances, exact (to ``tol``) for the queries within
    ``reach`` of the curve (farther ones get some distance above ``reach``). ``box`` =
    (xmin, ymin, xmax, ymax) holds the queries. Each half of the curve is evaluated from its own
    end (the second half on the reversed curve), so parameters near an end, where a curve with a
    control point at 1e30 has its part near the canvas, keep full precision; the parameters are
    a uniform grid and a geometric one down to 1e-305. A chord [c(a), c(b)] is within
    (b - a)^2 / 8 * max|c''| of the curve between (the error of linear interpolation); chords
    that may pass within reach of the box are cut in 16 until that bound is below ``tol``.
    """
    points, query = points.double(), query.double()
    grid = torch.cat(
        (
            torch.logspace(-305, math.log10(0.5), 6000, dtype=torch.float64),
            torch.linspace(0.0, 0.5, 2001, dtype=torch.float64),
        )
    ).unique()  # sorted
    lo = torch.tensor(box[:2], dtype=torch.float64) - reach
    hi = torch.tensor(box[2:], dtype=torch.float64) + reach
    chords = []
    for half in (points, points.flip(0)):
        d2 = 6.0 * (half[2:] - 2 * half[1:-1] + half[:-2])  # c''(t) = (1 - t) d2[0] + t d2[1]

        def curv(t, d2=d2):
            c2 = (1 - t)[:, None] * d2[0] + t[:, None] * d2[1]
            return torch.hypot(c2[:, 0], c2[:, 1])

        a, b = grid[:-1], grid[1:]
        for _ in range(80):
            pa, pb = bernstein_eval(half, a), bernstein_eval(half, b)
            bulge = (b - a) ** 2 / 8.0 * torch.maximum(curv(a), curv(b))
            near = (
                (torch.minimum(pa, pb) - bulge[:, None] <= hi).all(-1)
                & (torch.maximum(pa, pb) + bulge[:, None] >= lo).all(-1)
            )
            done = near & (bulge <= tol)
            chords.append(torch.stack((pa[done], pb[done]), 1))
            cut = near & (bulge > tol)
            if not bool(cut.any()):
                break
            k = torch.arange(17, dtype=torch.float64) / 16
            a0, a1 = a[cut], b[cut]
            t = a0[:, None] + (a1 - a0)[:, None] * k  # (C, 17)
            a, b = t[:, :-1].reshape(-1), t[:, 1:].reshape(-1)
            if bool((b <= a).any()):
                raise ValueError("far_curve_distance: float64 cannot resolve this curve")
        else:
            raise ValueError("far_curve_distance: refinement did not converge")
    seg = torch.cat(chords)  # (K, 2, 2)
    best = torch.full((query.shape[0],), math.inf, dtype=torch.float64)
    qx, qy = query[:, None, 0], query[:, None, 1]
    for i in range(0, seg.shape[0], 8192):  # components, not (..., 2) sums: much faster
        x0, y0 = seg[i : i + 8192, 0, 0], seg[i : i + 8192, 0, 1]
        ex, ey = seg[i : i + 8192, 1, 0] - x0, seg[i : i + 8192, 1, 1] - y0
        ee = ex * ex + ey * ey
        rx, ry = qx - x0, qy - y0
        u = ((rx * ex + ry * ey) / torch.where(ee > 0, ee, torch.ones_like(ee))).clamp_(0, 1)
        best = torch.minimum(best, torch.hypot(rx - u * ex, ry - u * ey).amin(-1))
    return best

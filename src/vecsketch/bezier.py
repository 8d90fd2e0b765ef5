"""Cubic Bézier geometry, batched: evaluation, derivatives, bounds, length, splitting, closest point.

Conventions: a curve is ``points: (..., 4, 2)``, control points P0..P3 in pixels (x right, y down),
and ``c(t) = sum_k B_k(t) P_k`` with the Bernstein basis ``B_k(t) = C(3, k) t^k (1 - t)^(3 - k)``,
``t`` in [0, 1]. Every function broadcasts over the leading dimensions and is differentiable with
respect to the control points (and the query point where there is one) through plain autograd.

The closest point (:func:`closest_point`) is the piece the rasterizer's gradients rest on, so it is
built to be robust rather than fast: dense sampling, every bracketed root of the distance's
derivative refined by safeguarded Newton iterations in float64, and the best of all candidates
(endpoints and samples included) kept. It never does worse than its own sampling. A curve whose
control points lie far from the query compared with its distance (a control point at 1e30 px, the
rest on a canvas) is first subdivided around the query, so that the search only ever sees a piece
of the query's scale (see :data:`RESOLVE`).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from vecsketch._checks import require_float, require_tensor

__all__ = [
    "bernstein",
    "bernstein_derivative",
    "power_coefficients",
    "evaluate",
    "derivative",
    "bounding_box",
    "arc_length",
    "split",
    "subcurve",
    "ClosestPoint",
    "closest_point",
]

#: :func:`closest_point` searches a curve (or a piece of it) whole when its control points lie
#: within ``RESOLVE * max(1 px, gap)`` of the query, ``gap`` being the distance from the query to
#: the control points' box (a lower bound of the curve's distance); a curve reaching farther is
#: first halved around the query until every piece that can hold the closest point is that
#: compact. Why: on a whole curve with a control point at 1e30 px, float64 holds neither its
#: power-basis coefficients (absolute error ~1e14 px) nor the parameters of its part near the
#: query (t within 1e-15 of an end, where t has steps of 1e-16, ~2 px of curve); de Casteljau
#: halving is exact to rounding relative to each piece's own coordinates. 2^12 px keeps every
#: curve of an ordinary canvas on the unsplit path (its results unchanged) while bounding the
#: power basis' rounding by ~1e-12 px.
RESOLVE = 2.0**12
#: Most halvings around one query: enough to bring a piece spanning the whole float64 range down
#: to a query's scale (each halving about halves a piece near the query).
MAX_SPLIT_DEPTH = 1100


def _check_curves(points: torch.Tensor, name: str = "points") -> torch.Tensor:
    require_tensor(name, points)
    require_float(name, points)
    if points.dim() < 2 or points.shape[-2:] != (4, 2):
        raise ValueError(f"{name} must have shape (..., 4, 2), got {tuple(points.shape)}")
    return points


def bernstein(t: torch.Tensor) -> torch.Tensor:
    """Cubic Bernstein basis.

    Args:
        t: (...) parameters.
    Returns:
        (..., 4) values ``B_0(t) .. B_3(t)``; they sum to 1.
    """
    s = 1.0 - t
    return torch.stack((s * s * s, 3.0 * t * s * s, 3.0 * t * t * s, t * t * t), dim=-1)


def bernstein_derivative(t: torch.Tensor) -> torch.Tensor:
    """Derivative of the cubic Bernstein basis: (...) -> (..., 4), ``dB_k/dt``."""
    s = 1.0 - t
    return torch.stack(
        (-3.0 * s * s, 3.0 * s * (s - 2.0 * t), 3.0 * t * (2.0 * s - t), 3.0 * t * t), -1
    )


def power_coefficients(points: torch.Tensor) -> torch.Tensor:
    """Power-basis coefficients of the curve.

    Args:
        points: (..., 4, 2) control points.
    Returns:
        (..., 4, 2) rows ``(a, b, c, d)`` with ``c(t) = a t^3 + b t^2 + c t + d``.
    """
    _check_curves(points)
    # Elementwise, in the compiled kernels' order: a matrix product (einsum) rounds differently
    # with the batch size, and a frame must render the same alone as in a batch.
    p0, p1, p2, p3 = points.unbind(-2)
    a = -p0 + 3.0 * p1 - 3.0 * p2 + p3
    b = 3.0 * p0 - 6.0 * p1 + 3.0 * p2
    c = 3.0 * (p1 - p0)
    return torch.stack((a, b, c, p0), dim=-2)


def evaluate(points: torch.Tensor, t: torch.Tensor | float) -> torch.Tensor:
    """Points on the curves.

    Args:
        points: (..., 4, 2) control points.
        t: (..., K) parameters (leading dims broadcast with ``points``'), or a float.
    Returns:
        (..., K, 2) curve points ``c(t)`` (``(..., 2)`` if ``t`` is a float).

    Example:
        >>> import torch
        >>> from vecsketch.bezier import evaluate
        >>> line = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
        >>> evaluate(line, torch.tensor([0.5]))
        tensor([[1.5000, 0.0000]])
    """
    _check_curves(points)
    scalar = not isinstance(t, torch.Tensor)
    t = torch.as_tensor(t, dtype=points.dtype, device=points.device)
    if scalar:
        t = t.reshape(1)
    out = torch.einsum("...kj,...jc->...kc", bernstein(t), points)
    return out[..., 0, :] if scalar else out


def derivative(points: torch.Tensor, t: torch.Tensor | float, order: int = 1) -> torch.Tensor:
    """Derivatives ``d^order c / dt^order`` of the curves (order 0..3); shapes as :func:`evaluate`."""
    _check_curves(points)
    if order not in (0, 1, 2, 3):
        raise ValueError(f"order must be 0, 1, 2 or 3, got {order!r}")
    if order == 0:
        return evaluate(points, t)
    scalar = not isinstance(t, torch.Tensor)
    t = torch.as_tensor(t, dtype=points.dtype, device=points.device)
    if scalar:
        t = t.reshape(1)
    coef = power_coefficients(points)  # (..., 4, 2): a, b, c, d
    a, b, c = coef[..., 0:1, :], coef[..., 1:2, :], coef[..., 2:3, :]
    tt = t.unsqueeze(-1)
    if order == 1:
        out = (3.0 * a * tt + 2.0 * b) * tt + c
    elif order == 2:
        out = 6.0 * a * tt + 2.0 * b
    else:
        out = (6.0 * a).expand(*torch.broadcast_shapes(a.shape[:-2], t.shape[:-1]), t.shape[-1], 2)
    return out[..., 0, :] if scalar else out


def bounding_box(points: torch.Tensor) -> torch.Tensor:
    """Tight axis-aligned bounding boxes (from the roots of the derivative, not the hull).

    Args:
        points: (..., 4, 2) control points.
    Returns:
        (..., 2, 2): ``[..., 0, :]`` = (xmin, ymin), ``[..., 1, :]`` = (xmax, ymax).
        Differentiable (the extremal parameters are held fixed, which is exact).

    Example:
        >>> import torch
        >>> from vecsketch.bezier import bounding_box
        >>> bounding_box(torch.tensor([[0.0, 0], [0, 4], [4, 4], [4, 0]]))
        tensor([[0., 0.],
                [4., 3.]])
    """
    _check_curves(points)
    with torch.no_grad():
        coef = power_coefficients(points.double())
        a, b, c = (
            3.0 * coef[..., 0, :],
            2.0 * coef[..., 1, :],
            coef[..., 2, :],
        )  # c'(t) = a t^2+b t+c
        disc = b * b - 4.0 * a * c
        sq = torch.sqrt(disc.clamp_min(0.0))
        # Stable quadratic roots; a ~ 0 falls back to the linear root -c/b.
        qv = -0.5 * (b + torch.where(b >= 0, sq, -sq))
        quad = a.abs() > 1e-12 * (b.abs() + c.abs() + 1e-300)
        r1 = torch.where(
            quad,
            qv / torch.where(quad, a, torch.ones_like(a)),
            -c / torch.where(b.abs() > 0, b, torch.ones_like(b)),
        )
        r2 = torch.where(quad, c / torch.where(qv.abs() > 0, qv, torch.ones_like(qv)), r1)
        cand = torch.stack((torch.zeros_like(r1), torch.ones_like(r1), r1, r2), dim=-1)  # (...,2,4)
        valid = torch.isfinite(cand) & (cand >= 0.0) & (cand <= 1.0)
        valid[..., 2:] &= (disc >= 0).unsqueeze(-1)
        cand = torch.where(valid, cand, torch.zeros_like(cand)).to(points.dtype)
    # Evaluate coordinate k of the curve at its own candidate parameters.
    basis = bernstein(cand)  # (..., 2, 4, 4): coord, candidate, control point
    vals = torch.einsum("...ckj,...jc->...ck", basis, points)  # (..., 2, 4)
    big = torch.finfo(points.dtype).max
    lo = torch.where(valid, vals, torch.full_like(vals, big)).amin(-1)
    hi = torch.where(valid, vals, torch.full_like(vals, -big)).amax(-1)
    return torch.stack((lo, hi), dim=-2)


def _gauss_legendre(order: int, dtype: torch.dtype, device: torch.device):
    import numpy as np

    x, w = np.polynomial.legendre.leggauss(order)
    return (
        torch.as_tensor((x + 1.0) / 2.0, dtype=dtype, device=device),
        torch.as_tensor(w / 2.0, dtype=dtype, device=device),
    )


def arc_length(
    points: torch.Tensor, t0: float = 0.0, t1: float = 1.0, *, segments: int = 16, order: int = 8
) -> torch.Tensor:
    """Arc length of the curves between ``t0`` and ``t1``, differentiable.

    Composite Gauss-Legendre quadrature of ``|c'(t)|`` on ``segments`` equal sub-intervals with
    ``order`` nodes each; the defaults are exact to ~1e-10 relative on smooth curves (a cusp,
    where ``|c'|`` has a kink, converges more slowly: raise ``segments``).

    Args:
        points: (..., 4, 2) control points.
    Returns:
        (...) lengths in pixels.
    """
    _check_curves(points)
    if segments < 1 or order < 1:
        raise ValueError(f"segments and order must be >= 1, got {segments}, {order}")
    x, w = _gauss_legendre(order, points.dtype, points.device)
    edges = torch.linspace(t0, t1, segments + 1, dtype=points.dtype, device=points.device)
    h = edges[1:] - edges[:-1]
    t = (edges[:-1, None] + h[:, None] * x[None, :]).reshape(-1)
    weights = (h[:, None] * w[None, :]).reshape(-1)
    d = derivative(points, t.expand(*points.shape[:-2], t.numel()))
    speed = torch.sqrt((d * d).sum(-1) + torch.finfo(points.dtype).tiny)
    return (speed * weights).sum(-1)


def split(points: torch.Tensor, t: torch.Tensor | float = 0.5) -> tuple[torch.Tensor, torch.Tensor]:
    """De Casteljau split at ``t``.

    Args:
        points: (..., 4, 2) control points.
        t: (...) or float split parameter.
    Returns:
        ``(left, right)``, each (..., 4, 2): the pieces over [0, t] and [t, 1].
    """
    _check_curves(points)
    t = torch.as_tensor(t, dtype=points.dtype, device=points.device)[..., None, None]
    p0, p1, p2, p3 = points.unbind(-2)
    p0, p1, p2, p3 = (p.unsqueeze(-2) for p in (p0, p1, p2, p3))
    p01, p12, p23 = torch.lerp(p0, p1, t), torch.lerp(p1, p2, t), torch.lerp(p2, p3, t)
    p012, p123 = torch.lerp(p01, p12, t), torch.lerp(p12, p23, t)
    mid = torch.lerp(p012, p123, t)
    left = torch.cat(torch.broadcast_tensors(p0, p01, p012, mid), dim=-2)
    right = torch.cat(torch.broadcast_tensors(mid, p123, p23, p3), dim=-2)
    return left, right


def subcurve(
    points: torch.Tensor, t0: torch.Tensor | float, t1: torch.Tensor | float
) -> torch.Tensor:
    """Control points of the piece of each curve over ``[t0, t1]``, reparametrised to [0, 1].

    Args:
        points: (..., 4, 2); t0, t1: (...) or floats.
    Returns:
        (..., 4, 2).
    """
    _check_curves(points)
    t0 = torch.as_tensor(t0, dtype=points.dtype, device=points.device)
    t1 = torch.as_tensor(t1, dtype=points.dtype, device=points.device)
    # Blossom: the piece's control points are c evaluated at (t0,t0,t0), (t0,t0,t1), (t0,t1,t1),
    # (t1,t1,t1); computed via the power basis for a closed form.
    coef = power_coefficients(points)
    a, b, c, d = coef.unbind(-2)
    t0e, h = t0[..., None], (t1 - t0)[..., None]
    la = a * h**3
    lb = (3.0 * a * t0e + b) * h**2
    lc = ((3.0 * a * t0e + 2.0 * b) * t0e + c) * h
    ld = ((a * t0e + b) * t0e + c) * t0e + d
    q0 = ld
    q1 = ld + lc / 3.0
    q2 = ld + (2.0 * lc + lb) / 3.0
    q3 = la + lb + lc + ld
    return torch.stack((q0, q1, q2, q3), dim=-2)


class ClosestPoint(NamedTuple):
    """Result of :func:`closest_point`: ``t`` (...), ``point`` (..., 2), ``distance`` (...)."""

    t: torch.Tensor
    point: torch.Tensor
    distance: torch.Tensor


def _refine(coef, lo, hi, t, iters):
    """Safeguarded Newton on g(t) = (c(t) - q) . c'(t) inside [lo, hi] (all float64).

    The bracket shrinks toward where the derivative changes sign from - to +, so from a bracket
    with g(lo) < 0 < g(hi) it converges to a local minimum of the distance; a Newton step that
    leaves the bracket, or meets non-positive curvature, is replaced by bisection.
    """
    a, b, c, d = (x.unsqueeze(-2) for x in coef.unbind(-2))  # (..., 1, 2) each -> broadcast over K
    for _ in range(iters):
        tt = t.unsqueeze(-1)
        pos = ((a * tt + b) * tt + c) * tt + d
        vel = (3.0 * a * tt + 2.0 * b) * tt + c
        acc = 6.0 * a * tt + 2.0 * b
        g = (pos * vel).sum(-1)
        h = (vel * vel).sum(-1) + (pos * acc).sum(-1)
        hi = torch.where(g > 0, t, hi)
        lo = torch.where(g <= 0, t, lo)
        newton = t - g / torch.where(h > 0, h, torch.ones_like(h))
        ok = (h > 0) & (newton > lo) & (newton < hi)
        t = torch.where(ok, newton, 0.5 * (lo + hi))
    return t


def _closest_t(points64: torch.Tensor, query64: torch.Tensor, samples: int, iters: int):
    """Parameters of the closest points; points (Q, 4, 2), query (Q, 2), float64, no grad."""
    coef = power_coefficients(points64 - query64[:, None, :])  # translate: the query is the origin
    grid = torch.linspace(0.0, 1.0, samples + 1, dtype=torch.float64, device=points64.device)
    a, b, c, d = (x.unsqueeze(-2) for x in coef.unbind(-2))  # (Q, 1, 2)
    tt = grid[None, :, None]
    pos = ((a * tt + b) * tt + c) * tt + d  # (Q, S+1, 2)
    vel = (3.0 * a * tt + 2.0 * b) * tt + c
    f = (pos * pos).sum(-1)  # squared distance at the samples
    g = (pos * vel).sum(-1)  # half its derivative
    step = 1.0 / samples
    # Brackets of local minima: g goes from negative to non-negative across a grid interval.
    sign_change = (g[:, :-1] < 0) & (g[:, 1:] >= 0)
    score = torch.where(sign_change, torch.minimum(f[:, :-1], f[:, 1:]), torch.inf)
    k = min(4, samples)
    best_score, best_idx = score.topk(k, dim=-1, largest=False)
    lo = grid[best_idx]
    hi = lo + step
    valid = torch.isfinite(best_score)
    # Also the neighbourhood of the best sample, whatever the signs say (a double root of g
    # without a sign change on the grid).
    i_min = f.argmin(-1, keepdim=True)
    lo = torch.cat((lo, (grid[i_min] - step).clamp_min(0.0)), -1)
    hi = torch.cat((hi, (grid[i_min] + step).clamp_max(1.0)), -1)
    valid = torch.cat((valid, torch.ones_like(i_min, dtype=torch.bool)), -1)
    t = _refine(coef, lo, hi, 0.5 * (lo + hi), iters)
    tt = t.unsqueeze(-1)
    pos = ((a * tt + b) * tt + c) * tt + d
    fr = torch.where(valid, (pos * pos).sum(-1), torch.inf)
    # Best of: refined candidates, and every sample (endpoints included).
    fr_best, j = fr.min(-1)
    t_ref = t.gather(-1, j[:, None])[:, 0]
    fs_best, i = f.min(-1)
    use_ref = fr_best <= fs_best
    return torch.where(use_ref, t_ref, grid[i])


def _box_gap(ctrl: torch.Tensor) -> torch.Tensor:
    """Distance from the origin to the control box of (M, 4, 2) pieces (0 inside it): a lower
    bound of the distance to the piece, which lies in its control hull. Overflow-free."""
    gap = torch.maximum(ctrl.amin(1), -ctrl.amax(1)).clamp_min(0.0)  # per axis
    return torch.hypot(gap[:, 0], gap[:, 1])


def _needs_subdivision(ctrl: torch.Tensor, gap: torch.Tensor) -> torch.Tensor:
    """(M,) pieces (relative to their query) that reach beyond ``RESOLVE * max(1, gap)``."""
    return ctrl.abs().amax(dim=(1, 2)) > RESOLVE * gap.clamp_min(1.0)


def _halve(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """De Casteljau halving of (M, 4, C) control points (C coordinates, or C weights of the
    original control points: the split is linear). Midpoints as a/2 + b/2, which never
    overflows and has no cancellation for weights (all >= 0)."""
    m1 = torch.add(x[:, :-1] * 0.5, x[:, 1:], alpha=0.5)
    m2 = torch.add(m1[:, :-1] * 0.5, m1[:, 1:], alpha=0.5)
    m3 = torch.add(m2[:, :1] * 0.5, m2[:, 1:], alpha=0.5)
    left = torch.cat((x[:, :1], m1[:, :1], m2[:, :1], m3), 1)
    right = torch.cat((m3, m2[:, 1:], m1[:, 2:], x[:, 3:]), 1)
    return left, right


def _closest_subdivided(rel: torch.Tensor, samples: int, iters: int):
    """Closest points of far-reaching curves, by branch and bound on de Casteljau halves.

    Args:
        rel: (Q, 4, 2) float64 control points relative to their query (the query is the origin).
    Returns:
        ``t`` (Q,) the parameters; ``weights`` (Q, 4) the Bernstein weights of the original
        control points at the closest point, computed through the pieces (to full relative
        precision, where ``bernstein(t)`` would lose the (1 - t) of a t within 1e-15 of 1);
        ``offset`` (Q, 2) the closest point minus the query, evaluated on its piece.

    Every piece whose box is farther than the nearest end point seen so far (the curve passes
    through its pieces' end points) is dropped: it cannot hold the closest point. The others
    are halved until compact (:data:`RESOLVE`), then searched by :func:`_closest_t` in their own
    parameter, and the best piece wins (ties: the first, so the result is deterministic).
    """
    Q, device = rel.shape[0], rel.device
    owner = torch.arange(Q, device=device)
    ctrl = rel
    basis = torch.eye(4, dtype=rel.dtype, device=device).expand(Q, 4, 4)
    t0 = torch.zeros(Q, dtype=rel.dtype, device=device)
    dt = torch.ones_like(t0)
    upper = torch.minimum(_norm2(ctrl[:, 0]), _norm2(ctrl[:, 3]))
    leaves: list[tuple[torch.Tensor, ...]] = []
    for depth in range(MAX_SPLIT_DEPTH + 1):
        gap = _box_gap(ctrl)
        alive = gap <= upper.index_select(0, owner)
        split = alive & _needs_subdivision(ctrl, gap)
        if depth == MAX_SPLIT_DEPTH:  # not reached with finite coordinates
            split = torch.zeros_like(split)
        keep = (alive & ~split).nonzero().view(-1)
        leaves.append(tuple(x.index_select(0, keep) for x in (owner, t0, dt, ctrl, basis, gap)))
        idx = split.nonzero().view(-1)
        if idx.numel() == 0:
            break
        owner, t0, dt = (x.index_select(0, idx) for x in (owner, t0, dt))
        left, right = _halve(ctrl.index_select(0, idx))
        bl, br = _halve(basis.index_select(0, idx))
        ctrl, basis = torch.cat((left, right)), torch.cat((bl, br))
        dt = 0.5 * dt
        owner, t0, dt = torch.cat((owner, owner)), torch.cat((t0, t0 + dt)), torch.cat((dt, dt))
        ends = torch.minimum(_norm2(ctrl[:, 0]), _norm2(ctrl[:, 3]))
        upper = upper.scatter_reduce(0, owner, ends, "amin")
    owner, t0, dt, ctrl, basis, gap = (torch.cat(x) for x in zip(*leaves, strict=True))
    keep = (gap <= upper.index_select(0, owner)).nonzero().view(-1)
    owner, t0, dt, ctrl, basis = (x.index_select(0, keep) for x in (owner, t0, dt, ctrl, basis))
    s = _closest_t(ctrl, torch.zeros_like(ctrl[:, 0]), samples, iters)
    b = bernstein(s)  # (L, 4)
    offset = torch.einsum("lj,ljc->lc", b, ctrl)
    dist = _norm2(offset)
    # the best piece of each query, the first one among equals
    best = torch.full((Q,), torch.inf, dtype=rel.dtype, device=device)
    best = best.scatter_reduce(0, owner, dist, "amin")
    order = torch.arange(owner.shape[0], device=device)
    first = torch.where(dist == best.index_select(0, owner), order, owner.shape[0])
    pick = torch.full((Q,), owner.shape[0], device=device).scatter_reduce(0, owner, first, "amin")
    t = (t0 + dt * s).clamp(0.0, 1.0).index_select(0, pick)
    weights = torch.einsum("lj,ljk->lk", b, basis).index_select(0, pick)
    return t, weights, offset.index_select(0, pick)


def _norm2(v: torch.Tensor) -> torch.Tensor:
    """Euclidean norm of (..., 2) vectors, without overflow."""
    return torch.hypot(v[..., 0], v[..., 1])


def closest_point(
    points: torch.Tensor,
    query: torch.Tensor,
    *,
    samples: int = 128,
    iters: int = 40,
    chunk: int = 1 << 15,
) -> ClosestPoint:
    """Closest point on each cubic to each query point, robustly.

    Args:
        points: (..., 4, 2) control points; query: (..., 2) query points; leading dims broadcast.
        samples: grid intervals for bracketing (the answer is never worse than this sampling).
        iters: safeguarded Newton/bisection iterations per bracket (float64).
        chunk: queries processed at once (bounds memory).
    Control points far from the query compared with the curve's distance (beyond
    ``RESOLVE * max(1 px, distance)``) are handled by subdividing the curve around the query
    first, so a curve with a control point at 1e30 px still gets its near part right; ``t`` is
    then rounded to the dtype (a t within 1e-16 of 1 is 1), while ``point`` and the gradients
    come from the piece and stay exact.
    Returns:
        :class:`ClosestPoint` ``(t, point, distance)`` with shapes (...), (..., 2), (...).
        ``distance`` and ``point`` are differentiable w.r.t. ``points`` and ``query``: the
        parameter is held fixed, which is exact at a minimum (envelope theorem), so
        ``d(distance)/dP_k = -B_k(t*) (q - c(t*)) / |q - c(t*)|``. At distance 0 the gradient of
        the distance is set to 0 (its direction is undefined there).

    Example:
        >>> import torch
        >>> from vecsketch.bezier import closest_point
        >>> arc = torch.tensor([[0.0, 0.0], [0.0, 10.0], [10.0, 10.0], [10.0, 0.0]])
        >>> r = closest_point(arc, torch.tensor([5.0, 20.0]))
        >>> round(float(r.t), 6), round(float(r.distance), 6)
        (0.5, 12.5)
    """
    _check_curves(points)
    require_tensor("query", query)
    require_float("query", query)
    if query.dim() < 1 or query.shape[-1] != 2:
        raise ValueError(f"query must have shape (..., 2), got {tuple(query.shape)}")
    if query.dtype != points.dtype:
        raise TypeError(f"query dtype {query.dtype} differs from points dtype {points.dtype}")
    if not (bool(torch.isfinite(points).all()) and bool(torch.isfinite(query).all())):
        raise ValueError("points and query must be finite (found NaN or inf)")
    batch = torch.broadcast_shapes(points.shape[:-2], query.shape[:-1])
    p = points.expand(*batch, 4, 2)
    q = query.expand(*batch, 2)
    with torch.no_grad():
        p64 = p.detach().reshape(-1, 4, 2).double()
        q64 = q.detach().reshape(-1, 2).double()
        rel = p64 - q64[:, None]
        far = _needs_subdivision(rel, _box_gap(rel)) if rel.numel() else rel.new_zeros(0).bool()
        near_idx, far_idx = (~far).nonzero().view(-1), far.nonzero().view(-1)
        t64 = p64.new_zeros(p64.shape[0])
        if near_idx.numel():  # the whole-curve search, as it always was
            pn, qn = p64.index_select(0, near_idx), q64.index_select(0, near_idx)
            ts = [
                _closest_t(pn[i : i + chunk], qn[i : i + chunk], samples, iters)
                for i in range(0, pn.shape[0], chunk)
            ]
            t64[near_idx] = torch.cat(ts)
        if far_idx.numel():
            pf = rel.index_select(0, far_idx)
            found = [
                _closest_subdivided(pf[i : i + chunk], samples, iters)
                for i in range(0, pf.shape[0], chunk)
            ]
            tf, wf, of = (torch.cat(x) for x in zip(*found, strict=True))
            t64[far_idx] = tf
        t = t64.reshape(batch).to(points.dtype)
    weights = bernstein(t)
    point = torch.einsum("...j,...jc->...c", weights, p)
    if far_idx.numel():
        # Far-reaching curves: the weights from the pieces (bernstein(t) of a t rounded near 1
        # is off by far more than a pixel there) carry the gradient, and the value is the point
        # on the piece the search found (the same weights' sum over control points 1e30 apart
        # would cancel catastrophically). value + (x - x.detach()): exactly the value forward,
        # exactly d x backward.
        with torch.no_grad():
            flat_w = weights.reshape(-1, 4).clone()
            flat_w[far_idx] = wf.to(points.dtype)
            value = point.detach().reshape(-1, 2).clone()
            value[far_idx] = (q64.index_select(0, far_idx) + of).to(points.dtype)
            is_far = torch.zeros(p64.shape[0], dtype=torch.bool, device=p64.device)
            is_far[far_idx] = True
        by_weights = torch.einsum("...j,...jc->...c", flat_w.reshape(weights.shape), p)
        split_point = value.reshape(point.shape) + (by_weights - by_weights.detach())
        point = torch.where(is_far.reshape(batch).unsqueeze(-1), split_point, point)
    diff = q - point
    d2 = (diff * diff).sum(-1)
    # sqrt with a zero (not NaN) gradient at 0: the direction is undefined there.
    pos = d2 > 0
    dist = torch.where(
        pos, torch.sqrt(torch.where(pos, d2, torch.ones_like(d2))), torch.zeros_like(d2)
    )
    return ClosestPoint(t, point, dist)

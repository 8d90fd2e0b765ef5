"""Per-frame stroke width scale: thinner strokes where the object looks smaller.

``method="paper"``: with random pairs (i_n, j_n) of points, drawn once and shared by all frames,
and ``D_n^t = |p_{i_n}^t - p_{j_n}^t|_2`` their distance in frame t::

    sc_t = (sum_n D_n^t / max_s sum_n D_n^s) ^ (1 / gamma)

``num_pairs=None`` uses every pair i < j (the pairs' sum is then the total pairwise distance).
Distances scale with the object, so a clip that zooms by a factor z gives sc ratios z^(1/gamma).

``method="reference"``: the reference code's rule: ``num_pairs`` (default 10) pairs drawn with
replacement (a point may pair with itself), ``D^t = (sum_n |dx_n^t|) (sum_n |dy_n^t|) /
num_pairs^2`` - an area, so a zoom by z gives z^(2/gamma), and it depends on orientation (a
pair along an axis counts zero).

Widths are then ``w_t = sc_t * w`` (:func:`stroke_widths`), from the warmed-up points.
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
    same_device,
)

__all__ = ["width_scale", "stroke_widths"]


def _pairs(
    m: int, k: int, *, distinct: bool, generator: torch.Generator | None, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    i = torch.randint(0, m, (k,), generator=generator, device=device)
    if distinct:
        # j = i + (1 .. m-1) mod m: uniform over the other points.
        j = (i + torch.randint(1, m, (k,), generator=generator, device=device)) % m
    else:
        j = torch.randint(0, m, (k,), generator=generator, device=device)
    return i, j


def width_scale(
    points: torch.Tensor,
    *,
    gamma: float = 3.0,
    num_pairs: int | None = None,
    generator: torch.Generator | None = None,
    method: str = "paper",
) -> torch.Tensor:
    """Per-frame width scale ``sc_t`` in (0, 1], max 1 (module docstring).

    Args:
        points: (T, M, 2) float, pixels: M points per frame, index m the same point in every
            frame (e.g. each stroke's first control point).
        gamma: the exponent's inverse (paper 3).
        num_pairs: pairs drawn once for all frames; None = all pairs (paper) or 10 (reference).
        generator: a ``torch.Generator`` on ``points``' device (for drawn pairs).
        method: ``"paper"`` or ``"reference"``.
    Returns:
        (T,) in (0, 1], points' dtype and device.
    """
    points = require_float("points", require_tensor("points", points))
    require_shape("points", points, (None, None, 2), "(T, M, 2)")
    require_finite("points", points)
    if not (isinstance(gamma, (int, float)) and math.isfinite(gamma) and gamma > 0):
        raise ValueError(f"gamma must be a positive number, got {gamma!r}")
    if method not in ("paper", "reference"):
        raise ValueError(f"method must be 'paper' or 'reference', got {method!r}")
    if num_pairs is not None:
        require_positive_int("num_pairs", num_pairs)
    t, m, _ = points.shape
    if m < 2:
        raise ValueError(f"points must have at least 2 points per frame (M >= 2), got M = {m}")
    p = points.detach()
    if method == "paper":
        if num_pairs is None:
            # torch.pdist: all i < j distances of one frame, without building index pairs.
            size = torch.stack([torch.pdist(p[i]).sum() for i in range(t)])
        else:
            i, j = _pairs(m, num_pairs, distinct=True, generator=generator, device=p.device)
            size = (p[:, i] - p[:, j]).norm(dim=-1).sum(dim=1)
    else:
        k = 10 if num_pairs is None else num_pairs
        i, j = _pairs(m, k, distinct=False, generator=generator, device=p.device)
        d = (p[:, i] - p[:, j]).abs().sum(dim=1)  # (T, 2): sum |dx|, sum |dy|
        size = d[:, 0] * d[:, 1] / (k * k)
    top = size.max()
    if not bool(top > 0):
        raise ValueError(
            "points: every sampled pair has zero extent in every frame, the width scale is "
            "undefined (are all points equal?)"
        )
    return (size / top).clamp(min=0) ** (1.0 / gamma)


def stroke_widths(
    points: torch.Tensor,
    width: float | torch.Tensor,
    *,
    gamma: float = 3.0,
    method: str = "paper",
    num_pairs: int | None = None,
    generator: torch.Generator | None = None,
    control_point: int | None = 0,
) -> torch.Tensor:
    """Per-frame stroke widths ``w_t = sc_t * w``.

    Args:
        points: (T, N, 4, 2) warmed-up control points, pixels.
        width: base width in pixels, a number or an (N,) tensor (one per stroke).
        gamma, method, num_pairs, generator: see :func:`width_scale`.
        control_point: which control point stands for a stroke (0, the reference's choice), or
            None to use all 4 N control points.
    Returns:
        (T, N) widths, points' dtype and device (no gradient).
    """
    points = require_float("points", require_tensor("points", points))
    require_shape("points", points, (None, None, 4, 2), "(T, N, 4, 2)")
    t, n = points.shape[:2]
    if control_point is None:
        sel = points.reshape(t, n * 4, 2)
    elif (
        isinstance(control_point, int)
        and not isinstance(control_point, bool)
        and (0 <= control_point < 4)
    ):
        sel = points[:, :, control_point]
    else:
        raise ValueError(f"control_point must be 0, 1, 2, 3 or None, got {control_point!r}")
    sc = width_scale(sel, gamma=gamma, num_pairs=num_pairs, generator=generator, method=method)
    if isinstance(width, torch.Tensor):
        w = require_float("width", width)
        if w.shape not in ((), (n,)):
            raise ValueError(f"width must be a number or an ({n},) tensor, got {tuple(w.shape)}")
        same_device("width", w, "points", points)
        w = w.detach().to(points.dtype)
    elif isinstance(width, (int, float)) and not isinstance(width, bool) and math.isfinite(width):
        w = torch.tensor(float(width), dtype=points.dtype, device=points.device)
    else:
        raise TypeError(f"width must be a number or a tensor, got {type(width).__name__}")
    if bool((w <= 0).any()):
        raise ValueError("width must be > 0")
    return sc[:, None] * w.expand(n)[None, :]

"""The stroke coverage profile: how much of a pixel a stroke covers, from its distance.

A stroke of width ``w`` is the set of points within ``w/2`` of its curve (SVG's model, round caps).
It is prefiltered with a 1-D kernel ``k`` across the curve; for a straight stroke the exact filtered
coverage at distance ``d`` from the centre line is

    coverage(d, w) = K(d + w/2) - K(d - w/2),

``K`` being the kernel's cumulative distribution. This conserves ink for any width (the cross
section integrates to exactly ``w``), is smooth at the centre line (zero slope at ``d = 0``), and
lets strokes thinner than the filter fade in proportion to their width instead of aliasing.

The kernel is the density of ``U1 + U2 + U3`` with ``U_i`` uniform of widths 1, 1/sqrt(2) and
1/sqrt(5) pixels (a piecewise quadratic bump, support 2.15 px, 10-90 % rise 1.0 px). Its spectrum
is the product of three sincs and so vanishes at 1, sqrt(2) and sqrt(5) cycles per pixel and their
multiples: exactly the frequencies at which a pixel grid aliases straight edges of slope 0, 1 and
1/2, the strongest aliasing a sampled stroke has. That is what makes gradients of the *sampled*
image follow the continuous geometry (the tube-formula test in tests/test_raster_gradients.py; a
raised-cosine kernel of the same width scored a cosine of 0.90 on a diagonal, this one 0.998).
``K`` is evaluated exactly as a piecewise cubic.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import torch

#: Widths in pixels of the three boxes whose convolution is the kernel.
BOX_WIDTHS = (1.0, 1.0 / math.sqrt(2.0), 1.0 / math.sqrt(5.0))
#: Half the kernel's support: coverage is exactly 0 beyond ``w/2 + FILTER_RADIUS``.
FILTER_RADIUS = 0.5 * sum(BOX_WIDTHS)


def _odd_part_table() -> tuple[np.ndarray, np.ndarray]:
    """Breakpoints (4,) on y >= 0 and global cubic coefficients (5, 4) of H(y) = K(y) - 1/2.

    K(x) = sum over eps in {0,1}^3 of (-1)^|eps| (x - b_eps)_+^3 / (6 a1 a2 a3) with
    b_eps = -R + eps . a (the density of a sum of uniforms as truncated powers). K - 1/2 is odd,
    so K(x) = 1/2 + sign(x) H(|x|); on interval i, H(y) = h0 + h1 y + h2 y^2 + h3 y^3, the last
    interval (y >= R) being the constant 1/2.
    """
    a = np.array(BOX_WIDTHS, dtype=np.float64)
    radius = a.sum() / 2.0
    terms = []
    for eps in itertools.product((0, 1), repeat=3):
        e = np.array(eps, dtype=np.float64)
        terms.append(((-1.0) ** e.sum(), -radius + float(e @ a)))
    scale = 1.0 / (6.0 * a.prod())
    brk = np.unique(np.round([abs(b) for _, b in terms], 15))
    brk = brk[brk > 1e-12]
    starts = np.concatenate([[0.0], brk[:-1]])
    coefs = []
    for y0 in starts:
        c = np.zeros(4)
        for sign, b in terms:
            if b <= y0 + 1e-12:  # (y - b)^3 = y^3 - 3 b y^2 + 3 b^2 y - b^3
                c += sign * scale * np.array([-(b**3), 3 * b * b, -3 * b, 1.0])
        c[0] -= 0.5
        coefs.append(c)
    coefs.append(np.array([0.5, 0.0, 0.0, 0.0]))
    return brk, np.stack(coefs)


_BREAKS, _COEFS = _odd_part_table()
_CACHE: dict[tuple[torch.dtype, torch.device], tuple[float, ...] | tuple[torch.Tensor, ...]] = {}


def _tables(dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, ...]:
    key = (dtype, device)
    if key not in _CACHE:
        _CACHE[key] = tuple(
            torch.as_tensor(_COEFS[:, k].copy(), dtype=dtype, device=device) for k in range(4)
        )
    return _CACHE[key]  # type: ignore[return-value]


def _interval(y: torch.Tensor) -> torch.Tensor:
    # four comparisons beat torch.bucketize by ~10x on CPU for this tiny table
    i = (y >= float(_BREAKS[0])).to(torch.int32)
    for b in _BREAKS[1:]:
        i += y >= float(b)
    return i.reshape(-1)


def _cdf_pdf(x: torch.Tensor, want_pdf: bool = False):
    """(K(x), k(x) or None) from the table."""
    h0, h1, h2, h3 = _tables(x.dtype, x.device)
    pos = x >= 0
    y = torch.where(pos, x, -x)  # |x| with slope +-1 at 0 too (autograd's abs has slope 0 there)
    i = _interval(y)
    c1 = h1.index_select(0, i).view_as(y)
    c2 = h2.index_select(0, i).view_as(y)
    c3 = h3.index_select(0, i).view_as(y)
    pdf = None
    hv = torch.addcmul(c2, c3, y)
    hv = torch.addcmul(c1, hv, y)
    hv = torch.addcmul(h0.index_select(0, i).view_as(y), hv, y)
    cdf = 0.5 + torch.where(pos, hv, -hv)
    if want_pdf:
        pdf = torch.addcmul(2.0 * c2, 3.0 * c3, y)
        pdf = torch.addcmul(c1, pdf, y)
    return cdf, pdf


def kernel_cdf(x: torch.Tensor) -> torch.Tensor:
    """``K(x)``: the kernel's cumulative distribution at ``x`` pixels; 0 below -R, 1 above R."""
    return _cdf_pdf(x)[0]


def coverage(d: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Coverage in [0, 1] of a pixel whose centre is at distance ``d`` from a stroke of width ``w``.

    Args:
        d: (...) distances in pixels (>= 0); w: (...) full stroke widths (>= 0), broadcastable.
    Returns:
        (...) ``K(d + w/2) - K(d - w/2)``.

    Example:
        >>> import torch
        >>> from vecsketch.raster.profile import coverage
        >>> coverage(torch.tensor([0.0, 1.5, 10.0]), torch.tensor(3.0))
        tensor([1.0000, 0.5000, 0.0000])
    """
    half = 0.5 * w
    # clamp: in float32 the difference of two nearly equal values may round a hair below 0
    return (kernel_cdf(d + half) - kernel_cdf(d - half)).clamp(0.0, 1.0)


def coverage_grads(
    d: torch.Tensor, w: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(coverage, d coverage / d d, d coverage / d w)`` (for the hand-written backward)."""
    half = 0.5 * w
    cp, kp = _cdf_pdf(d + half, want_pdf=True)
    cm, km = _cdf_pdf(d - half, want_pdf=True)
    return (cp - cm).clamp(0.0, 1.0), kp - km, 0.5 * (kp + km)


# --- the same profile without tables or branches, for the fast path ------------------------
#
# On its lower tail z in [-R, 0] the cumulative distribution is a short sum of truncated powers,
# K(z) = sum_j s_j (z - b_j)_+^3 / (6 a1 a2 a3), over the four breakpoints b_j < 0 (the others
# vanish there). The kernel is even, so K(x) = 1/2 + sign(x) (1/2 - K(-|x|)) everywhere, with
# |x| clamped to R. Only additions, products and clamps: several times faster on CPU than the
# table lookup above (comparisons, torch.where and gathers cost there what ten multiplications
# do), exactly 0 and 1 outside the support, and equal to the table to rounding. The compiled
# kernels (cpu_kernels._tail) evaluate the same sum with these constants.
#: ``1 / (6 a1 a2 a3)``: the truncated powers' common factor.
TAIL_SCALE = 1.0 / (6.0 * math.prod(BOX_WIDTHS))
#: The lower tail's breakpoints after ``b_0 = -R``: ``-R + a_i``.
TAIL_BREAKS = tuple(-FILTER_RADIUS + a for a in BOX_WIDTHS)


def _tail(x: torch.Tensor):
    """(0.5 - K(-|x|), k(|x|)) for a tensor of arguments x (any shape)."""
    z = x.abs().clamp_max_(FILTER_RADIUS).neg_()
    t = z + FILTER_RADIUS
    pdf = t * t
    cdf = pdf * t
    for b in TAIL_BREAKS:
        t = (z - b).clamp_min_(0.0)
        t2 = t * t
        pdf.sub_(t2)
        cdf.sub_(t2.mul_(t))
    return cdf.mul_(-TAIL_SCALE).add_(0.5), pdf.mul_(3.0 * TAIL_SCALE)


def _both_edges(d: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    half = 0.5 * w
    x = torch.empty((2,) + d.shape, dtype=d.dtype, device=d.device)
    torch.add(d, half, out=x[0])
    torch.sub(d, half, out=x[1])
    return x


def coverage_fast(d: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """:func:`coverage` for 1-D ``d`` and ``w`` of the same shape, computed without branches."""
    x = _both_edges(d, w)
    c, _ = _tail(x)
    c.mul_(x.sign())
    # the difference of two nearly equal values may round a hair below 0 (float32, thin strokes)
    return (c[0] - c[1]).clamp_(0.0, 1.0)


def coverage_grads_fast(
    d: torch.Tensor, w: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`coverage_grads` for 1-D ``d`` and ``w`` of the same shape, without branches."""
    x = _both_edges(d, w)
    c, k = _tail(x)
    c.mul_(x.sign())
    return (c[0] - c[1]).clamp_(0.0, 1.0), k[0] - k[1], 0.5 * (k[0] + k[1])

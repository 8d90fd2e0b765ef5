"""Splitting strokes into *simple pieces*, the rasterizer's unit of work.

A piece is a sub-curve over ``[t0, t0 + dt]`` of one stroke that is short and whose tangent stays
within 45 degrees of its chord (its hodograph's control vectors all lie in that cone). On such a
piece the squared distance to any nearby pixel has one minimum that Newton's method reaches in a
few steps from the projection onto the chord, and the chord plus the hull's deviation from it
gives a cheap, exact test of which pixels can be touched at all.

Pieces come from a uniform split by control-polygon length, then rounds of halving of every piece
that is not yet simple (cusps and loops get fine pieces, straight runs stay long); the halving is
vectorised over all pieces of all strokes of all frames. A stroke that reaches far beyond the
canvas is first cut down to the spans that can touch it (:func:`clip_strokes`).

The constants and the small rules below (:func:`is_dot`, :func:`box_meets_canvas`,
:func:`box_within`) are the only definitions of their kind: the compiled kernels
(:mod:`vecsketch.raster.cpu_kernels`) import the constants and compile these same functions
(plain arithmetic, so that they work on floats, on tensors elementwise, and under numba).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from vecsketch.bezier import power_coefficients, subcurve

#: Target piece length (control-polygon length, pixels) of the initial uniform split.
PIECE_LENGTH = 8.0
#: Most initial pieces per stroke; longer strokes get longer pieces, then halving refines them.
MAX_INITIAL_PIECES = 64
#: Rounds of halving non-simple pieces (a cusp ends in pieces 2^-10 of the stroke).
MAX_DEPTH = 10
#: A simple piece's hodograph vectors make at most 45 degrees with its chord: cosine >= this.
CONE_COS = 0.7071067811865476
#: A control polygon shorter than this, relative to the largest |coordinate| + 1, is a dot.
DOT_TOLERANCE = 1e-9
#: A hodograph vector shorter than this (same scale) has no direction to test.
ZERO_STEP = 1e-12
#: Tight pieces: curvature sampled at this many evenly spaced parameters ...
TIGHT_SAMPLES = 5
#: ... with this margin: tight where TIGHT_MARGIN * curvature * reach >= 1.
TIGHT_MARGIN = 1.25
#: Most halvings of :func:`clip_strokes`: enough to bring a curve spanning the whole float64
#: range down to a canvas' size (each halving about halves a piece's box).
MAX_CLIP_DEPTH = 1100
_FEW = 16  # pieces left to split below which a round halves twice


def is_dot(poly, size):
    """Whether a piece whose control polygon has length ``poly`` and whose control points' largest
    |coordinate| is ``size`` is a dot: never split (the distance to a dot is exact whatever the
    piece), never tight. Floats or tensors (elementwise)."""
    return poly <= DOT_TOLERANCE * (size + 1.0)


def box_meets_canvas(lox, loy, hix, hiy, height, width):
    """Whether the box [lox, hix] x [loy, hiy] holds a pixel centre's coordinates: it overlaps
    [0.5, width - 0.5] x [0.5, height - 0.5]. Floats or tensors (elementwise)."""
    return (hix >= 0.5) & (lox <= width - 0.5) & (hiy >= 0.5) & (loy <= height - 0.5)


def box_within(lox, loy, hix, hiy, margin, height, width):
    """Whether the box [lox, hix] x [loy, hiy] lies within ``margin`` of the canvas
    [0, width] x [0, height]. Floats or tensors (elementwise)."""
    return (lox >= -margin) & (hix <= width + margin) & (loy >= -margin) & (hiy <= height + margin)


def clip_margin(reach, height: int, width: int):
    """How far beyond the canvas a stroke's control points may lie for it to be split whole:
    ``max(height, width) + reach`` (see :func:`clip_strokes`)."""
    return reach + float(max(height, width))


@dataclass
class Pieces:
    """Simple pieces of all strokes.

    stroke: (M,) long, index into the flattened strokes (b * N + n).
    t0, dt: (M,) the piece is the stroke's parameter range [t0, t0 + dt].
    ctrl: (M, 4, 2) the piece's own control points (parameter s in [0, 1]).
    tight: (M,) bool, pieces on which a pixel within reach may see more than one local minimum
        of the distance (curvature comparable to 1 / reach, or a cusp): searched more carefully.
    """

    stroke: torch.Tensor
    t0: torch.Tensor
    dt: torch.Tensor
    ctrl: torch.Tensor
    tight: torch.Tensor
    _chord: tuple[torch.Tensor, ...] | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return self.stroke.shape[0]

    def chord(self) -> tuple[torch.Tensor, ...]:
        """:func:`chord_geometry` of the pieces, computed once (binning and the search both
        need it)."""
        if self._chord is None:
            self._chord = chord_geometry(self.ctrl)
        return self._chord

    def power(self) -> torch.Tensor:
        """(M, 4, 2) local power-basis coefficients (a, b, c, d) in s."""
        return power_coefficients(self.ctrl)


def chord_geometry(ctrl: torch.Tensor):
    """Chord start (M, 2), chord vector (M, 2), the inverse of its squared length (M,; 0 for a
    closed chord), and the hull's largest distance from the chord segment (M,): every point of
    the piece lies within that distance."""
    a = ctrl[:, 0]
    e = ctrl[:, 3] - a
    ee = (e * e).sum(-1)
    safe = torch.where(ee > 0, ee, torch.ones_like(ee))
    inv = torch.where(ee > 0, 1.0 / safe, torch.zeros_like(ee))
    rel = ctrl[:, 1:3] - a[:, None]  # (M, 2, 2)
    u = ((rel * e[:, None]).sum(-1) / safe[:, None]).clamp(0.0, 1.0)
    off = rel - u[..., None] * e[:, None]
    dev = off.norm(dim=-1).amax(-1)
    return a, e, inv, dev


def _needs_split(ctrl: torch.Tensor, max_len: float) -> torch.Tensor:
    """Pieces that are not simple yet: too long, or a tangent more than 45 degrees off the chord."""
    h = ctrl[:, 1:] - ctrl[:, :-1]  # (M, 3, 2) hodograph control vectors (up to a factor 3)
    e = ctrl[:, 3] - ctrl[:, 0]  # chord
    hn = h.norm(dim=-1)  # (M, 3)
    en = e.norm(dim=-1)  # (M,)
    poly = hn.sum(-1)
    size = ctrl.abs().amax(dim=(1, 2))
    scale = size + 1.0
    dots = (h * e[:, None, :]).sum(-1)
    in_cone = (dots >= CONE_COS * hn * en[:, None]) | (hn <= ZERO_STEP * scale[:, None])
    simple = in_cone.all(-1) & (en > 0)
    return ~is_dot(poly, size) & (~simple | (poly > max_len))


def _halves(ctrl: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """De Casteljau halving of (M, 4, 2) pieces by whole-slab midpoints: fewer calls than
    :func:`vecsketch.bezier.split`, and elementwise, so a frame renders the same in any batch.

    Midpoints as a/2 + b/2, which never overflows and rounds exactly as (a + b)/2 does."""
    m1 = torch.add(ctrl[:, :-1] * 0.5, ctrl[:, 1:], alpha=0.5)  # p01, p12, p23
    m2 = torch.add(m1[:, :-1] * 0.5, m1[:, 1:], alpha=0.5)  # p012, p123
    m3 = torch.add(m2[:, :1] * 0.5, m2[:, 1:], alpha=0.5)  # the midpoint
    left = torch.cat((ctrl[:, :1], m1[:, :1], m2[:, :1], m3), 1)
    right = torch.cat((m3, m2[:, 1:], m1[:, 2:], ctrl[:, 3:]), 1)
    return left, right


def _tight(
    ctrl: torch.Tensor, pw: torch.Tensor, reach: torch.Tensor, non_simple: torch.Tensor
) -> torch.Tensor:
    """Pieces on which a pixel within reach may see two local minima of the distance.

    A pixel within reach r of a convex arc that turns less than 90 degrees, and whose radius of
    curvature exceeds r, sees a single local minimum along it. Pieces that break this (sharp
    bends, cusps, pieces left non-simple after the last halving) are "tight" and get a sampled
    search. The curvature |c' x c''| / |c'|^3 is sampled at TIGHT_SAMPLES points with a
    TIGHT_MARGIN margin.

    Args:
        ctrl, pw: (M, 4, 2) control points and power coefficients (a, b, c, d) of the pieces;
        reach: (M,);
        non_simple: (M,) bool, pieces that failed the simplicity test.
    """
    t = torch.linspace(0.0, 1.0, TIGHT_SAMPLES, dtype=pw.dtype, device=pw.device)[:, None]
    a, b, c = pw[:, None, 0], pw[:, None, 1], pw[:, None, 2]  # (M, 1, 2)
    d1 = torch.addcmul(c, torch.addcmul(2.0 * b, 3.0 * a, t), t)  # (M, 5, 2)
    d2 = torch.addcmul(2.0 * b, 6.0 * a, t)
    cross = (d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]).abs_()
    speed2 = (d1 * d1).sum(-1)
    # TIGHT_MARGIN kappa reach >= 1, without dividing by a speed that may vanish
    bent = (TIGHT_MARGIN * reach[:, None]) * cross >= speed2 * speed2.sqrt()
    bent = (bent & (cross > 0)).any(-1)
    poly = (ctrl[:, 1:] - ctrl[:, :-1]).norm(dim=-1).sum(-1)
    return (bent | non_simple) & ~is_dot(poly, ctrl.abs().amax(dim=(1, 2)))


def clip_strokes(
    points: torch.Tensor, reach: torch.Tensor, height: int, width: int
) -> tuple[torch.Tensor, ...] | None:
    """The spans of the strokes that reach far beyond the canvas that can still touch it.

    A stroke whose control points lie within :func:`clip_margin` (``max(H, W) + reach``) of the
    canvas is kept whole. Any other is halved (de Casteljau) until each part either lies that
    close or is dropped, its control box grown by the reach meeting no pixel centre (the curve
    lies in its control hull: a dropped part cannot touch a pixel). So the split and the search
    only ever see coordinates of the canvas' order, whatever the input's: a stroke from
    x = -1e30 to 1e30 becomes the few spans that cross the canvas. Midpoints keep this exact
    where it can be: a span's rounding is relative to the coordinates it has, the spans chain
    without gaps, and a line with constant y keeps that y exactly.

    Args:
        points: (S, 4, 2) control points; reach: (S,) as in :func:`make_pieces`.
    Returns:
        None when every stroke is kept whole, else spans ``(stroke (K,), t0 (K,), dt (K,),
        ctrl (K, 4, 2))``: span k is stroke ``stroke[k]`` over ``[t0, t0 + dt]``, with its own
        control points.
    """
    lo, hi = points.amin(1), points.amax(1)
    margin = clip_margin(reach, height, width)
    whole = box_within(lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1], margin, height, width)
    if bool(whole.all()):
        return None
    stroke = torch.arange(points.shape[0], device=points.device)
    t0 = torch.zeros(stroke.shape, dtype=points.dtype, device=points.device)
    dt = torch.ones_like(t0)
    ctrl, r = points, reach
    spans: list[tuple[torch.Tensor, ...]] = []
    for depth in range(MAX_CLIP_DEPTH + 1):
        if depth:
            lo, hi = ctrl.amin(1), ctrl.amax(1)
            r = reach.index_select(0, stroke)
            margin = clip_margin(r, height, width)
            whole = box_within(lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1], margin, height, width)
        lo, hi = lo - r[:, None], hi + r[:, None]
        meets = box_meets_canvas(lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1], height, width)
        if depth == MAX_CLIP_DEPTH:  # not reached with finite coordinates
            whole = whole | meets
        # strokes kept whole stay, as they were, even off the canvas (binning drops them)
        keep = (whole & meets if depth else whole).nonzero().view(-1)
        spans.append(tuple(x.index_select(0, keep) for x in (stroke, t0, dt, ctrl)))
        split = (~whole & meets).nonzero().view(-1)
        if split.numel() == 0:
            break
        ctrl = ctrl.index_select(0, split)
        stroke, t0, dt = (x.index_select(0, split) for x in (stroke, t0, dt))
        left, right = _halves(ctrl)
        dt = 0.5 * dt
        stroke = torch.cat((stroke, stroke))
        t0 = torch.cat((t0, t0 + dt))
        dt = torch.cat((dt, dt))
        ctrl = torch.cat((left, right))
    return tuple(torch.cat(x) for x in zip(*spans, strict=True))


def make_pieces(
    points: torch.Tensor,
    reach: torch.Tensor,
    piece_length: float = PIECE_LENGTH,
    *,
    height: int | None = None,
    width: int | None = None,
) -> Pieces:
    """Split strokes into simple pieces.

    Args:
        points: (S, 4, 2) control points of S strokes (any float dtype), no grad needed.
        reach: (S,) distance beyond which each stroke has no coverage (half width + filter).
        height, width: the canvas; given, strokes reaching far beyond it are first cut down to
            the spans that can touch it (:func:`clip_strokes`).
    Returns:
        :class:`Pieces`.
    """
    device = points.device
    dtype = points.dtype
    spans = None if height is None or width is None else clip_strokes(points, reach, height, width)
    whole = points if spans is None else spans[3]
    poly = (whole[:, 1:] - whole[:, :-1]).norm(dim=-1).sum(-1)
    m = torch.ceil(poly / piece_length).clamp(1, MAX_INITIAL_PIECES).long()
    stroke = torch.repeat_interleave(torch.arange(whole.shape[0], device=device), m)
    first = torch.repeat_interleave(torch.cumsum(m, 0) - m, m)
    j = torch.arange(stroke.shape[0], device=device) - first
    mm = m.index_select(0, stroke).to(dtype)
    t0 = j.to(dtype) / mm
    dt = 1.0 / mm
    ctrl = subcurve(whole.index_select(0, stroke), t0, t0 + dt)
    if spans is not None:  # from the span's parameters to the stroke's
        span_dt = spans[2].index_select(0, stroke)
        t0 = torch.addcmul(spans[1].index_select(0, stroke), span_dt, t0)
        dt = span_dt * dt
        stroke = spans[0].index_select(0, stroke)
    done: list[tuple[torch.Tensor, ...]] = []
    non_simple = None  # of the last round's pieces, when the rounds ran out
    depth = 0
    while stroke.numel():
        split_mask = _needs_split(ctrl, 2.0 * piece_length)
        split_idx = split_mask.nonzero().view(-1)
        if split_idx.numel() == 0:
            break
        if depth == MAX_DEPTH:
            non_simple = _needs_split(ctrl, float("inf"))
            break
        if split_idx.numel() < stroke.numel():
            keep = (~split_mask).nonzero().view(-1)
            done.append(tuple(x.index_select(0, keep) for x in (stroke, t0, dt, ctrl)))
        ctrl = ctrl.index_select(0, split_idx)
        stroke = stroke.index_select(0, split_idx)
        t0 = t0.index_select(0, split_idx)
        dt = dt.index_select(0, split_idx)
        # The last few stubborn pieces (cusps) are halved twice per round: rounds, not pieces,
        # are what costs here.
        for _ in range(2 if split_idx.numel() <= _FEW and depth + 2 <= MAX_DEPTH else 1):
            left, right = _halves(ctrl)
            dt = 0.5 * dt
            stroke = torch.cat((stroke, stroke))
            t0 = torch.cat((t0, t0 + dt))
            dt = torch.cat((dt, dt))
            ctrl = torch.cat((left, right))
            depth += 1
    last = stroke.shape[0]
    done.append((stroke, t0, dt, ctrl))
    if len(done) > 1:
        stroke, t0, dt, ctrl = (torch.cat(x) for x in zip(*done, strict=True))
    # pieces kept in earlier rounds are simple (or dots); only the last round's may not be
    flag = torch.zeros(stroke.shape, dtype=torch.bool, device=device)
    if non_simple is not None:
        flag[stroke.shape[0] - last :] = non_simple
    pw = power_coefficients(ctrl)
    return Pieces(stroke, t0, dt, ctrl, _tight(ctrl, pw, reach.index_select(0, stroke), flag))

"""Splitting strokes into *simple pieces*, the rasterizer's unit of work.

A piece is a sub-curve over ``[t0, t0 + dt]`` of one stroke that is short and whose tangent stays
within 45 degrees of its chord (its hodograph's control vectors all lie in that cone). On such a
piece the squared distance to any nearby pixel has one minimum that Newton's method reaches in a
few steps from the projection onto the chord, and the chord plus the hull's deviation from it
gives a cheap, exact test of which pixels can be touched at all.

Pieces come from a uniform split by control-polygon length, then rounds of halving of every piece
that is not yet simple (cusps and loops get fine pieces, straight runs stay long); the halving is
vectorised over all pieces of all strokes of all frames.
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
_COS_45 = 0.7071067811865476
_FEW = 16  # pieces left to split below which a round halves twice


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
    scale = ctrl.abs().amax(dim=(1, 2)) + 1.0
    degenerate = poly <= 1e-9 * scale  # a dot: the distance is exact whatever the piece
    dots = (h * e[:, None, :]).sum(-1)
    in_cone = (dots >= _COS_45 * hn * en[:, None]) | (hn <= 1e-12 * scale[:, None])
    simple = in_cone.all(-1) & (en > 0)
    return ~degenerate & (~simple | (poly > max_len))


def _halves(ctrl: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """De Casteljau halving of (M, 4, 2) pieces by whole-slab midpoints: fewer calls than
    :func:`vecsketch.bezier.split`, and elementwise, so a frame renders the same in any batch."""
    m1 = (ctrl[:, :-1] + ctrl[:, 1:]).mul_(0.5)  # p01, p12, p23
    m2 = (m1[:, :-1] + m1[:, 1:]).mul_(0.5)  # p012, p123
    m3 = (m2[:, :1] + m2[:, 1:]).mul_(0.5)  # the midpoint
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
    search. The curvature |c' x c''| / |c'|^3 is sampled at 5 points with a 25 % margin.

    Args:
        ctrl, pw: (M, 4, 2) control points and power coefficients (a, b, c, d) of the pieces;
        reach: (M,);
        non_simple: (M,) bool, pieces that failed the simplicity test.
    """
    t = torch.linspace(0.0, 1.0, 5, dtype=pw.dtype, device=pw.device)[:, None]  # (5, 1)
    a, b, c = pw[:, None, 0], pw[:, None, 1], pw[:, None, 2]  # (M, 1, 2)
    d1 = torch.addcmul(c, torch.addcmul(2.0 * b, 3.0 * a, t), t)  # (M, 5, 2)
    d2 = torch.addcmul(2.0 * b, 6.0 * a, t)
    cross = (d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]).abs_()
    speed2 = (d1 * d1).sum(-1)
    # 1.25 kappa reach >= 1, without dividing by a speed that may vanish
    bent = (((1.25 * reach[:, None]) * cross >= speed2 * speed2.sqrt()) & (cross > 0)).any(-1)
    poly = (ctrl[:, 1:] - ctrl[:, :-1]).norm(dim=-1).sum(-1)
    scale = ctrl.abs().amax(dim=(1, 2)) + 1.0
    return (bent | non_simple) & (poly > 1e-9 * scale)


def make_pieces(
    points: torch.Tensor, reach: torch.Tensor, piece_length: float = PIECE_LENGTH
) -> Pieces:
    """Split strokes into simple pieces.

    Args:
        points: (S, 4, 2) control points of S strokes (any float dtype), no grad needed.
        reach: (S,) distance beyond which each stroke has no coverage (half width + filter).
    Returns:
        :class:`Pieces`.
    """
    S = points.shape[0]
    device = points.device
    dtype = points.dtype
    poly = (points[:, 1:] - points[:, :-1]).norm(dim=-1).sum(-1)
    m = torch.ceil(poly / piece_length).clamp(1, MAX_INITIAL_PIECES).long()
    stroke = torch.repeat_interleave(torch.arange(S, device=device), m)
    first = torch.repeat_interleave(torch.cumsum(m, 0) - m, m)
    j = torch.arange(stroke.shape[0], device=device) - first
    mm = m.index_select(0, stroke).to(dtype)
    t0 = j.to(dtype) / mm
    dt = 1.0 / mm
    ctrl = subcurve(points.index_select(0, stroke), t0, t0 + dt)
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

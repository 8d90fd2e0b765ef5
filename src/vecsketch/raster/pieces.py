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

from dataclasses import dataclass

import torch

from vecsketch.bezier import derivative, power_coefficients, split, subcurve

#: Target piece length (control-polygon length, pixels) of the initial uniform split.
PIECE_LENGTH = 8.0
#: Most initial pieces per stroke; longer strokes get longer pieces, then halving refines them.
MAX_INITIAL_PIECES = 64
#: Rounds of halving non-simple pieces (a cusp ends in pieces 2^-10 of the stroke).
MAX_DEPTH = 10
_COS_45 = 0.7071067811865476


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

    def __len__(self) -> int:
        return self.stroke.shape[0]

    def power(self) -> torch.Tensor:
        """(M, 4, 2) local power-basis coefficients (a, b, c, d) in s."""
        return power_coefficients(self.ctrl)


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


def _tight(ctrl: torch.Tensor, reach: torch.Tensor) -> torch.Tensor:
    """Pieces on which a pixel within reach may see two local minima of the distance.

    A pixel within reach r of a convex arc that turns less than 90 degrees, and whose radius of
    curvature exceeds r, sees a single local minimum along it. Pieces that break this (sharp
    bends, cusps, pieces left non-simple after the last halving) are "tight" and get a sampled
    search. The curvature |c' x c''| / |c'|^3 is sampled at 5 points with a 25 % margin.
    """
    tt = torch.linspace(0.0, 1.0, 5, dtype=ctrl.dtype, device=ctrl.device).expand(ctrl.shape[0], 5)
    d1 = derivative(ctrl, tt)
    d2 = derivative(ctrl, tt, order=2)
    cross = (d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]).abs()
    speed = d1.norm(dim=-1)
    kappa = (cross / (speed**3).clamp_min(1e-30)).amax(-1)
    poly = (ctrl[:, 1:] - ctrl[:, :-1]).norm(dim=-1).sum(-1)
    scale = ctrl.abs().amax(dim=(1, 2)) + 1.0
    return ((1.25 * kappa * reach >= 1.0) | _needs_split(ctrl, float("inf"))) & (
        poly > 1e-9 * scale
    )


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
    dtype, device = points.dtype, points.device
    poly = (points[:, 1:] - points[:, :-1]).norm(dim=-1).sum(-1)
    m = torch.ceil(poly / piece_length).clamp(1, MAX_INITIAL_PIECES).long()
    stroke = torch.repeat_interleave(torch.arange(S, device=device), m)
    first = torch.repeat_interleave(torch.cumsum(m, 0) - m, m)
    j = torch.arange(stroke.shape[0], device=device) - first
    mm = m[stroke].to(dtype)
    t0 = j.to(dtype) / mm
    dt = 1.0 / mm
    ctrl = subcurve(points[stroke], t0, t0 + dt)
    done: list[tuple[torch.Tensor, ...]] = []
    for _ in range(MAX_DEPTH):
        if stroke.numel() == 0:
            break
        split_mask = _needs_split(ctrl, 2.0 * piece_length)
        if not bool(split_mask.any()):
            break
        keep = ~split_mask
        done.append((stroke[keep], t0[keep], dt[keep], ctrl[keep]))
        left, right = split(ctrl[split_mask], 0.5)
        half = 0.5 * dt[split_mask]
        st = stroke[split_mask]
        t0s = t0[split_mask]
        stroke = torch.cat((st, st))
        t0 = torch.cat((t0s, t0s + half))
        dt = torch.cat((half, half))
        ctrl = torch.cat((left, right))
    done.append((stroke, t0, dt, ctrl))
    stroke, t0, dt, ctrl = (torch.cat(x) for x in zip(*done, strict=True))
    return Pieces(stroke, t0, dt, ctrl, _tight(ctrl, reach[stroke]))

"""The atlas losses and the loss call convention, on an analytic motion.

A "foreground atlas" here is the map of a rotating, drifting object back to its own coordinates,
``uv = R_t^{-1} (xy - c_t)``. Strokes that follow the motion cost nothing in ConsistencyLoss;
WarmupLoss pulls propagated copies onto their source; CombinedLoss mixes them with weights.

    python examples/losses_atlas.py
"""

from __future__ import annotations

import math
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from vecsketch.losses import (  # noqa: E402
    CombinedLoss,
    ConsistencyLoss,
    LossContext,
    SketchLoss,
    WarmupLoss,
    map_points,
)

T, N = 8, 5


def make_mapping():
    angle = torch.tensor([0.04 * t for t in range(T)], dtype=torch.float64)
    centre = torch.tensor([[100.0 + 3 * t, 80.0 + t] for t in range(T)], dtype=torch.float64)
    rot = torch.stack(
        [torch.stack([angle.cos(), -angle.sin()], -1), torch.stack([angle.sin(), angle.cos()], -1)],
        -2,
    )  # (T, 2, 2)

    def mapping(xy: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        ti = t.long()
        rel = xy - centre[ti].to(xy.dtype)
        # R^{-1} = R^T: uv_i = sum_j R_ji rel_j
        return torch.einsum("...ji,...j->...i", rot[ti].to(xy.dtype), rel)

    def follow(uv: torch.Tensor) -> torch.Tensor:  # (N, 4, 2) atlas -> (T, N, 4, 2) pixels
        return torch.einsum("tij,nkj->tnki", rot, uv) + centre[:, None, None]

    return mapping, follow


class StrokeLength(SketchLoss):
    """A custom loss: total length of the control polygons (keeps strokes short)."""

    requires = ("points",)

    def compute(self, ctx: LossContext) -> torch.Tensor:
        return (ctx.points[..., 1:, :] - ctx.points[..., :-1, :]).norm(dim=-1).sum()


def main() -> None:
    mapping, follow = make_mapping()
    g = torch.Generator().manual_seed(0)
    uv = torch.rand(N, 4, 2, generator=g, dtype=torch.float64) * 40 - 20  # strokes on the object
    moving = follow(uv)  # (T, N, 4, 2): the strokes carried by the motion

    cons = ConsistencyLoss(mapping)  # sum over neighbour pairs, both directions (paper)
    print(f"ConsistencyLoss on strokes that follow the motion: {float(cons(points=moving)):.2e}")
    still = moving[:1].expand(T, N, 4, 2)  # strokes frozen in place while the object moves
    print(
        f"ConsistencyLoss on frozen strokes: {float(cons(points=still)):.2f} (sum), "
        f"{float(ConsistencyLoss(mapping, reduction='mean')(points=still)):.3f} (mean per pair)"
    )

    # Warm-up loss: sources drawn in random frames, copies everywhere at the same (x, y).
    src_frames = torch.randint(0, T, (N,), generator=g)
    src = moving[src_frames, torch.arange(N)]
    warm = WarmupLoss(mapping, src, src_frames)
    copies = src[None].expand(T, N, 4, 2).clone().requires_grad_(True)
    print(
        f"WarmupLoss: copies {float(warm(points=copies).detach()):.2f}, "
        f"truth {float(warm(points=moving)):.2e}; target_uv {tuple(warm.target_uv.shape)}"
    )
    print(f"map_points: {tuple(map_points(mapping, src, src_frames.view(-1, 1)).shape)}")

    # A weighted mix with one context for every term; breakdown has each unweighted value.
    total = CombinedLoss(
        {"warmup": warm, "consistency": cons, "length": StrokeLength()},
        weights={"consistency": 0.5, "length": 0.01},
    )
    opt = torch.optim.Adam([copies], lr=0.5)
    for step in range(200):
        opt.zero_grad()
        value = total(LossContext(points=copies, step=step))
        value.backward()
        opt.step()
    err = (copies.detach() - moving).abs().max()
    print(
        f"CombinedLoss after 200 steps: {float(value.detach()):.3f}, {total.breakdown}; "
        f"max distance to the true motion {float(err):.2f} px (the length term shrinks "
        f"strokes a little); requires {total.requires}"
    )
    assert math.isfinite(float(err))


if __name__ == "__main__":
    main()

"""The semantic losses: CLIP's (on a random-init tower: timing and API only), the reference
setting, the cheap paths, the augmentation, and the weight-free fallback driving strokes to
edges.

    python examples/losses_semantic.py
    python examples/losses_semantic.py --clip-weights ~/.cache/clip/RN101.pt
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from vecsketch.losses import (  # noqa: E402
    EdgeStructureLoss,
    LossContext,
    SemanticLoss,
    apply_augment,
    draw_augment_params,
    edge_map,
    homography_from_points,
    ink_map,
    semantic_loss,
)


def gaussian_strokes(centres: torch.Tensor, size: int, sigma: float = 1.5) -> torch.Tensor:
    """A stand-in renderer: one soft dot of ink per centre, (1, 3, size, size) on white."""
    ys, xs = torch.meshgrid(torch.arange(size) + 0.5, torch.arange(size) + 0.5, indexing="ij")
    d2 = (xs[None] - centres[:, 0, None, None]) ** 2 + (ys[None] - centres[:, 1, None, None]) ** 2
    ink = 1.0 - torch.prod(1.0 - torch.exp(-d2 / (2 * sigma**2)), dim=0)
    return (1.0 - ink).expand(1, 3, size, size)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--clip-weights", default=None, help="a CLIP RN101 weights file")
    args = p.parse_args()
    g = torch.Generator().manual_seed(0)

    # --- augmentation: one draw, applied identically to sketch and target -------------------
    sketch, target = torch.rand(2, 3, 224, 224, generator=g).unbind(0)
    params = draw_augment_params(1, size=(224, 224), distortion=0.5, scale=0.8, generator=g)
    a = apply_augment(sketch[None], params)
    b = apply_augment(target[None], params)
    print(f"augment: {tuple(a.shape)} {tuple(b.shape)}, matrix\n{params.matrices[0]}")
    corners = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    print(
        "homography of a unit-square -> skewed quad:\n",
        homography_from_points(corners, corners + torch.tensor([0.1, 0.0]) * corners[:, 1:]),
    )

    # --- the semantic loss: CLIP when weights are available, else the fallback (warns) ------
    loss = semantic_loss(args.clip_weights, name="RN101")
    print(f"semantic_loss(...) -> {type(loss).__name__}")

    # --- SemanticLoss on a random-init tower: the API and the cost, not the meaning ---------
    try:
        from vecsketch.clip import create_visual
    except ImportError:
        print("vecsketch.clip is not available; skipping SemanticLoss")
    else:
        tower = create_visual("RN50")
        video = torch.rand(6, 3, 224, 224, generator=g)
        sem = SemanticLoss(tower, num_augs=1, frames_per_step=2, generator=g)  # CPU default-ish
        frames = sem.sample_frames(6)  # render only these frames
        rendered = torch.ones(len(frames), 3, 224, 224, requires_grad=True)
        for step in range(2):
            t0 = time.perf_counter()
            value = sem(LossContext(rendered=rendered, targets=video[frames], frames=frames))
            value.backward()
            print(
                f"SemanticLoss step {step}: {float(value.detach()):.4f} in "
                f"{time.perf_counter() - t0:.2f} s; {sem.stats}"
            )
        ref = SemanticLoss.reference(tower)  # 22 frames x (plain + 4 fresh views): ~30 s a step
        print(
            f"reference: layers {ref.layer_weights}, {ref.num_augs} augs, "
            f"{ref.frames_per_step} frames/step, embedding weight {ref.embedding_weight}"
        )

    # --- the fallback moves strokes onto the target's edges ---------------------------------
    target = torch.ones(1, 3, 96, 96)
    target[..., 30:66, 30:66] = 0.1  # a dark square: its outline is the edge
    e = edge_map(target)
    print(f"edge_map: {tuple(e.shape)}, {(e > 0.5).sum()} strong edge pixels")
    fallback = EdgeStructureLoss()
    centres = torch.tensor([[15.0, 48.0], [48.0, 12.0], [80.0, 80.0]], requires_grad=True)
    opt = torch.optim.Adam([centres], lr=1.0)
    for _ in range(80):
        opt.zero_grad()
        fallback(rendered=gaussian_strokes(centres, 96), targets=target).backward()
        opt.step()
    c = centres.detach()
    edge_dist = torch.minimum((c - 30).abs(), (c - 66).abs()).min(dim=1).values
    print(
        f"EdgeStructureLoss: dots moved to {c.round().tolist()}, distance to the outline "
        f"{edge_dist.tolist()} px; ink sum {float(ink_map(gaussian_strokes(c, 96)).sum()):.1f}"
    )


if __name__ == "__main__":
    main()

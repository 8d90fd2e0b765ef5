"""Every public function of vecsketch.init on a synthetic clip with known motion.

The clip is a textured square drifting right and growing; its "atlas" is the analytic map from
frame pixels to the square's own coordinates, so the warm-up can be checked against the truth.

    python examples/init_strokes.py                 # prints a summary
    python examples/init_strokes.py --out out/init  # also writes PNGs of the maps
    python examples/init_strokes.py --blackswan     # XDoG / saliency / sampling on real frames
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from vecsketch.init import (  # noqa: E402
    clip_saliency,
    cross_frame_init,
    fallback_saliency,
    framewise_init,
    random_walk_strokes,
    sample_points,
    sampling_probabilities,
    stroke_probability,
    stroke_widths,
    warmup,
    width_scale,
    xdog,
)

T, SIZE = 6, 96


def synthetic_clip() -> tuple[torch.Tensor, torch.Tensor, Callable]:
    """Frames (T, 3, S, S), masks (T, S, S) and the mapping of a drifting, growing square."""
    g = torch.Generator().manual_seed(0)
    texture = torch.rand(3, 16, 16, generator=g)
    shift = torch.tensor([[20.0 + 4 * t, 30.0] for t in range(T)])  # top-left corner
    zoom = torch.tensor([1.0 + 0.08 * t for t in range(T)])  # square side = 32 * zoom
    ys, xs = torch.meshgrid(torch.arange(SIZE) + 0.5, torch.arange(SIZE) + 0.5, indexing="ij")
    frames, masks = [], []
    for t in range(T):
        u = (xs - shift[t, 0]) / zoom[t]  # canonical coordinates in [0, 32)
        v = (ys - shift[t, 1]) / zoom[t]
        inside = (u >= 0) & (u < 32) & (v >= 0) & (v < 32)
        tex = texture[:, (v.clamp(0, 31.9) // 2).long(), (u.clamp(0, 31.9) // 2).long()]
        frames.append(torch.where(inside, 0.15 + 0.6 * tex, torch.full_like(tex, 0.95)))
        masks.append(inside.float())

    def mapping(xy: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        ti = t.long()
        return (xy - shift[ti].to(xy.dtype)) / zoom[ti].to(xy.dtype)[..., None]

    return torch.stack(frames), torch.stack(masks), mapping


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--out", default=None, help="folder for PNGs of the maps")
    p.add_argument("--blackswan", action="store_true", help="use the shared real clip")
    args = p.parse_args()
    g = torch.Generator().manual_seed(1)

    frames, masks, mapping = synthetic_clip()
    if args.blackswan:
        real_maps(args.out)

    # Edge map: 1 = paper, 0 = ink; CLIPasso weighs sampling by 1 - xdog.
    edges = xdog(frames)  # (T, S, S)
    print(f"xdog: {tuple(edges.shape)}, ink fraction {(edges < 0.5).float().mean():.3f}")

    # Saliency without weights (mask-restricted edge density) and CLIP's on a ViT tower.
    sal = fallback_saliency(frames, masks)
    print(f"fallback_saliency: {tuple(sal.shape)} in [{sal.min():.2f}, {sal.max():.2f}]")
    try:
        from vecsketch.clip import create_visual

        vit = create_visual("ViT-B/32")  # random weights: runs, but the map means nothing
        print(f"clip_saliency (random ViT-B/32): {tuple(clip_saliency(frames[0], vit).shape)}")
    except ImportError:
        vit = None

    # Scores, probabilities and sampled start points of frame 0.
    scores = stroke_probability(frames, masks=masks)  # saliency * (1 - xdog) * mask
    probs = sampling_probabilities(scores[0], temperature=0.3)
    pts = sample_points(scores[0], 10, temperature=0.3, generator=g)
    print(f"sample_points: {tuple(pts.shape)}; max p = {probs.max():.4f}; first {pts[0].tolist()}")
    print(f"random_walk_strokes: {tuple(random_walk_strokes(pts, height=SIZE, width=SIZE).shape)}")

    # Cross-frame initialisation, then the warm-up through the (analytic) atlas.
    src, src_frames, points = cross_frame_init(frames, 16, masks=masks, generator=g)
    warm = warmup(points, mapping, src, src_frames, steps=300, progress=False)
    uv = mapping(src, src_frames.view(-1, 1).expand(16, 4))
    zoom = torch.tensor([1.0 + 0.08 * t for t in range(T)])
    shift = torch.tensor([[20.0 + 4 * t, 30.0] for t in range(T)])
    truth = uv[None] * zoom.view(T, 1, 1, 1) + shift.view(T, 1, 1, 2)
    print(
        f"cross_frame_init + warmup: max error vs true motion "
        f"{(warm - truth).abs().max():.4f} px (before: {(points - truth).abs().max():.2f} px)"
    )

    # Width rule: the square grows by 1.4x over the clip, so sc goes (1/1.4)^(1/3) -> 1.
    sc = width_scale(warm[:, :, 0], gamma=3.0)
    print(
        f"width_scale (paper): {[round(v, 3) for v in sc.tolist()]}, "
        f"expected first {(1 / 1.4) ** (1 / 3):.3f}"
    )
    sc_ref = width_scale(warm[:, :, 0], method="reference", generator=g)
    print(
        f"width_scale (reference, an area): first {sc_ref[0]:.3f}, "
        f"expected {(1 / 1.4) ** (2 / 3):.3f}"
    )
    widths = stroke_widths(warm, 1.5)
    print(f"stroke_widths: {tuple(widths.shape)}, frame 0 {widths[0, 0]:.3f} px")

    baseline = framewise_init(frames, 16, masks=masks, generator=g)
    print(f"framewise_init: {tuple(baseline.shape)}")

    if args.out:
        save_maps(
            args.out,
            {
                "frame0": frames[0],
                "xdog0": edges[0],
                "saliency0": sal[0],
                "scores0": scores[0] / scores[0].max(),
            },
        )


def save_maps(folder: str, maps: dict[str, torch.Tensor]) -> None:
    from PIL import Image

    os.makedirs(folder, exist_ok=True)
    for name, m in maps.items():
        arr = (m.clamp(0, 1) * 255).round().to(torch.uint8)
        arr = arr.permute(1, 2, 0) if arr.dim() == 3 else arr
        Image.fromarray(arr.numpy()).save(os.path.join(folder, f"{name}.png"))
    print(f"wrote {len(maps)} PNGs to {folder}")


def real_maps(out: str | None) -> None:
    """XDoG, fallback saliency and samples on the shared blackswan frame 0 (if present)."""
    import numpy as np
    from PIL import Image

    from vecsketch.data import shared_data_path

    root = shared_data_path("blackswan")
    im = np.array(Image.open(root / "frames" / "00000.jpg").convert("RGB").resize((224, 224)))
    mk = np.array(Image.open(root / "masks" / "00000.png").convert("L").resize((224, 224)))
    frame = torch.from_numpy(im).permute(2, 0, 1).float() / 255
    mask = torch.from_numpy(mk).float() / 255
    scores = stroke_probability(frame[None], masks=mask[None])[0]
    pts = sample_points(scores, 64, generator=torch.Generator().manual_seed(0))
    print(
        f"blackswan: {pts.shape[0]} points, all on the swan: "
        f"{bool((mask[(pts[:, 1] - 0.5).long(), (pts[:, 0] - 0.5).long()] > 0).all())}"
    )
    if out:
        save_maps(
            out,
            {
                "swan": frame,
                "swan_xdog": xdog(frame),
                "swan_saliency": fallback_saliency(frame, mask),
            },
        )


if __name__ == "__main__":
    main()

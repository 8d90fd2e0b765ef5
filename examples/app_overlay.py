"""The sketch over the original frames, and over another background (a clean plate, a still).

    python examples/app_overlay.py                 # writes out/app_overlay/, ~3 s on 2 cores
    python examples/app_overlay.py --docs          # also docs/images/app_overlay.png

``overlay_frames`` draws the sketch over the clip it came from (``opacity`` scales the strokes'
alpha); ``on_background`` over any frames (T, 3, H, W) or still image (3, H, W). The "plate"
here is a crude inpainting of the synthetic clip: per pixel, the median of the frames in which
the object does not cover it (the object moves, so most pixels are uncovered at some point;
the rest take the median of everything). Picture rows: overlay | overlay at 50% | on the plate |
on a paper-like still, for three frames.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from vecsketch import export  # noqa: E402
from vecsketch.data import demo_sketch, synthetic_clip  # noqa: E402
from vecsketch.video import write_image  # noqa: E402


def clean_plate(frames: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """(T, 3, H, W), (T, 1, H, W) bool -> (3, H, W): per-pixel median of uncovered frames."""
    free = torch.where(~masks, frames, torch.nan)
    plate = free.nanmedian(0).values
    return torch.where(torch.isnan(plate), frames.median(0).values, plate)


def paper(h: int, w: int, seed: int = 0) -> torch.Tensor:
    """A warm, slightly grainy still (3, H, W)."""
    g = torch.Generator().manual_seed(seed)
    grain = torch.nn.functional.avg_pool2d(torch.rand(1, 1, h, w, generator=g), 3, 1, 1)[0]
    return (torch.tensor([0.97, 0.93, 0.84])[:, None, None] - 0.06 * grain).clamp(0, 1)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", type=Path, default=Path("out/app_overlay"))
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--size", type=int, default=112)
    ap.add_argument("--docs", action="store_true", help="also write docs/images/app_overlay.png")
    args = ap.parse_args()

    clip = synthetic_clip(frames=args.frames, size=args.size, seed=0)
    video = export.recolor(demo_sketch(clip), "white")  # light ink reads on the dark plate too
    video = export.scale_widths(video, 1.5)
    plate = clean_plate(clip.frames, clip.masks)
    results = {
        "overlay": export.overlay_frames(video, clip),
        "overlay_half": export.overlay_frames(video, clip, opacity=0.5),
        "on_plate": export.on_background(export.recolor(video, "black"), plate),
        "on_paper": export.on_background(
            export.recolor(video, "navy"), paper(clip.height, clip.width)
        ),
    }
    frames = [0, args.frames // 2, args.frames - 1]
    gap = 4
    rows = []
    for t in frames:
        tiles = [r[t] for r in results.values()]
        g = torch.ones(3, clip.height, gap)
        rows.append(torch.cat([x for tile in tiles for x in (tile, g)][:-1], 2))
    g = torch.ones(3, gap, rows[0].shape[2])
    picture = torch.cat([x for r in rows for x in (r, g)][:-1], 1)

    args.out.mkdir(parents=True, exist_ok=True)
    written = [
        export.write_webm(r, args.out / f"{k}.webm", fps=video.fps) for k, r in results.items()
    ]
    written.append(write_image(args.out / "plate.png", plate))
    written.append(write_image(args.out / "app_overlay.png", picture))
    if args.docs:
        written.append(
            write_image(
                Path(__file__).resolve().parents[1] / "docs/images/app_overlay.png", picture
            )
        )
    for p in written:
        print(p)


if __name__ == "__main__":
    main()

"""Resize a sketch video as vectors, and scale its stroke widths.

    python examples/app_resize.py                  # writes out/app_resize/, ~2 s on 2 cores
    python examples/app_resize.py --docs           # also docs/images/app_resize.png, app_widths.png

``resize`` scales control points and widths (nothing is resampled), so the 3x sketch is as sharp
as the original; rendering the original and enlarging the pixels is shown beside it. With a new
aspect ratio x and y scale separately. ``scale_widths`` multiplies widths only (a float, or one
factor per stroke / per stroke and frame). Writes the resized SVGs and the pictures.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from vecsketch import export  # noqa: E402
from vecsketch.data import demo_sketch, synthetic_clip  # noqa: E402
from vecsketch.video import write_image  # noqa: E402


def hstack(images, gap=4):
    h = max(im.shape[1] for im in images)
    padded = [F.pad(im, (0, 0, 0, h - im.shape[1]), value=1.0) for im in images]
    g = torch.ones(3, h, gap)
    return torch.cat([x for im in padded for x in (im, g)][:-1], 2)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", type=Path, default=Path("out/app_resize"))
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--scale", type=float, default=3.0)
    ap.add_argument(
        "--docs", action="store_true", help="also write the pictures under docs/images/"
    )
    args = ap.parse_args()

    clip = synthetic_clip(frames=args.frames, size=args.size, seed=0)
    video = demo_sketch(clip)
    big = export.resize(video, scale=args.scale)  # vector: points and widths times scale
    wide = export.resize(video, height=video.height, width=2 * video.width)  # new aspect ratio
    t = args.frames // 2

    # Zoom on the centre: enlarged pixels against the vector resize.
    small = export.render(video, [t])[0]
    pixels = F.interpolate(small[None], scale_factor=args.scale, mode="nearest")[0]
    vector = export.render(big, [t])[0]
    q = vector.shape[1] // 2
    resize_img = hstack([pixels[:, q // 2 : q // 2 + q, q // 2 : q // 2 + q],
                         vector[:, q // 2 : q // 2 + q, q // 2 : q // 2 + q]])  # fmt: skip
    widths_img = hstack([export.render(export.scale_widths(video, f), [t], scale=1.5)[0]
                         for f in (0.5, 1.0, 2.5)] + [export.render(wide, [t])[0]])  # fmt: skip

    args.out.mkdir(parents=True, exist_ok=True)
    written = [export.animated_svg(big, args.out / "resized.svg"),
               export.animated_svg(wide, args.out / "wide.svg"),
               write_image(args.out / "app_resize.png", resize_img),
               write_image(args.out / "app_widths.png", widths_img)]  # fmt: skip
    if args.docs:
        docs = Path(__file__).resolve().parents[1] / "docs/images"
        written += [write_image(docs / "app_resize.png", resize_img),
                    write_image(docs / "app_widths.png", widths_img)]  # fmt: skip
    print(
        f"canvas {video.height}x{video.width} -> {big.height}x{big.width} and {wide.height}x{wide.width}"
    )
    for p in written:
        print(p)


if __name__ == "__main__":
    main()

"""Fill the closed and self-intersecting strokes of a sketch video with a colour.

    python examples/app_fill.py                    # writes out/app_fill/, ~2 s on 2 cores
    python examples/app_fill.py --docs             # also docs/images/app_fill.png

``fill_closed`` finds strokes whose end points meet (within ``--tolerance`` stroke widths) or
that cross themselves, in at least half of the frames, and records a fill for each in
``video.meta["fills"]``. The animated SVG carries them as ``fill``/``fill-rule``; our previews
paint them with ``vecsketch.export.fill_raster``. Picture: top row even-odd, bottom row nonzero
(they differ only where a region is wound twice), three frames each.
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


def grid(rows, gap=4):
    def join(images, dim):
        shape = list(images[0].shape)
        shape[dim] = gap
        g = torch.ones(shape)
        return torch.cat([x for im in images for x in (im, g)][:-1], dim)

    return join([join(list(r), 2) for r in rows], 1)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", type=Path, default=Path("out/app_fill"))
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--color", default="#ffcc33")
    ap.add_argument("--tolerance", type=float, default=1.0, help="end point gap, in stroke widths")
    ap.add_argument("--docs", action="store_true", help="also write docs/images/app_fill.png")
    args = ap.parse_args()

    clip = synthetic_clip(frames=args.frames, size=args.size, seed=0)
    video = demo_sketch(clip)
    closed = export.closed_strokes(video, tolerance=args.tolerance)  # (T, N) bool
    print("closed in how many frames, per stroke:", closed.sum(0).tolist())
    evenodd = export.fill_closed(video, args.color, tolerance=args.tolerance)
    nonzero = export.fill_closed(video, args.color, tolerance=args.tolerance, rule="nonzero")
    print("fills:", evenodd.meta["fills"])

    frames = [0, args.frames // 2, args.frames - 1]
    picture = grid([export.render(v, frames) for v in (evenodd, nonzero)])
    args.out.mkdir(parents=True, exist_ok=True)
    written = [export.animated_svg(evenodd, args.out / "filled.svg"),
               evenodd.save(args.out / "filled.npz"),  # fills travel in meta, losslessly
               export.write_gif(evenodd, args.out / "filled.gif", scale=2.0),
               write_image(args.out / "app_fill.png", picture)]  # fmt: skip
    if args.docs:
        written.append(
            write_image(Path(__file__).resolve().parents[1] / "docs/images/app_fill.png", picture)
        )
    for p in written:
        print(p)


if __name__ == "__main__":
    main()

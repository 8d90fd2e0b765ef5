"""Recolour a sketch video: one colour for every stroke, or one per stroke.

    python examples/app_recolor.py                 # writes out/app_recolor/, ~2 s on 2 cores
    python examples/app_recolor.py --docs          # also docs/images/app_recolor.png

The sketch is a stand-in that follows the synthetic clip's object exactly
(``vecsketch.data.demo_sketch``). ``recolor`` only touches ``colors``: a 3-component
colour keeps every stroke's opacity, 4 components set it. Writes the recoloured animated SVGs
and a picture: original | one colour | a colour per stroke, for three frames (rows).
"""

from __future__ import annotations

import argparse
import colorsys
import os
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from vecsketch import export  # noqa: E402
from vecsketch.data import demo_sketch, synthetic_clip  # noqa: E402
from vecsketch.video import write_image  # noqa: E402


def sheet(videos, frames, scale, gap=4):
    """Rows = frames, columns = videos: (3, H', W') with white gaps."""
    rows = []
    for t in frames:
        tiles = [export.render(v, [t], scale=scale)[0] for v in videos]
        g = torch.ones(3, tiles[0].shape[1], gap)
        rows.append(torch.cat([x for tile in tiles for x in (tile, g)][:-1], 2))
    g = torch.ones(3, gap, rows[0].shape[2])
    return torch.cat([x for r in rows for x in (r, g)][:-1], 1)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", type=Path, default=Path("out/app_recolor"))
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--color", default="#1f77b4", help="the one colour (default %(default)s)")
    ap.add_argument("--docs", action="store_true", help="also write docs/images/app_recolor.png")
    args = ap.parse_args()

    clip = synthetic_clip(frames=args.frames, size=args.size, seed=0)
    video = demo_sketch(clip, chords=4)
    one = export.recolor(video, args.color)  # RGB only: each stroke keeps its opacity
    n = video.num_strokes
    rainbow = torch.tensor([colorsys.hsv_to_rgb(i / n, 0.85, 0.85) for i in range(n)])
    per_stroke = export.recolor(video, rainbow)  # (N, 3): one colour per stroke

    args.out.mkdir(parents=True, exist_ok=True)
    written = [export.animated_svg(v, args.out / f"{name}.svg")
               for name, v in (("original", video), ("one_colour", one), ("per_stroke", per_stroke))]  # fmt: skip
    frames = [0, args.frames // 2, args.frames - 1]
    written.append(
        write_image(args.out / "app_recolor.png", sheet([video, one, per_stroke], frames, 1.0))
    )
    if args.docs:
        written.append(write_image(Path(__file__).resolve().parents[1] / "docs/images/app_recolor.png",
                                   sheet([video, one, per_stroke], frames, 1.0)))  # fmt: skip
    for p in written:
        print(p)


if __name__ == "__main__":
    main()

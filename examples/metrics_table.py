"""Score a few sketch videos of the synthetic clip (and optionally the real blackswan clip).

Sketches with known defects show what each metric sees:

- "perfect": strokes attached to the object (control points moved by the true affines);
- "jitter 0.5 px" / "jitter 2 px": the same plus random per-frame noise on every control point;
- "static": frame 0's strokes never move;
- "Canny": the Canny-edges-per-frame baseline.

    python examples/metrics_table.py            # synthetic clip, exact motion
    python examples/metrics_table.py --real     # also blackswan with optical flow (shared data)
"""

from __future__ import annotations

import argparse
import math
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from vecsketch.data import synthetic_clip  # noqa: E402
from vecsketch.metrics import canny_sketch, default_motion, evaluate, format_table  # noqa: E402
from vecsketch.sketch_video import SketchVideo  # noqa: E402
from vecsketch.video import Clip  # noqa: E402


def object_strokes(n: int, seed: int = 0) -> torch.Tensor:
    """(n, 4, 2) short random strokes near the centre of the object's own coordinates."""
    g = torch.Generator().manual_seed(seed)
    ang = torch.rand(n, generator=g, dtype=torch.float64) * 2 * math.pi
    rad = 0.25 * torch.rand(n, generator=g, dtype=torch.float64).sqrt()
    centre = torch.stack((rad * ang.cos(), rad * ang.sin()), -1)[:, None]
    return centre + (torch.rand(n, 4, 2, generator=g, dtype=torch.float64) * 2 - 1) * 0.14


def attached(clip: Clip, u: torch.Tensor) -> torch.Tensor:
    """Control points (T, n, 4, 2) at A_t u: strokes that move exactly with the object."""
    a = clip.foreground_affine
    return torch.einsum("tij,nkj->tnki", a[:, :, :2], u) + a[:, None, None, :, 2]


def video(clip: Clip, points: torch.Tensor, width: float = 2.0) -> SketchVideo:
    t, n = points.shape[:2]
    colors = torch.tensor([[0.0, 0.0, 0.0, 1.0]]).expand(n, 4)
    return SketchVideo(points.float(), torch.full((t, n), width), colors, clip.height, clip.width)


def synthetic_rows() -> list[dict]:
    clip = synthetic_clip(frames=24, size=128, seed=0)
    motion = default_motion(clip)  # exact affines: computed once, shared by every method
    pts = attached(clip, object_strokes(24))
    g = torch.Generator().manual_seed(1)
    noise = torch.randn(pts.shape, generator=g, dtype=torch.float64)
    sketches = {
        "perfect": pts,
        "jitter 0.5 px": pts + 0.5 * noise,
        "jitter 2 px": pts + 2.0 * noise,
        "static": pts[:1].expand_as(pts),
    }
    rows = [{"method": k, **evaluate(video(clip, p), clip, motion=motion)}
            for k, p in sketches.items()]  # fmt: skip
    rows.append({"method": "Canny", **evaluate(canny_sketch(clip), clip, motion=motion)})
    return rows


def real_rows() -> list[dict]:
    from vecsketch.data import shared_data_path
    from vecsketch.video import load_clip

    root = shared_data_path("blackswan")
    clip = load_clip(root / "frames", root / "masks", max_frames=24, crop="mask", size=224)
    motion = default_motion(clip)  # DIS optical flow, consistency-masked, cached on disk
    canny = canny_sketch(clip)
    rows = [{"method": "Canny", **evaluate(canny, clip, motion=motion)}]
    # Frame 0's Canny edges held still: coherent with itself, wrong as soon as the swan moves.
    rows.append({"method": "Canny frame 0 held", **evaluate(canny[:1].expand_as(canny), clip,
                                                            motion=motion)})  # fmt: skip
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--real", action="store_true", help="also score the blackswan clip")
    args = parser.parse_args()
    print("synthetic clip (24 frames, 128 px), ground-truth motion")
    print(format_table(synthetic_rows()))
    if args.real:
        print("\nblackswan (24 frames, 224 px), optical flow")
        print(format_table(real_rows()))


if __name__ == "__main__":
    main()

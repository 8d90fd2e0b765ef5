"""The hard-motion pieces composed by hand, outside ``VideoSketcher``: a sketch video in 60 lines.

    python examples/hard_motion_pieces.py --out out/hard_motion        # ~30 s on 2 cores
    python examples/hard_motion_pieces.py --clip dog --frames 16       # a shared DAVIS clip

What ``VideoSketcher`` does by default (docs/method.md §12), step by step with the public pieces:

1. ``compute_flow`` + ``motion_from_flow``: forward-backward checked optical flow, extended
   from the masks (an outline stroke moves with the object);
2. ``cross_frame_init(kind="contours")`` samples strokes on contours, ``track_strokes`` carries
   each from its source frame to every frame along the flow, ``stroke_widths`` is the width rule;
3. the loss: ``EdgeStructureLoss`` (per frame) + ``MotionConsistencyLoss``, ``ObjectRegionLoss``,
   ``StrokeShapeLoss`` (on the points), each step evaluated by ``backward_step`` in chunks of
   frames (the gradients equal one big step's);
4. ``reanchor_strokes`` once, half-way: strokes that draw no contour move to an uncovered one;
5. ``stroke_visibility``: strokes fade where they draw no contour;
6. the metrics (``vecsketch.metrics``): flicker, jitter, chamfer and edge recall, on-object.

Writes ``sketch.svg`` (animated), ``sheet.png`` (input | sketch, first / middle / last frame)
and prints the metrics.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from vecsketch import SketchVideo, render_strokes  # noqa: E402
from vecsketch.contours import contour_map  # noqa: E402
from vecsketch.export import animated_svg  # noqa: E402
from vecsketch.flow import compute_flow  # noqa: E402
from vecsketch.init import (  # noqa: E402
    cross_frame_init,
    reanchor_strokes,
    stroke_widths,
    track_strokes,
)
from vecsketch.losses import (  # noqa: E402
    CombinedLoss,
    EdgeStructureLoss,
    LossContext,
    MotionConsistencyLoss,
    ObjectRegionLoss,
    StrokeShapeLoss,
    backward_step,
    distance_to_region,
)
from vecsketch.metrics import evaluate, format_table, motion_from_flow  # noqa: E402
from vecsketch.video import write_image  # noqa: E402
from vecsketch.visibility import stroke_visibility  # noqa: E402


def load(name: str, frames: int, size: int):
    if name == "synthetic":
        from vecsketch.data import synthetic_clip

        return synthetic_clip(frames=frames, size=size)
    from vecsketch.data import shared_data_path
    from vecsketch.video import load_clip

    root = shared_data_path(name)
    return load_clip(root / "frames", root / "masks", max_frames=frames, crop="mask", size=size)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", type=Path, default=Path("out/hard_motion"))
    ap.add_argument("--clip", default="synthetic", help="synthetic, or a clip of ../shared/data")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--strokes", type=int, default=24)
    ap.add_argument("--steps", type=int, default=60)
    args = ap.parse_args()
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)

    clip = load(args.clip, args.frames, args.size)
    T, _, H, W = clip.frames.shape
    m = clip.masks.to(clip.frames.dtype)
    targets = clip.frames * m + (1 - m)  # the paper's targets: white outside the object

    # 1. motion
    motion = motion_from_flow(compute_flow(clip, cache=False), clip.masks)
    # 2. initial strokes: on contours, tracked to every frame; widths by the width rule
    length = 0.08 * max(H, W)
    src, src_frames, _ = cross_frame_init(targets, args.strokes, masks=clip.masks, kind="contours",
                                          length=0.08, generator=g)  # fmt: skip
    points, _ = track_strokes(src, src_frames, motion)
    widths = stroke_widths(points, 1.5, generator=g)  # (T, N)
    # 3. the loss: a per-frame term and the terms on the points alone
    frame_loss = CombinedLoss({"edges": EdgeStructureLoss()}, {"edges": 200.0})
    point_loss = CombinedLoss(
        {"motion": MotionConsistencyLoss(motion), "region": ObjectRegionLoss(clip.masks),
         "shape": StrokeShapeLoss(max_length=2.5 * length)},
        {"motion": 0.05, "region": 0.05, "shape": 0.05},
    )  # fmt: skip
    contours = contour_map(targets, clip.masks)  # (T, 1, H, W) what a person would draw
    distance = distance_to_region(contours > 0.5)  # px to the nearest contour

    points = points.clone().requires_grad_(True)
    opt = torch.optim.Adam([points], lr=0.5)
    black = torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(T, args.strokes, 4)

    def render(idx: torch.Tensor) -> torch.Tensor:
        return render_strokes(points[idx], widths[idx], black[idx], height=H, width=W)

    for step in range(args.steps):
        opt.zero_grad()
        frames = torch.randperm(T, generator=g)[:4].sort().values  # 4 frames per step
        ctx = LossContext(points=points, widths=widths, step=step)
        res = backward_step(ctx, frame_loss=frame_loss, point_loss=point_loss, render=render,
                            targets=targets, frames=frames, frames_per_chunk=2)  # fmt: skip
        opt.step()
        if step == args.steps // 2:  # 4. re-anchoring
            with torch.no_grad():
                drawn = render(torch.arange(T))
                moved = reanchor_strokes(points.detach(), contours=contours, distance=distance,
                                         ink=1 - drawn.mean(1, keepdim=True), motion=motion,
                                         length=length, generator=g)  # fmt: skip
                points.copy_(moved.points)
            print(f"step {step}: loss {res.total:.2f}; re-anchored strokes {moved.replaced.tolist()}")

    # 5. visibility, then the sketch video
    points = points.detach()
    shown = widths * stroke_visibility(points, distance)
    colors = black[0].clone()
    video = SketchVideo(points, shown, colors, H, W, clip.fps, {})
    args.out.mkdir(parents=True, exist_ok=True)
    animated_svg(video, args.out / "sketch.svg")
    idx = [0, T // 2, T - 1]
    sketch = video.render(idx)
    sheet = torch.ones(3, 3 * H + 8, 2 * W + 4)
    for r, t in enumerate(idx):
        sheet[:, r * (H + 4) : r * (H + 4) + H, :W] = clip.frames[t]
        sheet[:, r * (H + 4) : r * (H + 4) + H, W + 4 :] = sketch[r]
    write_image(args.out / "sheet.png", sheet)
    # 6. the metrics
    row = {"method": "pieces", **evaluate(video, clip, motion=motion)}
    print(format_table([row], columns=["flicker", "jitter", "chamfer", "edge_recall",
                                       "on_object_worst"]))  # fmt: skip
    print(f"wrote {args.out / 'sketch.svg'} and {args.out / 'sheet.png'}")


if __name__ == "__main__":
    main()

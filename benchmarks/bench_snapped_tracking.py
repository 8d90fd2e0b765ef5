"""An experiment, not a library option: tracking corrected by the contours at every step.

    python benchmarks/bench_snapped_tracking.py --clips dog horsejump-high dance-twirl --radius 3 6

:func:`vecsketch.init.track_strokes` chains each stroke along the flow from its source frame to
every other frame. A stroke on a thin, fast part (a leg) drifts off it wherever the flow is wrong,
and every later frame inherits the drift. Here each step of the chain is followed by a
correction: the stroke is translated by the mean offset from its samples to their nearest
contour pixel in the frame it lands in (the sketcher's own contour maps), over the samples
within ``radius`` px of a contour (a stroke far from every contour is left alone). Translation
only: the stroke keeps its shape.

The fit is the defaults' in every other respect, with the corrected tracking wherever the
sketcher tracks (the initial strokes and the re-anchoring; the sketcher imports
``track_strokes`` from ``vecsketch.init.tracking`` when it calls it, which this script swaps for
the duration of each fit). It is judged on issue 16's targets 1 and 4 beside the defaults and
the frame-wise baseline of the same run (``bench_tradeoff.judge``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bench_raster import PeakRSS  # noqa: E402
from bench_tradeoff import judge  # noqa: E402
from bench_video import (  # noqa: E402
    CLIPS,
    FLOWS,
    RECEDING,
    add_fit_options,
    load,
    settings,
    sketcher_contours,
    trained_atlas,
)


def nearest_contour(maps: torch.Tensor) -> torch.Tensor:
    """(T, H, W, 2) xy (pixel centres) of the nearest contour pixel of each frame's map."""
    from scipy.ndimage import distance_transform_edt

    out = []
    for m in maps[:, 0].cpu().numpy() < 0.5:
        _, (iy, ix) = distance_transform_edt(m, return_indices=True)
        out.append(torch.from_numpy(np.stack([ix, iy], -1)).double() + 0.5)
    return torch.stack(out)


@contextlib.contextmanager
def snapped_tracking(maps: torch.Tensor, distance: torch.Tensor, radius: float):
    """``vecsketch.init.tracking.track_strokes`` with the correction, inside the block."""
    import vecsketch.init.tracking as tracking
    from vecsketch.bezier import evaluate
    from vecsketch.flow import sample_bilinear

    near = nearest_contour(maps)
    dist = distance[:, 0].double().cpu()
    s = torch.linspace(0, 1, 8, dtype=torch.float64)
    original = tracking.track_strokes

    def snap(strokes: torch.Tensor, t: int) -> torch.Tensor:  # (M, 4, 2) in frame t
        p = strokes.double()
        xy = evaluate(p, s)
        h, w = dist.shape[1:]
        ix = xy[..., 0].floor().clamp(0, w - 1).long()
        iy = xy[..., 1].floor().clamp(0, h - 1).long()
        d = dist[t][iy, ix]
        ok = (d <= radius) & (d > 0)
        offset = ((near[t][iy, ix] - xy) * ok[..., None]).sum(1) / ok.sum(1).clamp_min(1)[..., None]
        return (p + offset[:, None, :]).to(strokes.dtype)

    def track(source_points, source_frames, motion):
        points, known = original(source_points, source_frames, motion)  # checks, and ``known``
        fr = source_frames.long()
        t_count, n = points.shape[:2]
        for t in range(t_count - 1):  # forwards from each source frame, corrected at each step
            which = (fr <= t).nonzero().flatten()
            if which.numel():
                moved, _ = motion.map_points(t, points[t, which].reshape(-1, 2))
                points[t + 1, which] = snap(moved.reshape(-1, 4, 2), t + 1)
        for t in range(t_count - 1, 0, -1):  # backwards
            which = (fr >= t).nonzero().flatten()
            if which.numel():
                xy = points[t, which].reshape(1, -1, 2)
                moved = xy + sample_bilinear(motion.backward[t - 1 : t].to(xy.dtype), xy)
                points[t - 1, which] = snap(moved.reshape(-1, 4, 2), t - 1)
        points[fr, torch.arange(n)] = source_points
        return points, known

    tracking.track_strokes = track
    try:
        yield
    finally:
        tracking.track_strokes = original


def run_clip(name: str, args) -> list[dict]:
    from vecsketch import VideoSketcher
    from vecsketch.metrics import canny_sketch, default_motion, evaluate

    clip = load(name, args.quick)
    cfg = settings(args.quick, args.steps)
    print(f"\n== {name}: {clip.num_frames} frames {clip.height}x{clip.width}", flush=True)
    atlas = trained_atlas(name, clip, cfg, args.atlas_cache, args.quick, {})
    motion = default_motion(clip)
    canny = evaluate(canny_sketch(clip), clip, motion=motion, flows=FLOWS)
    steadier = {f: float(canny[f"flicker_{f}"]) for f in FLOWS}
    contours = sketcher_contours(clip)
    runs = [("frame-wise", None), ("defaults", None)] + [(f"corrected, r = {r:g} px", r) for r in args.radius]
    rows, fw = [], None
    for label, radius in runs:
        run_cfg = cfg.replace(frame_wise=True) if label == "frame-wise" else cfg
        block = snapped_tracking(contours.maps, contours.distance, radius) if radius else contextlib.nullcontext()
        with block, PeakRSS() as mem:
            t = time.perf_counter()
            video = VideoSketcher(run_cfg).fit(clip, atlas=None if run_cfg.frame_wise else atlas)
            seconds = time.perf_counter() - t
        ev = evaluate(video, clip, motion=motion, flows=FLOWS)
        row = dict(clip=name, run=label, radius=radius, seconds=seconds, peak_mb=mem.mb,
                   **{k: float(v) for k, v in ev.items()})  # fmt: skip
        if fw is None:
            fw = row
        else:
            judge(row, fw, steadier)
        rows.append(row)
        tail = "" if "both" not in row else (
            f" | flicker/Canny DIS {row['flicker_dis_ratio']:.2f} FB {row['flicker_farneback_ratio']:.2f}"
            f" chamfer {row['chamfer_ratio']:.2f}x recall {row['recall_ratio']:.2f}x worst {row['worst_recall_ratio']:.2f}x")  # fmt: skip
        print(f"  {label:<22} flicker DIS {row['flicker_dis']:.3f} FB {row['flicker_farneback']:.3f} chamfer "
              f"{row['chamfer']:.3f} {seconds:4.0f} s {mem.mb:4.0f} MB" + tail, flush=True)  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clips", nargs="*", default=["dog", "horsejump-high", "dance-twirl"],
                    choices=CLIPS + tuple(RECEDING))  # fmt: skip
    ap.add_argument("--radius", nargs="*", type=float, default=[3.0, 6.0], help="correction radii, px")
    add_fit_options(ap)
    ap.add_argument("--json", help="write the rows as JSON")
    args = ap.parse_args()
    if any(r <= 0 for r in args.radius):
        ap.error("--radius values must be > 0")
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", message="no CLIP weights")
    rows = [r for name in args.clips for r in run_clip(name, args)]
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(dict(time=time.strftime("%Y-%m-%d %H:%M:%S"), load=os.getloadavg(),
                                                   rows=rows), indent=1))  # fmt: skip
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

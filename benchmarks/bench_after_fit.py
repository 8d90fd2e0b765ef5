"""After the fit: how far the visibility rule and path smoothing move flicker and fidelity.

    python benchmarks/bench_flicker_sources.py --clips horsejump-high --save out/videos   # first
    python benchmarks/bench_after_fit.py --clips horsejump-high --videos out/videos

Reads the sketches that ``bench_flicker_sources.py --save`` wrote (ours with the widths before
the fade, and the frame-wise baseline) and changes only what happens after the optimisation,
keeping the control points the fit made:

- the visibility fade (:func:`~vecsketch.visibility.stroke_visibility`'s rule) redone with other
  settings: no minimum with the raw value, a longer smoothing, gaps of a few frames closed (a
  grey closing along time), other thresholds; and no fade at all;
- the control points' paths smoothed along the flow the sketcher follows (DIS): each point moves
  a step towards where the flow carries its twins from the neighbouring frames, for some
  iterations (a Jacobi smoother), the visibility recomputed on the moved points.

Printed per variant: flicker with DIS and Farneback, visible-stroke jitter, chamfer, recall and
worst-frame recall, each fidelity number also over the frame-wise baseline's. Reading it: a
variant that lowers the Farneback flicker without costing chamfer would be a fix; one that only
lowers DIS is following that flow's errors.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from bench_raster import PeakRSS  # noqa: E402
from bench_video import CLIPS, RECEDING, load, sketcher_contours  # noqa: E402

#: name -> the fade rule's settings (threshold, softness and sigma as in stroke_visibility;
#: "smooth": the smoothed value alone instead of its minimum with the raw one; close/open: a
#: grey closing/opening along time over 2k + 1 frames, before the smoothing).
VISIBILITY = {
    "defaults": {},
    "no minimum with the raw value": dict(mode="smooth"),
    "smoothing over 4 frames": dict(sigma=4.0),
    "gaps of 2 frames closed": dict(close=2),
    "gaps of 4 frames closed": dict(close=4),
    "closed 2, opened 1": dict(close=2, open_=1),
    "threshold 4 px": dict(threshold=4.0),
    "threshold 2 px": dict(threshold=2.0),
    "closed 2, threshold 2.5 px": dict(close=2, threshold=2.5),
}
#: (step, iterations) of the path smoother.
SMOOTHING = ((0.25, 1), (0.25, 3), (0.25, 6), (0.4, 10), (0.45, 25))


def _along_time(a: torch.Tensor, fn, k: int) -> torch.Tensor:
    x = a.t()[:, None]  # (N, 1, T): each stroke along time, ends replicated
    x = torch.cat([x[..., :1].expand(-1, -1, k), x, x[..., -1:].expand(-1, -1, k)], -1)
    return fn(x)[:, 0].t()


def visibility(distance: torch.Tensor, *, threshold=3.0, softness=1.0, sigma=2.0, mode="min",
               close=0, open_=0) -> torch.Tensor:  # fmt: skip
    """(T, N) in [0, 1] from the strokes' mean contour distance (T, N), stroke_visibility's rule
    with the variations above."""
    from vecsketch.imaging import gaussian_kernel1d

    def tmax(a, k):
        return _along_time(a, lambda x: F.max_pool1d(x, 2 * k + 1, 1), k)

    a = ((threshold + softness - distance) / (2 * softness)).clamp(0, 1)
    if close:
        a = -tmax(-tmax(a, close), close)
    if open_:
        a = tmax(-tmax(-a, open_), open_)
    if sigma <= 0:
        return a
    g = gaussian_kernel1d(sigma, dtype=a.dtype, device=a.device)
    r = (g.numel() - 1) // 2
    s = _along_time(a, lambda x: F.conv1d(x, g.view(1, 1, -1)), r)
    return torch.minimum(a, s) if mode == "min" else s


def smooth_paths(points: torch.Tensor, motion, step: float, iterations: int) -> torch.Tensor:
    """(T, N, 4, 2) moved ``step`` of the way towards the flow's predictions from frames t-1
    (forward) and t+1 (backward), where the flow is known, ``iterations`` times."""
    from vecsketch.flow import sample_bilinear

    t_count = points.shape[0]
    p = points.reshape(t_count, -1, 2).clone()
    for _ in range(iterations):
        pull = torch.zeros_like(p)
        for t in range(t_count - 1):
            moved, known = motion.map_points(t, p[t])
            pull[t + 1] += (moved - p[t + 1]) * known[:, None]
            d = sample_bilinear(motion.backward[t : t + 1].to(p.dtype), p[t + 1][None])[0]
            ok = torch.isfinite(d).all(-1)
            pull[t] += torch.where(ok[:, None], p[t + 1] + d - p[t], 0.0)
        p = p + step * pull
    return p.reshape(points.shape)


def run_clip(name: str, args) -> list[dict]:
    from vecsketch.metrics import chamfer_fidelity, default_motion, flicker_ratio, stroke_jitter
    from vecsketch.sketch_video import SketchVideo
    from vecsketch.visibility import contour_distance

    folder = Path(args.videos)
    paths = [folder / f"{name}_ours.npz", folder / f"{name}_ours.base_widths.pt", folder / f"{name}_frame-wise.npz"]
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise SystemExit(f"missing {missing}: run bench_flicker_sources.py --clips {name} --save {folder} first")
    clip = load(name, args.quick)
    ours = SketchVideo.load(paths[0])
    base = torch.load(paths[1], weights_only=True).to(torch.float64)
    frame_wise = SketchVideo.load(paths[2])
    distance = sketcher_contours(clip).distance.to(torch.float64)
    motion = default_motion(clip)
    print(f"\n== {name}: {clip.num_frames} frames {clip.height}x{clip.width}", flush=True)

    def measure(label: str, video, fw=None) -> dict:
        frames = video.render()
        fd = chamfer_fidelity(frames, clip)
        row = dict(clip=name, variant=label, flicker_dis=flicker_ratio(frames, clip, flow="dis").mean,
                   flicker_farneback=flicker_ratio(frames, clip, flow="farneback").mean,
                   jitter_visible=stroke_jitter(video.points, motion=motion, masks=clip.masks,
                                                widths=video.widths).mean,
                   chamfer=fd.mean, edge_recall=fd.mean_edge_recall, edge_recall_worst=fd.worst_edge_recall)  # fmt: skip
        if fw is not None:
            row["chamfer_ratio"] = row["chamfer"] / fw["chamfer"]
            row["recall_ratio"] = row["edge_recall"] / fw["edge_recall"]
            row["worst_recall_ratio"] = row["edge_recall_worst"] / max(fw["edge_recall_worst"], 1e-12)
        print(f"  {label:<34} DIS {row['flicker_dis']:.3f} FB {row['flicker_farneback']:.3f} "
              f"jitter {row['jitter_visible']:5.2f} chamfer {row['chamfer']:.3f}"
              + (f" ({row['chamfer_ratio']:.2f}x) recall {row['recall_ratio']:.2f}x worst "
                 f"{row['worst_recall_ratio']:.2f}x" if fw is not None else ""), flush=True)  # fmt: skip
        return row

    def with_points(points: torch.Tensor, vis: dict | None):
        p = points.to(torch.float64)
        v = torch.ones_like(base) if vis is None else visibility(contour_distance(p, distance), **vis)
        return dataclasses.replace(ours, points=p.to(ours.points), widths=(base * v).to(ours.widths))

    fw = measure("frame-wise", frame_wise)
    rows = [fw]
    for label, settings in VISIBILITY.items():
        rows.append(measure(f"visibility: {label}", with_points(ours.points, settings), fw))
    rows.append(measure("visibility: none (no fade)", with_points(ours.points, None), fw))
    for step, iterations in SMOOTHING:
        moved = smooth_paths(ours.points.detach().to(torch.float64), motion, step, iterations)
        rows.append(measure(f"paths smoothed along DIS {step} x {iterations}", with_points(moved, {}), fw))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clips", nargs="*", default=["horsejump-high"], choices=CLIPS + tuple(RECEDING))
    ap.add_argument("--videos", required=True, help="the folder bench_flicker_sources.py --save wrote")
    ap.add_argument("--quick", action="store_true", help="the clips as bench_video.py --quick loads them")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", help="write the rows as JSON")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", message="no CLIP weights")
    with PeakRSS() as mem:
        rows = [r for name in args.clips for r in run_clip(name, args)]
    print(f"\npeak memory {mem.mb:.0f} MB")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(dict(time=time.strftime("%Y-%m-%d %H:%M:%S"), load=os.getloadavg(),
                                                   peak_mb=mem.mb, rows=rows), indent=1))  # fmt: skip
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

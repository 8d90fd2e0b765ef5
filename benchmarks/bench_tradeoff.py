"""Coherence against fidelity: how far the temporal terms trade one for the other.

    python benchmarks/bench_tradeoff.py --clips dog --atlas-cache out/atlas --json out/tradeoff.json
    python benchmarks/bench_tradeoff.py --clips dog horsejump-high --scales 0 1 3.333 --seeds 0 1

Issue 10 asks, on each clip, for flicker at least 3x lower than the frame-wise sketcher's *and*
a chamfer within 1.1x of it. This script runs the library's defaults (``SketchConfig()``) with
both temporal terms - the atlas consistency ``w_consistency`` and the flow chain ``w_motion`` -
scaled together by each of ``--scales`` (0: no temporal term at all, 1: the defaults, 0.3 /
0.015; 3.333: the defaults before 2026-12-20, 1 / 0.05), beside the
frame-wise sketcher in the same run and with the same budget, and prints, per clip and seed:
flicker, jitter, chamfer (and its two one-sided terms), edge recall, both ratios to frame-wise,
and whether the point meets both targets. Everything else (tracked initialisation, re-anchoring,
visibility, region, prior, budget) is the defaults'.

Reading it: if no scale meets both targets, the defaults are not simply tuned to the wrong side
of the trade-off; the curve itself passes outside the target.
"""

from __future__ import annotations

import argparse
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

from bench_raster import PeakRSS  # noqa: E402
from bench_video import CLIPS, load, settings, trained_atlas  # noqa: E402

KEYS = ("flicker", "jitter", "chamfer", "chamfer_s2e", "chamfer_e2s", "edge_recall", "on_object_worst")


def run_clip(name: str, args) -> list[dict]:
    from vecsketch import VideoSketcher
    from vecsketch.metrics import default_motion, evaluate

    clip = load(name, args.quick)
    base = settings(args.quick, args.steps)
    print(f"\n== {name}: {clip.num_frames} frames {clip.height}x{clip.width}", flush=True)
    timings: dict = {}
    atlas = trained_atlas(name, clip, base, args.atlas_cache, args.quick, timings)
    motion = default_motion(clip)
    rows = []
    for seed in args.seeds:
        cfg = base.replace(seed=seed)
        runs = [("frame-wise", None, cfg.replace(frame_wise=True))]
        runs += [(f"x{s:.3g}", s, cfg.replace(w_consistency=s * cfg.w_consistency, w_motion=s * cfg.w_motion))
                 for s in args.scales]  # fmt: skip
        fw = None
        for label, scale, run_cfg in runs:
            with PeakRSS() as mem:
                t = time.perf_counter()
                video = VideoSketcher(run_cfg).fit(clip, atlas=None if run_cfg.frame_wise else atlas)
                seconds = time.perf_counter() - t
            ev = evaluate(video, clip, motion=motion)
            row = dict(clip=name, seed=seed, run=label, scale=scale, seconds=seconds, peak_mb=mem.mb,
                       w_consistency=run_cfg.w_consistency, w_motion=run_cfg.w_motion,
                       **{k: float(ev[k]) for k in KEYS})  # fmt: skip
            if fw is None:
                fw = row
            else:
                row["flicker_gain"] = fw["flicker"] / max(row["flicker"], 1e-12)
                row["chamfer_ratio"] = row["chamfer"] / fw["chamfer"]
                row["both"] = row["flicker_gain"] >= 3.0 and row["chamfer_ratio"] <= 1.1
            rows.append(row)
            print(_line(row), flush=True)
    return rows


def _line(r: dict) -> str:
    tail = ""
    if "flicker_gain" in r:
        tail = (f" | fw/flicker {r['flicker_gain']:5.2f} (>= 3)  chamfer/fw {r['chamfer_ratio']:4.2f}"
                f" (<= 1.1)  {'BOTH MET' if r['both'] else ''}")  # fmt: skip
    return (f"  seed {r['seed']} {r['run']:<10} w_c {r['w_consistency']:<5.3g} w_m {r['w_motion']:<6.3g}"
            f" flicker {r['flicker']:.4f} jitter {r['jitter']:6.2f} chamfer {r['chamfer']:.2f}"
            f" (s2e {r['chamfer_s2e']:.2f}, e2s {r['chamfer_e2s']:.2f}) recall {r['edge_recall']:.3f}"
            f" {r['seconds']:4.0f} s" + tail)  # fmt: skip


def table(rows: list[dict]) -> str:
    """Markdown: one row per clip and scale, means over the seeds."""
    out = ["| clip | temporal scale | w_consistency / w_motion | flicker | chamfer (s2e / e2s) px | "
           "edge recall | frame-wise / flicker (>= 3) | chamfer / frame-wise (<= 1.1) |",
           "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for clip in dict.fromkeys(r["clip"] for r in rows):
        for run in dict.fromkeys(r["run"] for r in rows if r["clip"] == clip):
            sel = [r for r in rows if r["clip"] == clip and r["run"] == run]
            m = {k: sum(r[k] for r in sel) / len(sel) for k in KEYS}
            gain = chamf = "-"
            if "flicker_gain" in sel[0]:
                gain = f"{sum(r['flicker_gain'] for r in sel) / len(sel):.2f}"
                chamf = f"{sum(r['chamfer_ratio'] for r in sel) / len(sel):.2f}"
            scale = "frame-wise" if sel[0]["scale"] is None else f"{sel[0]['scale']:g}"
            weights = "-" if sel[0]["scale"] is None else f"{sel[0]['w_consistency']:g} / {sel[0]['w_motion']:g}"
            out.append(f"| {clip} | {scale} | {weights} | {m['flicker']:.4f} | {m['chamfer']:.2f} "
                       f"({m['chamfer_s2e']:.2f} / {m['chamfer_e2s']:.2f}) | {m['edge_recall']:.3f} | "
                       f"{gain} | {chamf} |")  # fmt: skip
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clips", nargs="*", default=["dog"], choices=CLIPS)
    ap.add_argument("--scales", nargs="*", type=float, default=[0.0, 1 / 3, 1.0, 10 / 3, 10.0])
    ap.add_argument("--seeds", nargs="*", type=int, default=[0])
    ap.add_argument("--quick", action="store_true", help="short clips and budgets (minutes)")
    ap.add_argument("--steps", type=int, help="override the optimisation steps")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--atlas-cache", help="folder of trained atlases (bench_video.py's format)")
    ap.add_argument("--json", help="write the rows as JSON")
    args = ap.parse_args()
    if any(s < 0 for s in args.scales):
        ap.error("--scales must be >= 0")
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", message="no CLIP weights")
    rows = [r for name in args.clips for r in run_clip(name, args)]
    print("\n" + table(rows))
    met = [r for r in rows if r.get("both")]
    print(f"\npoints meeting both targets: {len(met)} of {sum('both' in r for r in rows)}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(dict(time=time.strftime("%Y-%m-%d %H:%M:%S"),
                                                   threads=args.threads, load=os.getloadavg(),
                                                   torch=torch.__version__, rows=rows), indent=1))  # fmt: skip
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

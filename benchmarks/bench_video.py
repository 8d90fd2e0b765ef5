"""Video benchmark: our sketches against frame-wise sketching and Canny edges, and step cost.

    python benchmarks/bench_video.py                     # synthetic clip + blackswan (~30 min)
    python benchmarks/bench_video.py --clips synthetic --quick --json out/video.json
    python benchmarks/bench_video.py --step-cost-only    # per-step time/memory at 49 x 64 x 224

Methods, all in the same run:
  ours       VideoSketcher: atlas, cross-frame initialisation, warm-up, width rule, consistency
  frame-wise the same optimiser with no atlas: independent initialisation per frame, consistency
             weight 0 ("frame-wise CLIPasso")
  canny      Canny edges of every frame (inside the dilated mask)

Metrics (vecsketch.metrics, docs/metrics.md): flicker (sketch t+1 against sketch t warped by the
motion: ground truth on the synthetic clip, optical flow on blackswan), stroke jitter, symmetric
chamfer distance to the object's Canny edges. Target: flicker >= 3x lower than frame-wise at a
chamfer within 20 % of it.

Step cost: time and peak memory of one optimisation step for 49 frames x 64 strokes at 224x224
(the reference code's setting), split into render, semantic loss, atlas (consistency) and
backward, for our CPU default (edge loss, 4 frames per step) and for the reference setting
(RN101, plain + 4 augmented views; random weights: the cost is the same), measured at 2 frames
per step and extrapolated to the reference's 22 (at 22 it needs ~19 GB; see docs/method.md).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_raster import PeakRSS  # noqa: E402


def _clip(name: str, quick: bool):
    from vecsketch.data import shared_data_path, synthetic_clip
    from vecsketch.video import load_clip

    if name == "synthetic":
        return synthetic_clip(frames=12 if quick else 24, size=96 if quick else 128)
    if name == "blackswan":
        root = shared_data_path("blackswan")
        return load_clip(root / "frames", masks=root / "masks", crop="mask", size=224,
                         max_frames=12 if quick else 50)  # fmt: skip
    raise SystemExit(f"unknown clip {name!r}")


def _settings(name: str, quick: bool):
    """Per-clip budgets; blackswan's fit the issue's 20 minutes on 2 CPU cores (ours + baseline)."""
    if quick:
        return dict(num_strokes=16, steps=40, warmup_steps=60), 40.0
    if name == "synthetic":
        return dict(num_strokes=32, steps=300, warmup_steps=150), 120.0
    return dict(num_strokes=64, steps=300, warmup_steps=300), 480.0


def run_clip(name: str, args) -> dict:
    from vecsketch import SketchConfig, VideoSketcher
    from vecsketch.atlas import AtlasConfig, fit_atlas
    from vecsketch.metrics import canny_sketch, default_motion, evaluate, format_table

    clip = _clip(name, args.quick)
    sketch_kw, atlas_seconds = _settings(name, args.quick)
    if args.steps:
        sketch_kw["steps"] = args.steps
    if args.atlas_seconds:
        atlas_seconds = args.atlas_seconds
    print(
        f"\n== {name}: {clip.num_frames} frames {clip.height}x{clip.width}, {sketch_kw}", flush=True
    )
    motion = default_motion(clip)
    rows, timings = [], {}

    t = time.perf_counter()
    atlas = fit_atlas(
        clip, AtlasConfig.default(), max_seconds=atlas_seconds, progress=not args.quiet
    )
    timings["atlas_s"] = time.perf_counter() - t
    timings["atlas_psnr"] = float(atlas.psnr(clip).mean())
    for method, frame_wise in (("ours", False), ("frame-wise", True)):
        cfg = SketchConfig(
            **sketch_kw, frame_wise=frame_wise, progress=not args.quiet, seed=args.seed
        )
        t = time.perf_counter()
        video = VideoSketcher(cfg).fit(clip, atlas=None if frame_wise else atlas)
        timings[f"{method}_s"] = time.perf_counter() - t
        rows.append({"method": method, **evaluate(video, clip, motion=motion)})
        if args.save:
            video.save(Path(args.save) / f"{name}_{method}.npz")
    t = time.perf_counter()
    rows.append({"method": "canny", **evaluate(canny_sketch(clip), clip, motion=motion)})
    timings["canny_s"] = time.perf_counter() - t
    print(format_table(rows))
    ours, base = rows[0], rows[1]
    ratio = base["flicker"] / max(ours["flicker"], 1e-12)
    fid = ours["chamfer"] / max(base["chamfer"], 1e-12)
    verdict = dict(
        flicker_ratio=ratio,
        chamfer_ratio=fid,
        flicker_target_met=bool(ratio >= 3.0),
        fidelity_target_met=bool(fid <= 1.2),
    )
    print(f"flicker: frame-wise / ours = {ratio:.2f} ({'MET' if ratio >= 3 else 'MISS'} >= 3x); "
          f"chamfer: ours / frame-wise = {fid:.2f} ({'MET' if fid <= 1.2 else 'MISS'} within 20 %)")  # fmt: skip
    print("times (s): " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()))
    return dict(clip=name, frames=clip.num_frames, size=[clip.height, clip.width], settings=sketch_kw,
                rows=rows, timings=timings, **verdict)  # fmt: skip


def step_cost(args) -> list[dict]:
    """One optimisation step at the reference setting's size: 49 frames x 64 strokes at 224."""
    from vecsketch import SketchConfig, VideoSketcher
    from vecsketch.atlas import AtlasConfig, LayeredAtlas
    from vecsketch.clip import create_visual
    from vecsketch.data import synthetic_clip
    from vecsketch.losses import SemanticLoss

    clip = synthetic_clip(frames=49, size=224)
    # an untrained atlas costs what a trained one costs (the same networks)
    atlas = LayeredAtlas(AtlasConfig.default(), 224, 224, 49).eval()
    # (label, semantic loss, config, frames per step to extrapolate the measured step to)
    setups = [("cpu default (edge loss, 4 frames/step)", None, dict(frames_per_step=4), None)]
    if not args.quick:
        tower = create_visual("RN101")
        # 22 frames x 5 views of RN101 need ~19 GB of autograd graph (docs/method.md): measure
        # 2 frames a step and extrapolate the per-frame terms linearly to the reference's 22.
        setups.append(("reference (RN101, 5 views), 2 frames/step", SemanticLoss.reference(tower),
                       dict(frames_per_step=2), 22))  # fmt: skip
    out = []
    for label, semantic, kw, extrapolate_to in setups:
        cfg = SketchConfig(num_strokes=64, steps=2, warmup_steps=0, progress=False, **kw)
        sk = VideoSketcher(cfg, semantic=semantic)
        with PeakRSS() as mem:
            t = time.perf_counter()
            sk.fit(clip, atlas=atlas)
            wall = time.perf_counter() - t
        st = {k[5:-8]: v for k, v in sk.timings.items() if k.startswith("step_")}
        row = dict(
            setting=label,
            step_s=sum(st.values()),
            peak_mb=mem.mb,
            fit_s=wall,
            **{f"{k}_s": v for k, v in st.items()},
        )
        if extrapolate_to:
            per_frame = (st["render"] + st["semantic"] + st["backward"]) / kw["frames_per_step"]
            row[f"extrapolated_{extrapolate_to}_frames_step_s"] = (
                extrapolate_to * per_frame + st["consistency"] + st["optimizer"]
            )
        out.append(row)
        print(f"{label:<45} step {row['step_s']:.3f} s (render {st['render']:.3f}, semantic {st['semantic']:.3f}, "
              f"atlas/consistency {st['consistency']:.3f}, backward {st['backward']:.3f}), "
              f"peak {mem.mb:.0f} MB", flush=True)  # fmt: skip
        if extrapolate_to:
            est = row[f"extrapolated_{extrapolate_to}_frames_step_s"]
            print(f"{'':<45} extrapolated to {extrapolate_to} frames/step: {est:.1f} s", flush=True)
    return out


def _clean(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_clean(v) for v in obj]
    return obj


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--clips", nargs="*", default=["synthetic", "blackswan"])
    ap.add_argument("--quick", action="store_true", help="small clips and budgets (minutes)")
    ap.add_argument("--steps", type=int, help="override the optimisation steps")
    ap.add_argument("--atlas-seconds", type=float, help="override the atlas budget")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--step-cost-only", action="store_true")
    ap.add_argument("--no-step-cost", action="store_true")
    ap.add_argument("--save", help="folder to save the sketch videos in")
    ap.add_argument("--json", help="write the results as JSON")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", message="no CLIP weights")
    results: dict = dict(
        threads=args.threads, time=time.strftime("%Y-%m-%d %H:%M:%S"), load=os.getloadavg()
    )
    if not args.step_cost_only:
        results["clips"] = [run_clip(name, args) for name in args.clips]
    if not args.no_step_cost:
        print("\n== step cost, 49 frames x 64 strokes at 224x224", flush=True)
        results["step_cost"] = step_cost(args)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(_clean(results), indent=1))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

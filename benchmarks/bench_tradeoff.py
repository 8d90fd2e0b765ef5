"""Coherence against fidelity: how far the temporal terms trade one for the other.

    python benchmarks/bench_tradeoff.py --clips dog --atlas-cache out/atlas --json out/tradeoff.json
    python benchmarks/bench_tradeoff.py --clips dance-twirl --scales 1 3 10 --set lifetimes=true

Issue 16 asks, on each clip, for flicker at most 0.75x the steadier of the per-frame edge
baselines (Canny, and HED when ``vecsketch.edges`` and its weights are installed), with DIS and
with Farneback flow, *and* for fidelity no worse than the frame-wise sketcher's of the same run:
chamfer <= 1.1x, edge recall >= 0.9x, worst-frame recall >= 0.8x. This script runs the
library's defaults (``SketchConfig()``, plus any ``--set KEY=VALUE``) with both temporal terms -
the atlas consistency ``w_consistency`` and the flow chain ``w_motion`` - scaled together by
each of ``--scales`` (0: no temporal term at all, 1: the defaults, 0.3 / 0.015), beside the
frame-wise sketcher in the same run and with the same budget, and prints, per clip and seed,
each point's ratios to those references and whether it meets the coherence targets, the
fidelity targets, and both. Everything else (tracked initialisation, re-anchoring, visibility,
region, prior, budget) is the defaults'.

Reading it: if no scale meets both, the defaults are not simply tuned to the wrong side of the
trade-off; the curve itself passes outside the target box, and the scale that reaches the
flicker target says what fidelity it costs.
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
from bench_video import (  # noqa: E402
    CLIPS,
    FLOWS,
    RECEDING,
    add_fit_options,
    hed_row,
    load,
    parse_overrides,
    settings,
    trained_atlas,
)

KEYS = ("flicker_dis", "flicker_farneback", "jitter_visible", "chamfer", "chamfer_s2e",
        "chamfer_e2s", "edge_recall", "edge_recall_worst", "on_object_worst")  # fmt: skip


def run_clip(name: str, args) -> list[dict]:
    from vecsketch import VideoSketcher
    from vecsketch.metrics import canny_sketch, default_motion, evaluate

    clip = load(name, args.quick)
    base = settings(args.quick, args.steps)
    print(f"\n== {name}: {clip.num_frames} frames {clip.height}x{clip.width}", flush=True)
    timings: dict = {}
    atlas = trained_atlas(name, clip, base.replace(**args.overrides), args.atlas_cache, args.quick,
                          timings)  # fmt: skip
    motion = default_motion(clip)
    edges = [{"method": "canny", **evaluate(canny_sketch(clip), clip, motion=motion, flows=FLOWS)}]
    hed = None if args.no_hed else hed_row(clip, motion)
    edges += [hed] if hed is not None else []
    steadier = {f: min(float(r[f"flicker_{f}"]) for r in edges) for f in FLOWS}
    print("  steadier edge baseline: " + ", ".join(
        f"{f} {v:.3f} ({min(edges, key=lambda r: r[f'flicker_{f}'])['method']})"
        for f, v in steadier.items()), flush=True)  # fmt: skip
    rows = []
    for seed in args.seeds:
        cfg = base.replace(seed=seed)
        ours = cfg.replace(**args.overrides)
        runs = [("frame-wise", None, cfg.replace(frame_wise=True))]
        runs += [(f"x{s:.3g}", s, ours.replace(w_consistency=s * ours.w_consistency,
                                               w_motion=s * ours.w_motion))
                 for s in args.scales]  # fmt: skip
        fw = None
        for label, scale, run_cfg in runs:
            with PeakRSS() as mem:
                t = time.perf_counter()
                video = VideoSketcher(run_cfg).fit(
                    clip, atlas=None if run_cfg.frame_wise else atlas
                )
                seconds = time.perf_counter() - t
            ev = evaluate(video, clip, motion=motion, flows=FLOWS)
            row = dict(clip=name, seed=seed, run=label, scale=scale, seconds=seconds, peak_mb=mem.mb,
                       w_consistency=run_cfg.w_consistency, w_motion=run_cfg.w_motion,
                       overrides=args.overrides if scale is not None else {},
                       **{k: float(ev[k]) for k in KEYS})  # fmt: skip
            if fw is None:
                fw = row
            else:
                judge(row, fw, steadier)
            rows.append(row)
            print(_line(row), flush=True)
    return rows


def judge(row: dict, fw: dict, steadier: dict) -> None:
    """Issue 16's targets 1 and 4 for one point, in place: the ratios and what they meet."""
    row["flicker_dis_ratio"] = row["flicker_dis"] / steadier["dis"]
    row["flicker_farneback_ratio"] = row["flicker_farneback"] / steadier["farneback"]
    row["chamfer_ratio"] = row["chamfer"] / fw["chamfer"]
    row["recall_ratio"] = row["edge_recall"] / fw["edge_recall"]
    row["worst_recall_ratio"] = row["edge_recall_worst"] / max(fw["edge_recall_worst"], 1e-12)
    row["coherent"] = row["flicker_dis_ratio"] <= 0.75 and row["flicker_farneback_ratio"] <= 0.75
    row["faithful"] = (row["chamfer_ratio"] <= 1.1 and row["recall_ratio"] >= 0.9
                       and row["worst_recall_ratio"] >= 0.8)  # fmt: skip
    row["both"] = row["coherent"] and row["faithful"]


def _line(r: dict) -> str:
    tail = ""
    if "both" in r:
        tail = (f" | flicker/edges DIS {r['flicker_dis_ratio']:.2f} FB {r['flicker_farneback_ratio']:.2f}"
                f" (<= 0.75) chamfer {r['chamfer_ratio']:.2f}x (<= 1.1) recall {r['recall_ratio']:.2f}x"
                f" worst {r['worst_recall_ratio']:.2f}x"
                f" {'BOTH MET' if r['both'] else 'coherent' if r['coherent'] else 'faithful' if r['faithful'] else ''}")  # fmt: skip
    return (f"  seed {r['seed']} {r['run']:<10} w_c {r['w_consistency']:<5.3g} w_m {r['w_motion']:<6.3g}"
            f" flicker DIS {r['flicker_dis']:.3f} FB {r['flicker_farneback']:.3f}"
            f" jitter {r['jitter_visible']:5.2f} chamfer {r['chamfer']:.2f}"
            f" recall {r['edge_recall']:.3f} worst {r['edge_recall_worst']:.3f}"
            f" {r['seconds']:4.0f} s" + tail)  # fmt: skip


def table(rows: list[dict]) -> str:
    """Markdown: one row per clip and scale, means over the seeds."""
    out = ["| clip | temporal scale | w_consistency / w_motion | flicker DIS / FB | flicker / steadier edges "
           "DIS / FB (<= 0.75) | jitter px | chamfer px | chamfer / frame-wise (<= 1.1) | recall, worst "
           "/ frame-wise (>= 0.9, 0.8) | meets |",
           "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip

    def mean(sel, key):
        return sum(r[key] for r in sel) / len(sel)

    for clip in dict.fromkeys(r["clip"] for r in rows):
        for run in dict.fromkeys(r["run"] for r in rows if r["clip"] == clip):
            sel = [r for r in rows if r["clip"] == clip and r["run"] == run]
            m = {k: mean(sel, k) for k in KEYS}
            ratios, chamf, recall, meets = "-", "-", "-", "-"
            if "both" in sel[0]:
                ratios = f"{mean(sel, 'flicker_dis_ratio'):.2f} / {mean(sel, 'flicker_farneback_ratio'):.2f}"
                chamf = f"{mean(sel, 'chamfer_ratio'):.2f}"
                recall = f"{mean(sel, 'recall_ratio'):.2f}, {mean(sel, 'worst_recall_ratio'):.2f}"
                meets = ("both" if all(r["both"] for r in sel) else "coherence" if all(r["coherent"] for r in sel)
                         else "fidelity" if all(r["faithful"] for r in sel) else "neither")  # fmt: skip
            scale = "frame-wise" if sel[0]["scale"] is None else f"{sel[0]['scale']:g}"
            weights = (
                "-"
                if sel[0]["scale"] is None
                else f"{sel[0]['w_consistency']:g} / {sel[0]['w_motion']:g}"
            )
            out.append(f"| {clip} | {scale} | {weights} | {m['flicker_dis']:.3f} / {m['flicker_farneback']:.3f} "
                       f"| {ratios} | {m['jitter_visible']:.2f} | {m['chamfer']:.2f} | {chamf} | {recall} "
                       f"| {meets} |")  # fmt: skip
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--clips", nargs="*", default=["dog"], choices=CLIPS + tuple(RECEDING))
    ap.add_argument("--scales", nargs="*", type=float, default=[0.0, 1 / 3, 1.0, 10 / 3, 10.0])
    ap.add_argument("--seeds", nargs="*", type=int, default=[0])
    add_fit_options(ap, "a SketchConfig field of the scaled runs (not the frame-wise one); repeatable")
    ap.add_argument("--no-hed", action="store_true", help="Canny alone as the edge baseline")
    ap.add_argument("--json", help="write the rows as JSON")
    args = ap.parse_args()
    args.overrides = parse_overrides(args.overrides)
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
                                                   torch=torch.__version__, overrides=args.overrides,
                                                   rows=rows), indent=1))  # fmt: skip
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

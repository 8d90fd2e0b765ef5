"""Where a sketch's flicker and its fidelity loss come from, through the clip.

    python benchmarks/bench_flicker_sources.py --clips dance-twirl --atlas-cache out/atlas
    python benchmarks/bench_flicker_sources.py --clips horsejump-high --set lifetimes=true

Issue 16 asks where a target is out of reach what bounds it. For one clip this fits the
defaults (plus any ``--set``) and the frame-wise baseline, then splits the clip into
``--parts`` spans of frames and prints, per span, beside the flow floor of those pairs (how far
DIS and Farneback disagree where the edges are):

- our flicker with DIS and with Farneback, and the flicker of the same strokes with the
  visibility fade undone (``SketchVideo.base_widths``: every stroke drawn at its width-rule
  width in every frame); the difference is what the fades (strokes leaving and coming back)
  cost, the rest is the strokes' motion and shape;
- Canny's flicker (the per-frame edge baseline);
- our chamfer and the frame-wise baseline's, and the ratio of the two, so that a span whose
  fidelity is lost shows beside its flow floor.

Reading it: fidelity lost only where the floor is high says the correspondence bounds it (a
stroke tracked along a flow that is wrong there cannot stay on the edge and stay coherent);
flicker that is mostly fades says the visibility bounds it, not the tracking.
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

from bench_raster import PeakRSS  # noqa: E402
from bench_video import (  # noqa: E402
    CLIPS,
    RECEDING,
    add_fit_options,
    load,
    parse_overrides,
    settings,
    trained_atlas,
)


def _span_mean(values: torch.Tensor, lo: int, hi: int) -> float:
    v = values[lo:hi].double()
    v = v[~torch.isnan(v)]
    return float(v.mean()) if v.numel() else float("nan")


def run_clip(name: str, args) -> dict:
    from vecsketch import VideoSketcher
    from vecsketch.metrics import canny_sketch, chamfer_fidelity, flicker_ratio, flow_floor
    from vecsketch.sketch_video import SketchVideo

    clip = load(name, args.quick)
    base = settings(args.quick, args.steps)
    ours_cfg = base.replace(**args.overrides)
    print(f"\n== {name}: {clip.num_frames} frames {clip.height}x{clip.width}", flush=True)
    atlas = trained_atlas(name, clip, ours_cfg, args.atlas_cache, args.quick, {})
    videos = {}
    for label, cfg in (("ours", ours_cfg), ("frame-wise", base.replace(frame_wise=True))):
        saved = Path(args.save) / f"{name}_{label}.npz" if args.save else None
        if saved is not None and saved.is_file() and args.reuse:
            videos[label] = SketchVideo.load(saved)
            if saved.with_suffix(".base_widths.pt").is_file():
                base_widths = torch.load(saved.with_suffix(".base_widths.pt"), weights_only=True)
                videos[label] = dataclasses.replace(videos[label], base_widths=base_widths)
            print(f"  {label} from {saved}", flush=True)
            continue
        with PeakRSS() as mem:
            t = time.perf_counter()
            videos[label] = VideoSketcher(cfg).fit(clip, atlas=None if cfg.frame_wise else atlas)
        print(
            f"  {label} fitted in {time.perf_counter() - t:.0f} s, peak {mem.mb:.0f} MB", flush=True
        )
        if saved is not None:
            videos[label].save(saved)
            if videos[label].base_widths is not None:  # the widths before the fade (not in the npz)
                torch.save(videos[label].base_widths, saved.with_suffix(".base_widths.pt"))
    ours = videos["ours"]
    unfaded = None
    if ours.base_widths is not None:
        unfaded = dataclasses.replace(ours, widths=ours.base_widths.to(ours.widths))
    frames = {"ours": ours.render(), "frame-wise": videos["frame-wise"].render(),
              "canny": canny_sketch(clip)}  # fmt: skip
    if unfaded is not None:
        frames["ours, no fades"] = unfaded.render()
    flick = {(k, f): flicker_ratio(v, clip, flow=f).per_pair
             for k, v in frames.items() for f in ("dis", "farneback")}  # fmt: skip
    chamfer = {k: chamfer_fidelity(frames[k], clip).per_frame for k in ("ours", "frame-wise")}
    if unfaded is not None:
        chamfer["ours, no fades"] = chamfer_fidelity(frames["ours, no fades"], clip).per_frame
    floor = flow_floor(clip).per_pair
    t = clip.num_frames
    edges = [round(i * t / args.parts) for i in range(args.parts + 1)]
    spans = []
    head = (f"  {'frames':<9} {'floor':>6} | {'ours DIS':>8} {'FB':>6} | {'no fades DIS':>12} {'FB':>6} | "
            f"{'canny DIS':>9} {'FB':>6} | {'chamfer ours':>12} {'frame-wise':>10} {'ratio':>6}"
            f" {'no fades':>8}")  # fmt: skip
    print(head)
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        pairs = (lo, min(hi, t - 1))  # pair t joins frames t and t+1
        row = dict(frames=[lo, hi], floor=_span_mean(floor, *pairs))
        for (k, f), v in flick.items():
            row[f"flicker_{f}[{k}]"] = _span_mean(v, *pairs)
        for k, v in chamfer.items():
            row[f"chamfer[{k}]"] = _span_mean(v, lo, hi)
        spans.append(row)

        def g(key: str, row: dict = row) -> float:
            return row.get(key, float("nan"))

        print(f"  {lo:>3}-{hi - 1:<5} {row['floor']:6.3f} | {g('flicker_dis[ours]'):8.3f} "
              f"{g('flicker_farneback[ours]'):6.3f} | {g('flicker_dis[ours, no fades]'):12.3f} "
              f"{g('flicker_farneback[ours, no fades]'):6.3f} | {g('flicker_dis[canny]'):9.3f} "
              f"{g('flicker_farneback[canny]'):6.3f} | {g('chamfer[ours]'):12.2f} "
              f"{g('chamfer[frame-wise]'):10.2f} {g('chamfer[ours]') / g('chamfer[frame-wise]'):6.2f}"
              f" {g('chamfer[ours, no fades]'):8.2f}", flush=True)  # fmt: skip
    whole = {f"flicker_{f}[{k}]": _span_mean(v, 0, t - 1) for (k, f), v in flick.items()}
    whole |= {f"chamfer[{k}]": _span_mean(v, 0, t) for k, v in chamfer.items()}
    whole["floor"] = _span_mean(floor, 0, t - 1)
    corr = torch.corrcoef(torch.stack([
        floor.double(), (chamfer["ours"][:-1] / chamfer["frame-wise"][:-1]).double()]))[0, 1]  # fmt: skip
    print(f"  whole clip: {json.dumps({k: round(v, 3) for k, v in whole.items()})}")
    print(
        f"  correlation over pairs of the flow floor with our chamfer / frame-wise's: {float(corr):.2f}"
    )
    return dict(clip=name, overrides=args.overrides, spans=spans, whole=whole,
                floor_chamfer_correlation=float(corr))  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--clips", nargs="*", default=["dance-twirl"], choices=CLIPS + tuple(RECEDING))
    ap.add_argument("--parts", type=int, default=5, help="spans of frames to report (default 5)")
    add_fit_options(ap, "a SketchConfig field of ours (not the frame-wise run); repeatable")
    ap.add_argument("--save", help="folder to save (and with --reuse, read) the two sketch videos")
    ap.add_argument("--reuse", action="store_true", help="read the sketches from --save when there")
    ap.add_argument("--json", help="write the results as JSON")
    args = ap.parse_args()
    if args.parts < 1:
        ap.error("--parts must be >= 1")
    args.overrides = parse_overrides(args.overrides)
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", message="no CLIP weights")
    results = [run_clip(name, args) for name in args.clips]
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(dict(time=time.strftime("%Y-%m-%d %H:%M:%S"),
                                                   load=os.getloadavg(), clips=results), indent=1))  # fmt: skip
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

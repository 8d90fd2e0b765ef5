"""Video benchmark: our sketches against frame-wise sketching and Canny edges, and step cost.

    python benchmarks/bench_video.py --json out/video.json --sheets docs/images   # all 5 clips
    python benchmarks/bench_video.py --clips dog --quick                          # minutes
    python benchmarks/bench_video.py --step-cost-only --json out/step.json        # issue 11.1
    python benchmarks/bench_video.py --clips dog --set contour_target=hed          # a variant

``--set KEY=VALUE`` (repeatable) changes one SketchConfig field of "ours" only (the value is
read as JSON where it parses, else taken as a string: ``--set trajectory=bernstein --set
trajectory_window=12``), so that a variant is measured against the same baselines in the same
table; the overrides are printed and recorded in ``--json`` (``overrides``, and each clip's
``settings`` are ours').

Clips: the synthetic clip (24 frames, 128 x 128, exact ground-truth motion), and the DAVIS clips of
../shared/data at the paper's crop (``crop="mask", size=224``, 50 frames): blackswan (easy) and
dog, horsejump-high, dance-twirl (hard motion).

Methods, all in the same run and with one fixed budget (the library's defaults,
``SketchConfig()``; printed with the results):
  ours       VideoSketcher: atlas, tracked cross-frame initialisation, atlas and flow-chain
             consistency, object region, stroke prior, re-anchoring, visibility
  frame-wise the same settings with frame_wise=True: no atlas, no motion, independent
             initialisation per frame, no temporal terms ("frame-wise CLIPasso")
  paper      the paper's method as published (SketchConfig.paper(): copies warmed up through
             the atlas, 200 L_semantic + 3 L_consistency, constant lr 1), same budget
  canny      Canny edges of every frame (inside the dilated mask)

Metrics (vecsketch.metrics, docs/metrics.md), as issue 16 defines them: flicker against DIS
flow (what the sketcher follows) and against Farneback flow (which it never sees)
(``flicker_ratio``), the clip's flow floor (``flow_floor``: how far the two flows disagree where the
object has edges) and our Farneback flicker over it, stroke jitter over visible strokes
(``jitter vis``; ``jitter`` counts every stroke, ``jitter fb`` re-measures the visible-stroke
jitter against Farneback),
chamfer distance, edge recall (mean and worst frame) against the object's Canny edges, on-object
share of the ink (mask grown by 8 px, worst frame). Rows: ours, frame-wise, paper, Canny, and HED
(1-px contours, ``vecsketch.edges.hed_contours``; skipped with a note when the module or its
weights are missing).

Targets (issue 16), per clip: 1. flicker <= 0.75x the steadier of the edge baselines (Canny, HED)
with DIS and with Farneback; 2. our Farneback flicker / the flow floor, reported; 3. visible-stroke
jitter <= 1.0 px; 4. chamfer <= 1.1x, edge recall >= 0.9x and worst-frame recall >= 0.8x the
frame-wise baseline's; 5. on-object >= 0.97 in the worst frame; 6. the contact sheet reads as the
object in every row (by eye: ``--sheets``); 7. ours end to end (atlas included) no slower than
today's main, measured on the same machine (``--reference-json`` of main's run of this bench).

Step cost (issue 11.1): one optimisation step at the reference setting - 49 frames x 64 strokes
at 224 x 224, RN101 (random weights: the same cost as the real ones), plain + 4 augmented views,
22 frames per step - evaluated in chunks of ``--chunk`` frames, each setting in its own process
(peak RSS), beside the unchunked 2-frame step: peak memory, seconds per step, and the ratio of the
chunked step to the sum of its chunks' unchunked times.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_raster import PeakRSS  # noqa: E402

CLIPS = ("synthetic", "blackswan", "dog", "horsejump-high", "dance-twirl")
#: Clips made from a shared clip, for motions the shared data lacks (not run by default): the
#: object recedes from the camera, shrinking to the given scale by the last frame.
RECEDING = {"dog-receding": ("dog", 0.35), "horsejump-receding": ("horsejump-high", 0.35)}
COLUMNS = ("flicker_dis", "flicker_farneback", "jitter_visible", "jitter", "jitter_fb", "chamfer",
           "edge_recall", "edge_recall_worst", "on_object_worst", "seconds", "peak_mb")  # fmt: skip
FLOWS = ("dis", "farneback")


def load(name: str, quick: bool):
    from vecsketch.data import shared_data_path, synthetic_clip
    from vecsketch.video import load_clip

    if name == "synthetic":
        return synthetic_clip(frames=12 if quick else 24, size=96 if quick else 128)
    if name in RECEDING:
        source, scale = RECEDING[name]
        return receding(load(source, quick), scale)
    if name not in CLIPS:
        raise SystemExit(f"unknown clip {name!r}; choose from {CLIPS + tuple(RECEDING)}")
    root = shared_data_path(name)
    return load_clip(root / "frames", masks=root / "masks", crop="mask", size=224,
                     max_frames=16 if quick else 50)  # fmt: skip


def receding(clip, final_scale: float):
    """The clip as if its object ran away from the camera: frame t zoomed out about the centre of
    the object's masks by s_t = 1 - (1 - final_scale) t / (T - 1), white where nothing was filmed.

    DAVIS has no clip of an object receding, where strokes tracked along the flow shrink with the
    object until they are dots; this makes one from a real clip (its motion stays, plus the zoom).
    """
    import torch.nn.functional as F

    from vecsketch.video import Clip

    t_count, _, h, w = clip.frames.shape
    ys, xs = torch.nonzero(clip.masks.any(0)[0], as_tuple=True)
    cy, cx = ys.double().mean(), xs.double().mean()
    scale = 1 - (1 - final_scale) * torch.arange(t_count, dtype=torch.float64) / max(t_count - 1, 1)
    # affine_grid works in [-1, 1] (align_corners=False: pixel centres at (2i + 1) / n - 1);
    # the output pixel x samples the input at c + (x - c) / s.
    c = torch.stack([(2 * cx + 1) / w - 1, (2 * cy + 1) / h - 1])
    theta = torch.zeros(t_count, 2, 3, dtype=torch.float64)
    theta[:, 0, 0] = theta[:, 1, 1] = 1 / scale
    theta[:, :, 2] = c * (1 - 1 / scale)[:, None]
    grid = F.affine_grid(theta, [t_count, 1, h, w], align_corners=False).to(clip.frames.dtype)
    ink = F.grid_sample(1 - clip.frames, grid, mode="bilinear", align_corners=False)
    masks = F.grid_sample(clip.masks.to(clip.frames.dtype), grid, align_corners=False) > 0.5
    return Clip(frames=(1 - ink).clamp(0, 1), masks=masks, fps=clip.fps,
                source=f"receding({clip.source}, {final_scale})")


def parse_overrides(items: list[str] | None) -> dict:
    """``["KEY=VALUE", ...]`` -> {KEY: value}: JSON where the value parses (numbers, true,
    null, lists), else the string; every KEY must be a SketchConfig field (checked with its
    value when the config is made)."""
    from vecsketch import SketchConfig

    known = {f.name for f in dataclasses.fields(SketchConfig)}
    out: dict = {}
    for item in items or []:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise SystemExit(f"--set expects KEY=VALUE, got {item!r}")
        if key not in known:
            raise SystemExit(f"--set {key}: not a SketchConfig field (fields: {sorted(known)})")
        try:
            out[key] = json.loads(text)
        except json.JSONDecodeError:
            out[key] = text
    return out


def add_fit_options(ap, set_help: str | None = None) -> None:
    """The options of a script that fits sketches on these clips as this one does: --quick,
    --steps, --threads, --atlas-cache and, with ``set_help``, --set KEY=VALUE (parse it with
    :func:`parse_overrides`)."""
    ap.add_argument("--quick", action="store_true", help="short clips and budgets (minutes)")
    ap.add_argument("--steps", type=int, help="override the optimisation steps")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--atlas-cache", help="folder of trained atlases (bench_video.py's format)")
    if set_help is not None:
        ap.add_argument("--set", action="append", metavar="KEY=VALUE", dest="overrides", help=set_help)


def sketcher_contours(clip):
    """The contours the sketcher reads for ``clip`` at the defaults: those of its frames
    whitened outside the masks (``mask_targets``), with the silhouette."""
    from vecsketch.init.reanchor import Contours

    m = clip.masks.to(clip.frames.dtype)
    return Contours.of(clip.frames * m + (1 - m), clip.masks)


def settings(quick: bool, steps: int | None):
    from vecsketch import SketchConfig

    cfg = SketchConfig(progress=False)
    if quick:
        cfg = cfg.replace(num_strokes=24, steps=60, atlas_steps=400)
    if steps:
        cfg = cfg.replace(steps=steps)
    return cfg


def verdict(ours: dict, base: dict, edges: list[dict], floor: float, ours_seconds: float,
            reference_seconds: float | None = None) -> dict:
    """Each target of issue 16: {name: {value, target, met}} (met None: reported, not judged)."""
    out: dict[str, tuple[float, float, bool | None]] = {}
    for flow, label in (("dis", "DIS"), ("farneback", "Farneback")):
        key = f"flicker_{flow}"
        steadier = min(r[key] for r in edges)
        names = "/".join(r["method"] for r in edges)
        out[f"1. flicker ({label}) <= 0.75x the steadier of {names}"] = (
            ours[key] / steadier, 0.75, ours[key] <= 0.75 * steadier)
    out["2. Farneback flicker / flow floor (reported)"] = (
        ours["flicker_farneback"] / floor if floor > 0 else math.nan, math.nan, None)
    out["3. visible-stroke jitter <= 1.0 px"] = (ours["jitter_visible"], 1.0,
                                                 ours["jitter_visible"] <= 1.0)
    out["4. chamfer <= 1.1x frame-wise"] = (ours["chamfer"] / base["chamfer"], 1.1,
                                            ours["chamfer"] <= 1.1 * base["chamfer"])
    out["4. edge recall >= 0.9x frame-wise"] = (ours["edge_recall"] / base["edge_recall"], 0.9,
                                                ours["edge_recall"] >= 0.9 * base["edge_recall"])
    out["4. worst-frame recall >= 0.8x frame-wise's worst"] = (
        ours["edge_recall_worst"] / base["edge_recall_worst"] if base["edge_recall_worst"] > 0
        else math.inf, 0.8, ours["edge_recall_worst"] >= 0.8 * base["edge_recall_worst"])
    out["5. on-object >= 0.97 in the worst frame"] = (ours["on_object_worst"], 0.97,
                                                      ours["on_object_worst"] >= 0.97)
    if reference_seconds is None:
        out["7. ours end to end (s), no slower than main (no --reference-json)"] = (
            ours_seconds, math.nan, None)
    else:
        out["7. ours end to end no slower than main (ratio)"] = (
            ours_seconds / reference_seconds, 1.0, ours_seconds <= reference_seconds)
    return {k: dict(value=float(v), target=float(t), met=m) for k, (v, t, m) in out.items()}  # fmt: skip


def hed_row(clip, motion) -> dict | None:
    """The HED baseline row (1-px contours), or None with a note when HED is unavailable."""
    from vecsketch.metrics import edge_sketch, evaluate

    try:
        from vecsketch.edges import hed_contours  # lazily: an optional module and its weights

        contours = hed_contours(clip.frames)
    except (ImportError, FileNotFoundError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"  HED row skipped: {first}", flush=True)
        return None
    frames = edge_sketch(contours, masks=clip.masks, dtype=clip.frames.dtype)
    return {"method": "hed", **evaluate(frames, clip, motion=motion, flows=FLOWS)}


def reference_seconds(path: str | None, clip: str) -> float | None:
    """Main's end-to-end time (atlas + ours) for ``clip`` from its run of this bench."""
    if not path:
        return None
    for r in json.loads(Path(path).read_text()).get("clips", []):
        if r.get("clip") == clip:
            ours = next(row for row in r["rows"] if row["method"] == "ours")
            return float(r["timings"]["atlas_s"]) + float(ours["seconds"])
    return None


def contact_sheet(clip, videos, path: Path) -> None:
    """Rows: first, middle, last frame; columns: input | ours | frame-wise."""
    from vecsketch.export import render
    from vecsketch.video import write_image

    t = clip.num_frames
    idx = sorted({0, t // 2, t - 1})
    cols = [clip.frames[idx]] + [render(v, idx).to(clip.frames.dtype) for v in videos]
    h, w, gap = clip.height, clip.width, 4
    sheet = torch.ones(3, len(idx) * (h + gap) - gap, len(cols) * (w + gap) - gap)
    for r in range(len(idx)):
        for c, col in enumerate(cols):
            sheet[:, r * (h + gap) : r * (h + gap) + h, c * (w + gap) : c * (w + gap) + w] = col[r]
    write_image(path, sheet)


def trained_atlas(name: str, clip, cfg, cache: str | None, quick: bool, timings: dict):
    """The clip's atlas at ``cfg``'s budget, trained here or read from the ``cache`` folder
    (``timings`` gets atlas_s, atlas_peak_mb and atlas_psnr; from the cache, the training's)."""
    from vecsketch.atlas import AtlasConfig, LayeredAtlas, fit_atlas

    cached = None
    if cache and cfg.atlas_seconds is None:  # a step budget: the same atlas every time
        cached = Path(cache) / (
            f"{name}{'_quick' if quick else ''}_{cfg.atlas_preset}_{cfg.atlas_steps}"
            f"_seed{cfg.seed}.pt"
        )
    # the JSON is written after the atlas: a run killed between the two trains it again
    if cached is not None and cached.is_file() and cached.with_suffix(".json").is_file():
        atlas = LayeredAtlas.load(cached)
        meta = json.loads(cached.with_suffix(".json").read_text())
        timings["atlas_s"] = meta["atlas_s"]
        timings["atlas_peak_mb"] = meta.get("atlas_peak_mb", float("nan"))  # when it was measured
        print(f"  atlas from {cached} (trained in {meta['atlas_s']:.0f} s)", flush=True)
    else:
        with PeakRSS() as mem:
            t = time.perf_counter()
            atlas = fit_atlas(clip, AtlasConfig.from_preset(cfg.atlas_preset, seed=cfg.seed),
                              steps=cfg.atlas_steps, max_seconds=cfg.atlas_seconds, progress=False)  # fmt: skip
            timings["atlas_s"] = time.perf_counter() - t
        timings["atlas_peak_mb"] = mem.mb
        if cached is not None:
            from vecsketch.atomic import write_text_atomic

            cached.parent.mkdir(parents=True, exist_ok=True)
            atlas.save(cached)
            write_text_atomic(cached.with_suffix(".json"), json.dumps(
                {"atlas_s": timings["atlas_s"], "atlas_peak_mb": timings["atlas_peak_mb"]}))  # fmt: skip
    timings["atlas_psnr"] = float(atlas.psnr(clip).mean())
    return atlas


def run_clip(name: str, args) -> dict:
    from vecsketch import SketchConfig, VideoSketcher
    from vecsketch.flow import compute_flow
    from vecsketch.metrics import (
        canny_sketch,
        default_motion,
        evaluate,
        flow_floor,
        format_table,
        motion_from_flow,
        stroke_jitter,
    )

    clip = load(name, args.quick)
    cfg = settings(args.quick, args.steps)
    ours_cfg = cfg.replace(**args.overrides)  # --set: ours only; the baselines stay
    print(f"\n== {name}: {clip.num_frames} frames {clip.height}x{clip.width}", flush=True)
    motion = default_motion(clip)
    fields = {f: compute_flow(clip, method=f) for f in FLOWS}  # cached: evaluate reads them again
    floor = flow_floor(clip, flows=(fields["dis"], fields["farneback"]))
    independent = None
    if clip.foreground_affine is None:  # real clips: re-measure jitter against another flow
        independent = motion_from_flow(fields["farneback"], clip.masks)
    rows, videos, timings = [], [], {}
    atlas = trained_atlas(name, clip, ours_cfg, args.atlas_cache, args.quick, timings)
    paper = SketchConfig.paper(**{k: getattr(cfg, k) for k in ("num_strokes", "steps", "progress")})
    methods = [("ours", ours_cfg), ("frame-wise", cfg.replace(frame_wise=True))]
    if not args.no_paper:
        methods.append(("paper", paper))
    for method, method_cfg in methods:
        with PeakRSS() as mem:
            t = time.perf_counter()
            video = VideoSketcher(method_cfg).fit(clip, atlas=None if method_cfg.frame_wise else atlas)
            seconds = time.perf_counter() - t
        row = {"method": method, **evaluate(video, clip, motion=motion, flows=FLOWS),
               "seconds": seconds, "peak_mb": mem.mb}  # fmt: skip
        if independent is not None:
            row["jitter_fb"] = stroke_jitter(video.points, motion=independent, masks=clip.masks,
                                             widths=video.widths).mean  # visible strokes
        rows.append(row)
        videos.append(video)
        if args.save:
            video.save(Path(args.save) / f"{name}_{method}.npz")
    edges = [{"method": "canny", **evaluate(canny_sketch(clip), clip, motion=motion, flows=FLOWS)}]
    hed = hed_row(clip, motion)
    if hed is not None:
        edges.append(hed)
    rows += edges
    print(format_table(rows, columns=[c for c in COLUMNS if any(c in r for r in rows)]))
    ours, base = rows[0], rows[1]
    print(f"  flow floor {floor.mean:.4g}; ours / frame-wise: chamfer "
          f"{ours['chamfer'] / base['chamfer']:.3g}x, recall "
          f"{ours['edge_recall'] / base['edge_recall']:.3g}x, worst-frame recall "
          f"{ours['edge_recall_worst'] / max(base['edge_recall_worst'], 1e-12):.3g}x")  # fmt: skip
    ours_total = timings["atlas_s"] + ours["seconds"]
    checks = verdict(ours, base, edges, floor.mean, ours_total,
                     reference_seconds(args.reference_json, name))  # fmt: skip
    for k, v in checks.items():
        mark = "    " if v["met"] is None else ("MET " if v["met"] else "MISS")
        target = "" if math.isnan(v["target"]) else f" (target {v['target']:.4g})"
        print(f"  {mark} {k}: {v['value']:.4g}{target}")
    print("  times (s): " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()))
    if args.sheets:
        path = Path(args.sheets) / f"video_{name}.png"
        contact_sheet(clip, videos[:2], path)
        print(f"  6. read the contact sheet by eye (the object in every row): {path}")
    return dict(clip=name, frames=clip.num_frames, size=[clip.height, clip.width],
                settings=ours_cfg.to_dict(), overrides=args.overrides, rows=rows, timings=timings, targets=checks,
                flow_floor=floor.mean, flow_floor_per_pair=floor.per_pair.tolist(),
                hed=hed is not None,
                all_met=all(v["met"] is not False for v in checks.values()))  # fmt: skip


# ----------------------------------------------------------------------------- step cost

_STEP_WORKER = r"""
import json, os, sys, time
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, {src!r}); sys.path.insert(0, {bench!r})
import torch
torch.set_num_threads({threads})
from bench_raster import PeakRSS
from vecsketch import SketchConfig, VideoSketcher
from vecsketch.atlas import AtlasConfig, LayeredAtlas
from vecsketch.clip import create_visual
from vecsketch.data import synthetic_clip
from vecsketch.losses import SemanticLoss
frames, chunk, views = {frames}, {chunk}, {views}
clip = synthetic_clip(frames=49, size=224)
atlas = LayeredAtlas(AtlasConfig.default(), 224, 224, 49).eval()  # costs what a trained one does
tower = create_visual("RN101")
semantic = SemanticLoss.reference(tower, frames_per_step=None, num_augs=views - 1)
cfg = SketchConfig(num_strokes=64, steps=1, warmup_steps=0, frames_per_step=frames,
                   frames_per_chunk=chunk, progress=False, reanchor_every=0, visibility=False)
sk = VideoSketcher(cfg, semantic=semantic)
with PeakRSS() as mem:
    t = time.perf_counter()
    video = sk.fit(clip, atlas=atlas)
    wall = time.perf_counter() - t
st = {{k[5:-8]: v for k, v in video.meta["timings"].items() if k.startswith("step_")}}
print(json.dumps(dict(frames=frames, chunk=chunk, views=views, step_s=sum(st.values()),
                      peak_mb=mem.mb, fit_s=wall, **{{f"{{k}}_s": v for k, v in st.items()}})))
"""


def step_cost(args) -> list[dict]:
    """Each setting in a fresh process: its peak RSS is its own."""
    here = Path(__file__).resolve()
    src, bench = str(here.parents[1] / "src"), str(here.parent)
    setups = [(2, None), (22, args.chunk)] if not args.quick else [(2, None), (4, 2)]
    out = []
    for frames, chunk in setups:
        code = _STEP_WORKER.format(src=src, bench=bench, threads=args.threads, frames=frames,
                                   chunk=chunk, views=5)  # fmt: skip
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        if proc.returncode != 0:
            raise SystemExit(f"step-cost worker failed:\n{proc.stderr[-3000:]}")
        row = json.loads(proc.stdout.strip().splitlines()[-1])
        out.append(row)
        label = f"{frames} frames x 5 views" + (f", chunks of {chunk}" if chunk else ", one chunk")
        print(f"{label:<36} step {row['step_s']:.1f} s (render {row['render_s']:.2f}, semantic "
              f"{row['frame_terms_s']:.1f}, points {row['point_terms_s']:.2f}, backward "
              f"{row['backward_s']:.1f}), peak RSS {row['peak_mb']:.0f} MB", flush=True)  # fmt: skip
    base, chunked = out[0], out[1]
    chunks = math.ceil(chunked["frames"] / chunked["chunk"])
    per_chunk = base["step_s"] - base["point_terms_s"] - base["optimizer_s"]
    expected = chunks * per_chunk + base["point_terms_s"] + base["optimizer_s"]
    ratio = chunked["step_s"] / expected
    print(f"chunked step / sum of its {chunks} chunks unchunked = {ratio:.3f} "
          f"({'MET' if ratio <= 1.1 else 'MISS'} <= 1.10); peak {chunked['peak_mb']:.0f} MB "
          f"({'MET' if chunked['peak_mb'] <= 4096 else 'MISS'} <= 4096 MB)")  # fmt: skip
    out.append(dict(chunks=chunks, expected_step_s=expected, ratio=ratio))
    return out


def _clean(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    return obj


def _setting(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` of ``--set``: VALUE as JSON (true, 3, 0.5, null), else the string."""
    import json

    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--set wants KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except ValueError:
        return key, value


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clips", nargs="*", default=list(CLIPS))
    ap.add_argument("--quick", action="store_true", help="short clips and budgets (minutes)")
    ap.add_argument("--steps", type=int, help="override the optimisation steps")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--chunk", type=int, default=2, help="frames per chunk in the step-cost run")
    ap.add_argument("--no-paper", action="store_true", help="skip the paper-as-published row")
    ap.add_argument("--step-cost-only", action="store_true")
    ap.add_argument("--no-step-cost", action="store_true")
    ap.add_argument("--sheets", help="folder for the contact sheets (input | ours | frame-wise)")
    ap.add_argument("--atlas-cache", help="folder of trained atlases: reused when there (with the "
                    "time they took to train, which the time target counts), saved when not")
    ap.add_argument("--reference-json", help="main's --json of this bench on the same machine: "
                    "target 7 compares our end-to-end time per clip with it")
    ap.add_argument("--save", help="folder to save the sketch videos in")
    ap.add_argument("--json", help="write the results as JSON")
    ap.add_argument("--set", action="append", metavar="KEY=VALUE", dest="overrides",
                    help="a SketchConfig field of 'ours' only (repeatable; JSON value, else a string)")
    args = ap.parse_args()
    args.overrides = parse_overrides(args.overrides)
    if args.overrides:
        print(f"ours with {args.overrides}", flush=True)
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", message="no CLIP weights")
    results: dict = dict(threads=args.threads, time=time.strftime("%Y-%m-%d %H:%M:%S"),
                         load=os.getloadavg(), torch=torch.__version__,
                         overrides=args.overrides)  # fmt: skip
    if not args.step_cost_only:
        results["clips"] = [run_clip(name, args) for name in args.clips]
        print("\n== summary")
        for r in results["clips"]:
            missed = [k for k, v in r["targets"].items() if v["met"] is False]
            print(f"  {r['clip']:<15} {'all targets met' if not missed else 'missed: ' + '; '.join(missed)}")
    if not args.no_step_cost:
        print("\n== step cost, 49 frames x 64 strokes at 224x224, RN101, 5 views per frame", flush=True)
        results["step_cost"] = step_cost(args)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(_clean(results), indent=1))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

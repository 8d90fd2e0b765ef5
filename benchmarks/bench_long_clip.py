"""Long-clip benchmark: seams between chunks, and memory that follows the chunk, not the clip.

    python benchmarks/bench_long_clip.py --json out/long.json     # the issue's runs (~35 min)
    python benchmarks/bench_long_clip.py --quick                  # a smoke test (~3 min)
    python benchmarks/bench_long_clip.py --parts memory           # only (c)

(a) synthetic: ``synthetic_clip(frames=150)``; (b) blackswan chained forward and backward from
``../shared/data`` (frames 0..49, 48..0, 1..49: 148 frames, with masks, the paper's crop). Each
is sketched by :func:`vecsketch.long_clip.sketch_long_clip` in chunks of 50 frames sharing 8,
once; the chunks are then stitched every way (:data:`~vecsketch.long_clip.STITCH_MODES`) and
flicker and stroke jitter (:mod:`vecsketch.metrics`; exact motion on the synthetic clip, optical
flow on blackswan) are taken per frame pair: the mean over the pairs that touch a seam (the
``overlap`` shared frames and the pairs on either side of them) against the mean over the pairs
inside chunks. Target: seam / inside <= 1.5.

(c) memory: a 1,000-frame MP4 (the synthetic clip chained forward and backward, written with
OpenCV) with a folder of masks, sketched from the file (the :class:`~vecsketch.video.ClipReader`
decodes a chunk at a time) and exported a chunk at a time
(:func:`~vecsketch.export.export_streamed`), against the first 50 frames of the same file (one
chunk), each in a fresh process, with tiny budgets (memory, not quality). Peak memory is the
process's resident-set growth over its size after the imports, sampled every 0.5 ms (and the
process's whole peak RSS, ``VmHWM``: ``ru_maxrss`` would count the parent's memory, which Linux
carries across ``exec``). Target: 1,000 frames <= 1.5 x 50 frames.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_raster import PeakRSS  # noqa: E402

CHUNK, OVERLAP = 50, 8


def _budgets(quick: bool) -> dict:
    if quick:
        return dict(num_strokes=16, steps=20, warmup_steps=20, atlas_steps=60)
    # modest: 4 chunks per clip on 2 CPU cores (see docs/benchmarks.md for the times)
    return dict(num_strokes=64, steps=200, warmup_steps=150, atlas_steps=800)


def chained(frames: list[int], total: int) -> list[int]:
    """Indices forward, backward, forward... (0..n-1, n-2..0, 1..n-1, ...) up to ``total``."""
    n, out, t, step = len(frames), [], 0, 1
    while len(out) < total:
        out.append(frames[t])
        if not 0 <= t + step < n:
            step = -step
        t += step
    return out


def _clip(name: str, quick: bool):
    from vecsketch.data import shared_data_path, synthetic_clip
    from vecsketch.video import Clip, load_clip

    size = 64 if quick else 128
    if name == "synthetic":
        return synthetic_clip(frames=40 if quick else 150, size=size)
    root = shared_data_path("blackswan")
    src = load_clip(root / "frames", masks=root / "masks", crop="mask", size=size,
                    max_frames=16 if quick else 50)  # fmt: skip
    idx = torch.tensor(chained(list(range(len(src))), 3 * len(src) - 2))
    return Clip(frames=src.frames[idx], masks=src.masks[idx], fps=src.fps,
                source=f"{src.source} chained forward-backward ({len(idx)} frames)")  # fmt: skip


def seam_pairs(plan) -> torch.Tensor:
    """(T-1,) bool: the frame pairs (t, t+1) that touch a stretch shared by two chunks."""
    seam = torch.zeros(plan[-1][1] - 1, dtype=torch.bool)
    for (_, stop), (start, _) in zip(plan[:-1], plan[1:], strict=True):
        seam[start - 1 : stop] = True
    return seam


def _means(per_pair: torch.Tensor, seam: torch.Tensor) -> tuple[float, float, float]:
    def nanmean(x):
        x = x[~torch.isnan(x)]
        return float(x.mean()) if x.numel() else math.nan

    inside, at_seam = nanmean(per_pair[~seam]), nanmean(per_pair[seam])
    return inside, at_seam, at_seam / inside if inside > 0 else math.nan


def run_seams(name: str, args) -> dict:
    from vecsketch import SketchConfig, SketchVideo
    from vecsketch.long_clip import STITCH_MODES, plan_chunks, sketch_long_clip, stitch_chunks
    from vecsketch.metrics import default_motion, flicker, stroke_jitter

    clip = _clip(name, args.quick)
    chunk, overlap = (16, 4) if args.quick else (CHUNK, OVERLAP)
    budgets = _budgets(args.quick)
    cfg = SketchConfig(**budgets, progress=False, seed=args.seed)
    plan = plan_chunks(len(clip), chunk, overlap)
    print(f"\n== {name}: {len(clip)} frames {clip.height}x{clip.width}, {len(plan)} chunks "
          f"of <= {chunk} sharing {overlap}, {budgets}", flush=True)  # fmt: skip
    chunks, times = [], []
    t0 = time.perf_counter()

    def done(c):
        times.append(time.perf_counter() - t0 - sum(times))
        chunks.append(c)

    sketch_long_clip(clip, cfg, chunk_frames=chunk, overlap=overlap, on_chunk=done,
                     progress=not args.quiet)  # fmt: skip
    total = time.perf_counter() - t0
    motion = default_motion(clip)
    seam = seam_pairs(plan)
    rows = []
    for mode in STITCH_MODES:
        points, widths = stitch_chunks(chunks, mode=mode)
        video = SketchVideo(points, widths, chunks[0].colors, clip.height, clip.width, clip.fps)
        fl = flicker(video.render(), motion=motion).per_pair
        jt = stroke_jitter(points, motion=motion).per_pair
        f_in, f_seam, f_ratio = _means(fl, seam)
        j_in, j_seam, j_ratio = _means(jt, seam)
        rows.append(dict(stitch=mode, flicker_inside=f_in, flicker_seam=f_seam,
                         flicker_ratio=f_ratio, jitter_inside=j_in, jitter_seam=j_seam,
                         jitter_ratio=j_ratio,
                         target_met=bool(f_ratio <= 1.5 and j_ratio <= 1.5)))  # fmt: skip
    head = (f"{'stitch':<9} {'flicker in':>10} {'at seam':>9} {'ratio':>6}   "
            f"{'jitter in':>9} {'at seam':>9} {'ratio':>6}")  # fmt: skip
    print(head)
    for r in rows:
        print(f"{r['stitch']:<9} {r['flicker_inside']:>10.4f} {r['flicker_seam']:>9.4f} "
              f"{r['flicker_ratio']:>6.2f}   {r['jitter_inside']:>9.3f} {r['jitter_seam']:>9.3f} "
              f"{r['jitter_ratio']:>6.2f}  {'MET' if r['target_met'] else 'MISS'} <= 1.5")  # fmt: skip
    print(f"time: {total:.0f} s ({', '.join(f'{t:.0f}' for t in times)} s per chunk)")
    return dict(clip=name, frames=len(clip), size=[clip.height, clip.width], chunk_frames=chunk,
                overlap=overlap, plan=plan, seam_pairs=int(seam.sum()),
                inside_pairs=int((~seam).sum()), settings=budgets, rows=rows, seconds=total,
                chunk_seconds=times)  # fmt: skip


# -- (c) memory -----------------------------------------------------------------------------------


def build_long_video(folder: Path, frames: int, size: int) -> tuple[Path, Path]:
    """A ``frames``-frame MP4 (OpenCV's mp4v) and its masks, from the synthetic clip chained
    forward and backward, written a chunk at a time."""
    from vecsketch.data import synthetic_clip
    from vecsketch.export import MovieWriter, write_png_frames

    src = synthetic_clip(frames=100, size=size)
    idx = chained(list(range(len(src))), frames)
    path, masks = folder / f"long_{frames}.mp4", folder / "masks"
    with MovieWriter(path, fps=src.fps, codec="mp4v") as movie:
        for a in range(0, frames, 100):
            sel = torch.tensor(idx[a : a + 100])
            movie.write(src.frames[sel])
            write_png_frames(src.masks[sel].float().expand(-1, 3, -1, -1), masks, first=a,
                             total=frames)  # fmt: skip
    return path, masks


def _high_water_mb() -> float:
    """This process's peak resident set since it started (its own: set afresh at exec)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return math.nan


def memory_worker(args) -> None:
    """One run in this fresh process: sketch ``--frames`` frames of the video, export them."""
    from vecsketch import SketchConfig
    from vecsketch.export import export_streamed
    from vecsketch.long_clip import sketch_long_clip
    from vecsketch.video import ClipReader

    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", message="no CLIP weights")
    cfg = SketchConfig(num_strokes=64, steps=10, warmup_steps=10, atlas_steps=20,
                       progress=False)  # fmt: skip
    reader = ClipReader(args.video, args.masks, crop="mask", size=args.size,
                        max_frames=args.frames)  # fmt: skip
    try:  # hand freed heap memory back to the OS so that the RSS baseline is honest
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except OSError:
        pass
    t0 = time.perf_counter()
    with PeakRSS() as sketching:
        video = sketch_long_clip(reader, cfg, chunk_frames=CHUNK, overlap=OVERLAP,
                                 checkpoint_dir=Path(args.out) / "checkpoints", progress=False)  # fmt: skip
    t1 = time.perf_counter()
    with PeakRSS() as exporting:
        export_streamed(video, args.out, frames=lambda a, b: reader.read(a, b).frames,
                        chunk=CHUNK, progress=False)  # fmt: skip
    t2 = time.perf_counter()
    result = dict(frames=video.num_frames, chunks=len(video.meta["long_clip"]["chunks"]),
                  sketch_mb=sketching.mb, export_mb=exporting.mb,
                  peak_mb=max(sketching.peak, exporting.peak) / 2**20 - sketching.base / 2**20,
                  base_mb=sketching.base / 2**20,
                  hwm_mb=_high_water_mb(),
                  sketch_s=t1 - t0, export_s=t2 - t1)  # fmt: skip
    Path(args.result).write_text(json.dumps(result))


def run_memory(args) -> dict:
    frames = (120, 20) if args.quick else (1000, 50)
    size = 64 if args.quick else 128
    print(f"\n== memory: {frames[0]} frames vs {frames[1]} from one MP4 at {size}x{size}, "
          f"chunks of {CHUNK} sharing {OVERLAP}, tiny budgets", flush=True)  # fmt: skip
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        video, masks = build_long_video(tmp, frames[0], size)
        env = dict(os.environ, VECSKETCH_CACHE=str(tmp / "cache"))
        for n in sorted(frames):
            out, result = tmp / f"out_{n}", tmp / f"result_{n}.json"
            cmd = [sys.executable, __file__, "--memory-worker", "--video", str(video),
                   "--masks", str(masks), "--frames", str(n), "--size", str(size),
                   "--out", str(out), "--result", str(result), "--threads", str(args.threads)]  # fmt: skip
            subprocess.run(cmd, check=True, env=env)
            runs[n] = json.loads(result.read_text())
    long, short = runs[frames[0]], runs[frames[1]]
    ratio = long["peak_mb"] / short["peak_mb"]
    print(f"{'frames':>7} {'chunks':>6} {'peak MB':>8} {'sketch MB':>9} {'export MB':>9} "
          f"{'VmHWM MB':>9} {'time s':>7}")  # fmt: skip
    for r in (short, long):
        print(f"{r['frames']:>7} {r['chunks']:>6} {r['peak_mb']:>8.0f} {r['sketch_mb']:>9.0f} "
              f"{r['export_mb']:>9.0f} {r['hwm_mb']:>9.0f} {r['sketch_s'] + r['export_s']:>7.0f}")  # fmt: skip
    print(f"peak memory {frames[0]} / {frames[1]} frames = {ratio:.2f} "
          f"({'MET' if ratio <= 1.5 else 'MISS'} <= 1.5)")  # fmt: skip
    return dict(size=size, runs=[short, long], ratio=ratio, target_met=bool(ratio <= 1.5))


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--parts", nargs="*", default=["synthetic", "blackswan", "memory"],
                    choices=["synthetic", "blackswan", "memory"])  # fmt: skip
    ap.add_argument("--quick", action="store_true", help="small clips and budgets (minutes)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", help="write the results as JSON")
    ap.add_argument("--quiet", action="store_true")
    # the memory worker (run by the benchmark itself, one fresh process per run)
    ap.add_argument("--memory-worker", action="store_true", help=argparse.SUPPRESS)
    for name in ("--video", "--masks", "--out", "--result"):
        ap.add_argument(name, help=argparse.SUPPRESS)
    ap.add_argument("--frames", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--size", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.memory_worker:
        memory_worker(args)
        return
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", message="no CLIP weights")
    results: dict = dict(time=time.strftime("%Y-%m-%d %H:%M:%S"), load=os.getloadavg(),
                         machine=f"{platform.machine()}, {os.cpu_count()} CPUs, "
                         f"{platform.python_implementation()} {platform.python_version()}, "
                         f"torch {torch.__version__}", threads=args.threads, quick=args.quick)  # fmt: skip
    t = time.perf_counter()
    with tempfile.TemporaryDirectory() as cache:  # flow computed here, not read from a cache
        os.environ["VECSKETCH_CACHE"] = cache
        results["seams"] = [run_seams(p, args) for p in args.parts if p != "memory"]
    if "memory" in args.parts:
        results["memory"] = run_memory(args)
    results["seconds"] = time.perf_counter() - t
    print(f"\ntotal {results['seconds'] / 60:.1f} min")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(results, indent=1))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

"""Sketching over torch.distributed: K processes against 1 at the same total frames per step.

    python benchmarks/bench_distributed.py                       # 1 and 2 CPU processes (gloo)
    python benchmarks/bench_distributed.py --procs 1 2 4 --frames-per-step 16 --json out/dist.json

Every process holds all control points, renders and scores its share of each step's frames; the
point gradients are summed (one all-reduce of T x N x 8 numbers plus the loss terms) and every
process takes the same Adam step. The clip is the synthetic one with an untrained atlas of the
default preset (it costs what a trained one does), the semantic term the weights-free edge loss.
Reported per setting: the median seconds per step over the timed steps (after warm-up steps),
the ratio to one process, the bytes all-reduced per step and the peak RSS of rank 0.

On a machine whose cores are already busy (these build machines' 2 vCPUs are about one core)
more processes cannot be faster: the ratio measures the overhead of splitting and communicating.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402
import torch.distributed as dist  # noqa: E402
import torch.multiprocessing as mp  # noqa: E402

from vecsketch.distributed import init_process_group  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, args: dict, out: str) -> None:
    import warnings

    from bench_raster import PeakRSS
    from vecsketch import SketchConfig, VideoSketcher
    from vecsketch.atlas import AtlasConfig, LayeredAtlas
    from vecsketch.data import synthetic_clip

    warnings.filterwarnings("ignore", message="no CLIP weights")
    torch.set_num_threads(args["threads"])
    if world > 1:
        init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank,
                           world_size=world)  # fmt: skip
    try:
        clip = synthetic_clip(frames=args["frames"], size=args["size"])
        atlas = LayeredAtlas(AtlasConfig.default(), args["size"], args["size"], args["frames"]).eval()
        cfg = SketchConfig(num_strokes=args["strokes"], steps=args["warmup"] + args["steps"],
                           frames_per_step=args["frames_per_step"], progress=False,
                           reanchor_every=0, visibility=False)  # fmt: skip
        stamps: list[float] = []
        with PeakRSS() as mem:
            VideoSketcher(cfg, process_group="auto" if world > 1 else None).fit(
                clip, atlas=atlas, callback=lambda info: stamps.append(time.perf_counter())
            )
        steps = [b - a for a, b in zip(stamps[args["warmup"]:], stamps[args["warmup"] + 1:], strict=False)]
        if rank == 0:
            Path(out).write_text(json.dumps(dict(step_s=statistics.median(steps), peak_mb=mem.mb)))
    finally:
        if world > 1:
            dist.destroy_process_group()


def run(procs: int, args: dict, tmp: Path) -> dict:
    out = tmp / f"procs{procs}.json"
    if procs == 1:
        _worker(0, 1, 0, args, str(out))
    else:
        mp.start_processes(_worker, args=(procs, _free_port(), args, str(out)), nprocs=procs,
                           join=True, start_method="spawn")  # fmt: skip
    return json.loads(out.read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--procs", type=int, nargs="*", default=[1, 2])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--strokes", type=int, default=64)
    ap.add_argument("--frames-per-step", type=int, default=8)
    ap.add_argument("--steps", type=int, default=20, help="timed steps")
    ap.add_argument("--warmup", type=int, default=3, help="untimed steps first")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per process")
    ap.add_argument("--json", help="write the results as JSON")
    a = ap.parse_args()
    args = dict(frames=a.frames, size=a.size, strokes=a.strokes, frames_per_step=a.frames_per_step,
                steps=a.steps, warmup=a.warmup, threads=a.threads)  # fmt: skip
    import tempfile

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in a.procs:
            r = run(k, args, Path(tmp))
            rows.append(dict(procs=k, **r))
    base = next((r for r in rows if r["procs"] == 1), rows[0])
    grad_bytes = a.frames * a.strokes * 8 * 4
    print(f"{a.frames} frames {a.size}x{a.size}, {a.strokes} strokes, {a.frames_per_step} frames per "
          f"step, {a.threads} thread(s) per process, cores {os.cpu_count()}, load {os.getloadavg()[0]:.1f}")
    print(f"{'procs':>5}  {'s/step':>7}  {'vs 1 proc':>9}  {'all-reduce B/step':>17}  {'peak MB (rank 0)':>16}")
    for r in rows:
        r["ratio_to_1"] = r["step_s"] / base["step_s"]
        r["allreduce_bytes"] = 0 if r["procs"] == 1 else grad_bytes + 32  # + the loss terms
        print(f"{r['procs']:>5}  {r['step_s']:>7.3f}  {r['ratio_to_1']:>9.2f}  "
              f"{r['allreduce_bytes']:>17,}  {r['peak_mb']:>16.0f}")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(dict(settings=args, rows=rows, time=time.strftime("%F %T")), indent=1))


if __name__ == "__main__":
    main()

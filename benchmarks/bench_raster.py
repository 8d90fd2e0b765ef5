"""Rasterizer benchmark: forward and forward+backward time and peak memory.

    python benchmarks/bench_raster.py                       # the issue's table, default threads
    python benchmarks/bench_raster.py --json out/raster.json
    python benchmarks/bench_raster.py --threads 1 2 2:ACTIVE  # compare thread settings
    python benchmarks/bench_raster.py --quick               # fewer repeats, no reference
    python benchmarks/bench_raster.py --backends numba torch  # compiled kernels vs tensor path
    python benchmarks/bench_raster.py --settings numba:1 numba:2 torch:1  # chosen combinations

Rows: 16, 64, 256, 1024 strokes at 224x224 and 512x512, width 1.5, short strokes (each control
point within +-0.025 of the canvas of the previous one, CLIPasso's initialisation) and long ones
(+-0.15), plus a video batch of 50 frames x 16 strokes at 224x224. Each row also runs the dense
reference renderer (``render_strokes_reference``) in the same process where it is affordable
and prints the speed ratio, and compares forward+backward with DiffVG's CPU timings measured on
this kind of machine (2 cores; quoted in the issue, DiffVG itself needs a C++ build).

Each backend (``vecsketch.raster.set_backend``: the compiled numba kernels, the tensor path) and
thread setting runs in its own process, after one warm-up call (numba compiles on first use and
caches on disk; that one-time cost is not a call's time). The last lines give each setting's
time relative to the first, row by row, measured in the same run. A process per setting also
because OpenMP's wait policy is read once at start.
Peak memory is the process's resident-set growth during the call, sampled every 0.5 ms (CPU), in a
separate process with a fixed malloc mmap threshold (so RSS tracks live memory; timing runs
without it), or ``torch.cuda.max_memory_allocated`` (CUDA).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

# DiffVG forward+backward on CPU (2 cores), CLIPasso settings (2x2 samples), and its
# prefiltering mode, from the issue. Keys: (strokes, size, kind).
DIFFVG_2X2_MS = {(16, 224, "short"): 251, (64, 224, "long"): 409, (256, 224, "long"): 956,
                 (1024, 224, "long"): 3500, (64, 512, "long"): 1900}  # fmt: skip
DIFFVG_PREFILTER_MS = {(16, 224, "long"): 57, (64, 224, "long"): 62, (256, 224, "long"): 154}


def rows():
    out = []
    for size in (224, 512):
        for kind in ("short", "long"):
            for n in (16, 64, 256, 1024):
                out.append(dict(frames=1, strokes=n, size=size, kind=kind))
    out.append(dict(frames=50, strokes=16, size=224, kind="short"))
    return out


class PeakRSS:
    """Peak resident-set growth of this process while the block runs (Linux /proc)."""

    def __init__(self):
        self.page = os.sysconf("SC_PAGE_SIZE")

    def _rss(self):
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * self.page

    def __enter__(self):
        self.base = self._rss()
        self.peak = self.base
        self.stop = False
        self.thread = threading.Thread(target=self._poll, daemon=True)
        self.thread.start()
        return self

    def _poll(self):
        while not self.stop:
            self.peak = max(self.peak, self._rss())
            time.sleep(0.0005)

    def __exit__(self, *exc):
        self.stop = True
        self.thread.join()
        self.peak = max(self.peak, self._rss())
        self.mb = (self.peak - self.base) / 2**20


def row_key(r: dict) -> tuple:
    """What identifies a row across workers and thread settings."""
    return (r["frames"], r["strokes"], r["size"], r["kind"])


def scene(torch, frames, strokes, size, kind, device, seed=0):
    g = torch.Generator().manual_seed(seed)
    spread = 0.025 if kind == "short" else 0.15
    start = torch.rand(frames, strokes, 1, 2, generator=g)
    steps = (torch.rand(frames, strokes, 3, 2, generator=g) * 2 - 1) * spread
    pts = torch.cat([start, start + steps.cumsum(2)], 2) * size
    return pts.to(device)


def time_call(torch, fn, repeats, device):
    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize()

    fn()
    sync()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        sync()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3, min(ts) * 1e3


def peak_memory(torch, fn, device):
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        fn()
        torch.cuda.synchronize()
        return (torch.cuda.max_memory_allocated() - base) / 2**20
    try:  # hand freed heap memory back to the OS so that the RSS baseline is honest
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except OSError:
        pass
    with PeakRSS() as m:
        fn()
    return m.mb


def worker(args):
    import torch

    import vecsketch.raster as vr
    from vecsketch import render_strokes, render_strokes_reference

    if args.num_threads:
        torch.set_num_threads(args.num_threads)
    vr.set_backend(args.backend)
    device = torch.device(args.device)
    results = []
    for r in rows():
        if args.only and f"{r['strokes']}x{r['size']}{r['kind']}f{r['frames']}" not in args.only:
            continue
        pts = scene(torch, r["frames"], r["strokes"], r["size"], r["kind"], device)
        H = W = r["size"]
        p = pts.clone().requires_grad_()

        def fwd(pts=pts, H=H, W=W):
            with torch.no_grad():
                render_strokes(pts, 1.5, height=H, width=W)

        def fwd_bwd(renderer=render_strokes, p=p, H=H, W=W):
            out = renderer(p, 1.5, height=H, width=W)
            out.sum().backward()

        if args.phase == "memory":
            fwd_bwd()  # warm: one-time tables and allocator growth are not the call's memory
            print(json.dumps(dict(r, peak_mb=peak_memory(torch, fwd_bwd, device))), flush=True)
            continue
        reps = args.repeats
        f_med, f_min = time_call(torch, fwd, reps, device)
        fb_med, fb_min = time_call(torch, fwd_bwd, reps, device)
        inputs_mb = pts.numel() * 4 / 2**20
        row = dict(r, fwd_ms=f_med, fwd_min_ms=f_min, fwd_bwd_ms=fb_med, fwd_bwd_min_ms=fb_min,
                   image_mb=r["frames"] * 3 * H * W * 4 / 2**20, inputs_mb=inputs_mb)  # fmt: skip
        work = r["frames"] * r["strokes"] * H * W
        if not args.no_reference and work <= args.reference_limit:
            ref_ms, _ = time_call(torch, lambda: fwd_bwd(render_strokes_reference), 1, device)
            row["reference_fwd_bwd_ms"] = ref_ms
            row["speedup_vs_reference"] = ref_ms / fb_med
        key = (r["strokes"], r["size"], r["kind"])
        if r["frames"] == 1 and key in DIFFVG_2X2_MS:
            row["diffvg_2x2_ms"] = DIFFVG_2X2_MS[key]
            row["speedup_vs_diffvg_2x2"] = DIFFVG_2X2_MS[key] / fb_med
        if r["frames"] == 1 and key in DIFFVG_PREFILTER_MS:
            row["diffvg_prefilter_ms"] = DIFFVG_PREFILTER_MS[key]
            row["speedup_vs_diffvg_prefilter"] = DIFFVG_PREFILTER_MS[key] / fb_med
        results.append(row)
        print(json.dumps(row), flush=True)
    return results


def parse_setting(s):
    threads, _, policy = s.partition(":")
    return int(threads), (policy or "PASSIVE").upper()


def targets(results):
    """The issue's targets, judged on the rows that have them."""
    lines = []
    for r in results:
        key = f"{r['strokes']} {r['kind']} strokes at {r['size']}^2"
        if "diffvg_2x2_ms" in r:
            ok = r["speedup_vs_diffvg_2x2"] >= 10
            lines.append(
                f"{'MET ' if ok else 'MISS'} >=10x DiffVG 2x2, {key}: {r['speedup_vs_diffvg_2x2']:.1f}x"
            )
        if "diffvg_prefilter_ms" in r:
            ok = r["speedup_vs_diffvg_prefilter"] >= 3
            lines.append(f"{'MET ' if ok else 'MISS'} >=3x DiffVG prefiltered, {key}: "
                         f"{r['speedup_vs_diffvg_prefilter']:.1f}x")  # fmt: skip
        if r["frames"] == 50:
            lines.append(f"{'MET ' if r['fwd_bwd_ms'] < 500 else 'MISS'} 50-frame batch fwd+bwd < 0.5 s: "
                         f"{r['fwd_bwd_ms']:.0f} ms")  # fmt: skip
            extra = r["peak_mb"]
            lines.append(f"{'MET ' if extra < 200 else 'MISS'} 50-frame batch peak memory < 200 MB above "
                         f"inputs: {extra:.0f} MB")  # fmt: skip
    return lines


def main():
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--json", help="write all results to this JSON file")
    ap.add_argument("--threads", nargs="*", default=["1", "2"],
                    help="settings THREADS[:PASSIVE|ACTIVE] (OpenMP wait policy), each in its own process")  # fmt: skip
    ap.add_argument("--backends", nargs="*", default=["numba", "torch"],
                    help="rasterizer backends (vecsketch.raster.set_backend), each in its own process")  # fmt: skip
    ap.add_argument("--settings", nargs="*",
                    help="BACKEND:THREADS[:POLICY] combinations instead of --backends x --threads")  # fmt: skip
    ap.add_argument("--backend", default="auto", help=argparse.SUPPRESS)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=11)
    ap.add_argument("--quick", action="store_true", help="3 repeats, no reference renderer")
    ap.add_argument("--no-reference", action="store_true")
    ap.add_argument("--reference-limit", type=float, default=1e6,
                    help="run the dense reference where frames*strokes*H*W is at most this")  # fmt: skip
    ap.add_argument("--only", nargs="*", help="row keys like 64x224longf1")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--phase", choices=["time", "memory"], default="time", help=argparse.SUPPRESS)
    ap.add_argument("--num-threads", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.quick:
        args.repeats, args.no_reference = 3, True
    if args.worker:
        worker(args)
        return

    src = str(Path(__file__).resolve().parents[1] / "src")
    all_results = {}
    settings = [(b, t) for b in args.backends for t in args.threads]
    if args.settings:
        settings = [tuple(x.split(":", 1)) for x in args.settings]
    for backend, setting in settings:
        threads, policy = parse_setting(setting)
        env = dict(
            os.environ,
            OMP_WAIT_POLICY=policy,
            PYTHONPATH=src + os.pathsep + os.environ.get("PYTHONPATH", ""),
        )
        cmd = [sys.executable, __file__, "--worker", "--num-threads", str(threads), "--device", args.device,
               "--repeats", str(args.repeats), "--reference-limit", str(args.reference_limit),
               "--backend", backend]  # fmt: skip
        if args.no_reference:
            cmd.append("--no-reference")
        if args.only:
            cmd += ["--only", *args.only]
        label = f"{backend}, {threads} thread{'s' if threads > 1 else ''}, OMP_WAIT_POLICY={policy}"
        print(f"== {label}", flush=True)
        # Timing with the default allocator; peak memory in a second process with a fixed mmap
        # threshold (large buffers are mapped and unmapped, so RSS tracks live memory), which
        # would itself slow the timed calls by up to 1.6x (page faults on every large tensor).
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        menv = dict(env)
        menv.setdefault("MALLOC_MMAP_THRESHOLD_", "131072")
        mproc = subprocess.run(
            cmd + ["--phase", "memory"], env=menv, capture_output=True, text=True
        )
        for pr in (proc, mproc):
            if pr.returncode:
                print(pr.stderr, file=sys.stderr)
                raise SystemExit(f"worker failed for {label}")
        res = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
        mem = {
            row_key(m): m["peak_mb"]
            for m in (
                json.loads(line) for line in mproc.stdout.splitlines() if line.startswith("{")
            )
        }
        for r in res:
            r["peak_mb"] = mem[row_key(r)]
        all_results[label] = res
        print(f"{'frames':>6} {'strokes':>7} {'size':>5} {'kind':>5} | {'fwd ms':>8} {'fwd+bwd ms':>10} "
              f"{'(min)':>7} {'peak MB':>8} | {'vs ref':>8} {'vs DiffVG 2x2':>13} {'vs prefilt':>10}")  # fmt: skip
        for r in res:

            def fmt(k, r=r):
                return f"{r[k]:.0f}x" if k in r else "-"

            print(f"{r['frames']:>6} {r['strokes']:>7} {r['size']:>5} {r['kind']:>5} | {r['fwd_ms']:>8.1f} "
                  f"{r['fwd_bwd_ms']:>10.1f} {r['fwd_bwd_min_ms']:>7.1f} {r['peak_mb']:>8.1f} | {fmt('speedup_vs_reference'):>8} "
                  f"{fmt('speedup_vs_diffvg_2x2'):>13} {fmt('speedup_vs_diffvg_prefilter'):>10}")  # fmt: skip
        for line in targets(res):
            print("  " + line)
    if len(all_results) > 1:
        base_label = next(iter(all_results))
        print(f"\nfwd+bwd time relative to '{base_label}' (lower is better):")
        base = {row_key(r): r["fwd_bwd_ms"] for r in all_results[base_label]}
        for label, res in all_results.items():
            ratios = [r["fwd_bwd_ms"] / base[row_key(r)] for r in res]
            print(f"  {label:<48} median ratio {statistics.median(ratios):.2f} "
                  f"(min {min(ratios):.2f}, max {max(ratios):.2f})")  # fmt: skip
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        meta = dict(python=platform.python_version(), machine=platform.machine(), cpus=os.cpu_count(),
                    load_average=os.getloadavg(), time=time.strftime("%Y-%m-%d %H:%M:%S"))  # fmt: skip
        Path(args.json).write_text(json.dumps(dict(meta=meta, results=all_results), indent=1))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

"""Layered neural atlas: quality against training time, default preset vs NLA's architecture.

For each clip (the synthetic clip with known motion, and blackswan as the paper prepares it:
``load_clip(..., max_frames=50, crop="mask", size=224)``), each preset and each time budget, one
training run in its own process (so its peak memory is its own), then:

- reconstruction PSNR (mean and worst frame), alpha/mask IoU (mean and worst frame);
- on the synthetic clip, the correspondence error of M_f over the frame pairs
  (0, 6), (0, 12), (0, 23), (10, 20) (mean and median, pixels);
- steps, steps/second, training seconds, wall seconds (flow + initialisation included), peak
  resident memory.

Also, during each run, PSNR / IoU / correspondence at a few intermediate times (the curve; the
run's learning rate has not finished decaying there).

    python benchmarks/bench_atlas.py                 # full: 5 min synthetic, 15 min blackswan
    python benchmarks/bench_atlas.py --quick         # 1 / 2 minute budgets
    python benchmarks/bench_atlas.py --seconds 120 --clips synthetic --json out.json

Timings depend on the machine and its load: run on a quiet machine (or say that it was shared).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch: see DEVELOPERS.md

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

TARGETS = {
    "synthetic": "median <= 0.6 px and mean <= 1.0 px per pair in <= 300 s, IoU >= 0.97",
    "blackswan": "PSNR >= 36 dB in 900 s, IoU >= 0.97",
}
FULL_SECONDS = {"synthetic": [300.0], "blackswan": [900.0]}
QUICK_SECONDS = {"synthetic": [60.0], "blackswan": [120.0]}


def _load(clip_name: str):
    from vecsketch.data import shared_data_path, synthetic_clip
    from vecsketch.video import load_clip

    if clip_name == "synthetic":
        return synthetic_clip(frames=24, size=128, seed=0)
    if clip_name == "synthetic-camera":
        return synthetic_clip(frames=24, size=128, seed=0, camera_motion=True)
    if clip_name == "blackswan":
        root = shared_data_path("blackswan")
        return load_clip(root / "frames", root / "masks", max_frames=50, crop="mask", size=224)
    raise SystemExit(f"unknown clip {clip_name!r}")


def _evaluate(atlas, clip) -> dict:
    from vecsketch.atlas import correspondence_error

    ps = atlas.psnr(clip)
    out = {"psnr_mean": float(ps.mean()), "psnr_min": float(ps.min())}
    if clip.masks is not None:
        iou = atlas.mask_iou(clip)
        out.update(iou_mean=float(iou.mean()), iou_min=float(iou.min()))
    if clip.foreground_affine is not None:
        res = correspondence_error(atlas, clip)
        out["corr_mean"] = res.mean
        out["corr_median"] = res.median
        out["corr_pairs"] = [
            {"pair": [p.t, p.t2], "mean": p.mean, "median": p.median, "p90": p.p90, "max": p.max}
            for p in res.pairs
        ]
    return out


def worker(spec: dict) -> dict:
    """One training run (in a child process); returns its measurements."""
    import torch

    from vecsketch.atlas import AtlasConfig, fit_atlas
    from vecsketch.flow import compute_flow

    torch.set_num_threads(spec["threads"])
    clip = _load(spec["clip"])
    cfg = AtlasConfig.from_preset(spec["preset"], **spec.get("overrides", {}))
    t0 = time.perf_counter()
    flow = compute_flow(clip, method=cfg.flow_method, threshold=cfg.flow_threshold)
    flow_s = time.perf_counter() - t0
    budget = spec["seconds"]
    marks = sorted({round(budget * f, 1) for f in spec.get("curve", [])} - {budget})
    curve: list[dict] = []

    def callback(step, logs, atlas):
        # fit_atlas does not count callback time, so evaluating here leaves the budget intact.
        if len(curve) < len(marks) and logs["seconds"] >= marks[len(curve)]:
            atlas.eval()
            curve.append(
                {"seconds": round(logs["seconds"], 1), "step": step, **_evaluate(atlas, clip)}
            )
            atlas.train()

    t1 = time.perf_counter()
    atlas = fit_atlas(
        clip,
        cfg,
        max_seconds=budget,
        steps=spec.get("steps") or cfg.steps,
        progress=False,
        flow=flow,
        callback=callback if marks else None,
    )
    wall = time.perf_counter() - t1 + flow_s
    result = {
        **spec,
        "steps_done": atlas.info["steps"],
        "train_seconds": atlas.info["seconds"],
        "steps_per_second": atlas.info["steps"] / max(atlas.info["seconds"], 1e-9),
        "wall_seconds": wall,
        "flow_seconds": flow_s,
        "parameters": atlas.num_parameters()["total"],
        "stopped_by": atlas.info["stopped_by"],
        **_evaluate(atlas, clip),
        "curve": curve,
        # ru_maxrss is in KiB on Linux
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    return result


def _run_child(spec: dict) -> dict:
    env = dict(os.environ)
    src = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (src, env.get("PYTHONPATH")) if p)
    proc = subprocess.run(
        [sys.executable, os.path.abspath(__file__), "--worker", json.dumps(spec)],
        capture_output=True,
        text=True,
        env=env,
    )
    if proc.returncode != 0:
        raise SystemExit(f"benchmark run {spec} failed:\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _fmt(v, spec=".2f") -> str:
    return "-" if v is None else format(v, spec)


def table(rows: list[dict]) -> str:
    head = (
        f"{'clip':<10} {'preset':<8} {'budget':>6} {'steps':>6} {'st/s':>6} {'PSNR':>6} "
        f"{'min':>6} {'IoU':>6} {'min':>6} {'corr':>6} {'med':>6} {'worst':>6} {'MB':>6}"
    )
    out = [head, "-" * len(head)]
    for r in rows:
        worst = max((p["mean"] for p in r.get("corr_pairs", [])), default=None)
        out.append(
            f"{r['clip']:<10} {r['preset']:<8} {r['seconds']:6.0f} {r['steps_done']:6d} "
            f"{r['steps_per_second']:6.2f} {r['psnr_mean']:6.2f} {r['psnr_min']:6.2f} "
            f"{_fmt(r.get('iou_mean'), '.3f'):>6} {_fmt(r.get('iou_min'), '.3f'):>6} "
            f"{_fmt(r.get('corr_mean'), '.3f'):>6} {_fmt(r.get('corr_median'), '.3f'):>6} "
            f"{_fmt(worst, '.3f'):>6} {r['peak_rss_mb']:6.0f}"
        )
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--clips",
        default="synthetic,blackswan",
        help="comma list: synthetic, synthetic-camera, blackswan",
    )
    ap.add_argument("--presets", default="default,nla", help="comma list: default, nla")
    ap.add_argument(
        "--seconds",
        type=float,
        nargs="*",
        default=None,
        help="training budgets in seconds (default: 300 synthetic, 900 blackswan)",
    )
    ap.add_argument("--quick", action="store_true", help="60 s synthetic, 120 s blackswan")
    ap.add_argument(
        "--curve",
        type=float,
        nargs="*",
        default=[0.2, 0.5],
        help="also evaluate at these fractions of each budget",
    )
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="AtlasConfig overrides for the default preset, e.g. samples=4096",
    )
    ap.add_argument("--json", metavar="PATH", help="write all measurements as JSON")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0

    overrides = {}
    for kv in args.set:
        key, _, value = kv.partition("=")
        overrides[key] = json.loads(value)
    rows = []
    for clip in args.clips.split(","):
        budgets = args.seconds or (QUICK_SECONDS if args.quick else FULL_SECONDS).get(clip, [300.0])
        for preset in args.presets.split(","):
            for seconds in budgets:
                spec = {
                    "clip": clip,
                    "preset": preset,
                    "seconds": seconds,
                    "threads": args.threads,
                    "curve": args.curve,
                    "overrides": overrides if preset == "default" else {},
                    "steps": 10**7,
                }
                print(
                    f"running {clip} / {preset} / {seconds:.0f} s ...", file=sys.stderr, flush=True
                )
                rows.append(_run_child(spec))
                print(table(rows[-1:]).splitlines()[-1], file=sys.stderr, flush=True)
    print(table(rows))
    for r in rows:
        if r.get("corr_pairs"):
            pairs = "  ".join(
                f"({p['pair'][0]},{p['pair'][1]}) {p['mean']:.3f}/{p['median']:.3f}"
                for p in r["corr_pairs"]
            )
            print(
                f"{r['clip']} {r['preset']} {r['seconds']:.0f}s  per pair mean/median px: {pairs}"
            )
        for c in r["curve"]:
            extra = f" corr {c['corr_mean']:.3f}/{c['corr_median']:.3f}" if "corr_mean" in c else ""
            print(
                f"  curve {r['clip']} {r['preset']} at {c['seconds']:.0f}s (step {c['step']}): "
                f"PSNR {c['psnr_mean']:.2f} IoU {c.get('iou_mean', float('nan')):.3f}{extra}"
            )
    print("targets: " + "; ".join(f"{k}: {v}" for k, v in TARGETS.items()))
    if args.json:
        import torch

        meta = {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "machine": platform.machine(),
            "cpus": os.cpu_count(),
            "threads": args.threads,
            "load_average_at_end": os.getloadavg(),
            "time": time.strftime("%Y-%m-%d %H:%M:%S"),
        }
        with open(args.json, "w") as f:
            json.dump({"meta": meta, "runs": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Cost of one optimisation step of the sketch losses (forward + backward), per configuration.

Every configuration runs in its own subprocess (so each gets its own peak-memory figure) on the
same random-init CLIP tower (timing needs no weights) and the same random frames, and is compared
with the reference configuration (plain + 4 fresh augmented views, embedding term, no target
cache) measured in the same run. The first step of each configuration is a warm-up (it fills the
caches) and is not timed.

    python benchmarks/bench_losses.py                      # RN101, 2 frames per step
    python benchmarks/bench_losses.py --frames 22 --steps 1 --json out/losses.json

Columns: sketch/target = images pushed through the tower per step (sketch with autograd, target
without); s/step; s/frame; peak RSS of the worker process and its growth over the model alone;
speed-up against the reference row.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch: see DEVELOPERS.md
try:  # run from a checkout without installing
    import vecsketch  # noqa: F401
except ImportError:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

CONFIGS: dict[str, dict] = {
    # The baseline: the reference setting, target features recomputed every step.
    "reference (uncached)": {"kind": "semantic", "reference": True, "cache_targets": False},
    "reference + target cache": {"kind": "semantic", "reference": True},
    "default (plain + 1 aug)": {"kind": "semantic"},
    "default, pool of 8 draws": {"kind": "semantic", "augment_pool": 8},
    "plain only, no embedding": {"kind": "semantic", "num_augs": 0, "embedding_weight": 0.0},
    "EdgeStructureLoss (fallback)": {"kind": "edge"},
}


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def worker(name: str, args: argparse.Namespace) -> dict:
    import torch

    torch.set_num_threads(args.threads)
    from vecsketch.losses import EdgeStructureLoss, SemanticLoss

    cfg = dict(CONFIGS[name])
    kind = cfg.pop("kind")
    tower = None
    if kind == "semantic":
        from vecsketch.clip import create_visual

        tower = create_visual(args.tower)
    g = torch.Generator().manual_seed(0)
    k, s = args.frames, args.size
    targets = torch.rand(k, 3, s, s, generator=g)
    sketch = torch.ones(k, 3, s, s)
    sketch[:, :, s // 3 : s // 3 + 2] = 0.0  # a few dark lines so the sketch is not blank
    sketch[:, :, :, s // 2 : s // 2 + 2] = 0.0
    frames = torch.arange(k)
    base_rss = _rss_mb()

    if kind == "semantic":
        opts = {"frames_per_step": k, "generator": torch.Generator().manual_seed(1)}
        if cfg.pop("reference", False):
            loss = SemanticLoss.reference(tower, **opts, **cfg)
        else:
            loss = SemanticLoss(tower, **opts, **cfg)
        calls = {"sketch": 0, "target": 0}
        inner = tower.forward_features

        def counting(images, layers):
            calls["sketch" if torch.is_grad_enabled() else "target"] += images.shape[0]
            return inner(images, layers)

        tower.forward_features = counting  # instance attribute: counts images per pass
    else:
        loss = EdgeStructureLoss()
        calls = {"sketch": k, "target": k}

    def step() -> float:
        x = sketch.clone().requires_grad_(True)
        t0 = time.perf_counter()
        value = loss(rendered=x, targets=targets, frames=frames)
        value.backward()
        return time.perf_counter() - t0

    step()  # warm-up: allocations, caches
    if kind == "semantic":
        calls.update(sketch=0, target=0)
    times = [step() for _ in range(args.steps)]
    per_step = sorted(times)[len(times) // 2]
    return {
        "config": name,
        "tower": args.tower if kind == "semantic" else "-",
        "frames": k,
        "views_per_frame": (int(loss.include_plain) + loss.num_augs) if kind == "semantic" else 1,
        "sketch_images_per_step": calls["sketch"] / (args.steps if kind == "semantic" else 1),
        "target_images_per_step": calls["target"] / (args.steps if kind == "semantic" else 1),
        "seconds_per_step": per_step,
        "seconds_per_frame": per_step / k,
        "all_step_seconds": times,
        "peak_rss_mb": _rss_mb(),
        "peak_rss_growth_mb": _rss_mb() - base_rss,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tower", default="RN101", help="CLIP architecture (random init)")
    p.add_argument("--frames", type=int, default=2, help="frames per step (reference: 22)")
    p.add_argument("--steps", type=int, default=3, help="timed steps per configuration")
    p.add_argument("--size", type=int, default=224, help="canvas size in pixels")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--only", nargs="*", default=None, help="subset of configuration names")
    p.add_argument("--json", default=None, help="write the results to this file")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    if args.worker is not None:
        print(json.dumps(worker(args.worker, args)))
        return 0

    names = list(CONFIGS) if not args.only else args.only
    if names[0] != "reference (uncached)":
        names = ["reference (uncached)", *[n for n in names if n != "reference (uncached)"]]
    rows = []
    for name in names:
        if name not in CONFIGS:
            p.error(f"unknown configuration {name!r}; known: {list(CONFIGS)}")
        cmd = [
            sys.executable,
            __file__,
            "--worker",
            name,
            "--tower",
            args.tower,
            "--frames",
            str(args.frames),
            "--steps",
            str(args.steps),
            "--size",
            str(args.size),
            "--threads",
            str(args.threads),
        ]
        out = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if out.returncode:
            sys.stderr.write(out.stderr)
            return out.returncode
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(f"  done: {name} ({rows[-1]['seconds_per_step']:.2f} s/step)", file=sys.stderr)

    import torch

    base = rows[0]["seconds_per_step"]
    header = (
        f"{'configuration':30s} {'views':>5s} {'sketch':>6s} {'target':>6s} "
        f"{'s/step':>8s} {'s/frame':>8s} {'peak MB':>8s} {'+MB':>7s} {'speed-up':>8s}"
    )
    print(
        f"torch {torch.__version__}, {args.threads} threads, tower {args.tower} (random init), "
        f"{args.frames} frames/step, {args.size}x{args.size}, median of {args.steps} steps"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        r["speedup_vs_reference"] = base / r["seconds_per_step"]
        print(
            f"{r['config']:30s} {r['views_per_frame']:5d} {r['sketch_images_per_step']:6.0f} "
            f"{r['target_images_per_step']:6.0f} {r['seconds_per_step']:8.3f} "
            f"{r['seconds_per_frame']:8.3f} {r['peak_rss_mb']:8.0f} "
            f"{r['peak_rss_growth_mb']:7.0f} {r['speedup_vs_reference']:7.1f}x"
        )
    ref = rows[0]
    print(
        f"reference setting at 22 frames/step: ~{ref['seconds_per_frame'] * 22:.1f} s/step "
        "(s/frame x 22)"
    )
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(
                {
                    "args": {k: v for k, v in vars(args).items() if k != "worker"},
                    "torch": torch.__version__,
                    "rows": rows,
                },
                f,
                indent=2,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

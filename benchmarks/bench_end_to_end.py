"""End-to-end time per clip (atlas included) against a reference checkout, in the same run.

    git worktree add --detach ../ref <main's commit>
    python benchmarks/bench_end_to_end.py --reference ../ref/src --json out/end_to_end.json
    python benchmarks/bench_end_to_end.py --reference ../ref/src --clips dog --paired

Issue 16's target 7: the time from a clip to its sketch - the atlas trained from scratch, then
``VideoSketcher(SketchConfig()).fit`` - no more than today's main's, measured in the same run on
the same machine. Each clip runs once with this checkout's ``src`` and once with
``--reference`` (a ``src`` folder of another checkout), each in a fresh interpreter that imports
only that tree, so that neither version warms the other's caches. The two alternate which goes
first from clip to clip; with ``--paired`` they run at the same time, one pinned to each of the
first two cores (swapped from clip to clip), so that both see the same machine load. Before
the timed runs each version sketches a tiny synthetic clip once, untimed: the compiled raster
kernels are cached per checkout, and a fresh checkout would otherwise pay their compilation
(about a minute) inside its first clip.

Printed per clip: atlas and sketch seconds of each version, the ratio of the totals (ours over
the reference; <= 1 meets the target), each child's peak memory, and whether the two sketches
are the same to the bit (SHA-256 of the final control points and widths), which they should be
when the reference differs only in structure.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
HERE = Path(__file__).resolve().parent
OURS = HERE.parents[0] / "src"
CLIPS = ("blackswan", "dog", "horsejump-high", "dance-twirl")

# Runs in the child, against whichever vecsketch its PYTHONPATH holds (only long-standing
# public names, so that an older checkout runs it too).
CHILD = r"""
import hashlib, json, os, resource, sys, time, warnings
import torch
torch.set_num_threads(int(os.environ["E2E_THREADS"]))
warnings.filterwarnings("ignore", message="no CLIP weights")
import vecsketch
from vecsketch import SketchConfig, VideoSketcher
from vecsketch.atlas import AtlasConfig, fit_atlas
from vecsketch.data import shared_data_path, synthetic_clip
from vecsketch.video import load_clip

name, quick = os.environ["E2E_CLIP"], os.environ["E2E_QUICK"] == "1"
if name == "synthetic":
    clip = synthetic_clip(frames=12, size=96)
else:
    root = shared_data_path(name)
    clip = load_clip(root / "frames", masks=root / "masks", crop="mask", size=224,
                     max_frames=16 if quick else 50)
cfg = SketchConfig(progress=False)
if quick:
    cfg = cfg.replace(num_strokes=24, steps=60, atlas_steps=400)
t0 = time.perf_counter()
atlas = fit_atlas(clip, AtlasConfig.from_preset(cfg.atlas_preset, seed=cfg.seed),
                  steps=cfg.atlas_steps, max_seconds=cfg.atlas_seconds, progress=False)
t1 = time.perf_counter()
video = VideoSketcher(cfg).fit(clip, atlas=atlas)
t2 = time.perf_counter()
digest = hashlib.sha256()
for x in (video.points, video.widths):
    digest.update(x.detach().contiguous().numpy().tobytes())
print("E2E " + json.dumps(dict(
    source=os.path.dirname(vecsketch.__file__), atlas_s=t1 - t0, sketch_s=t2 - t1,
    total_s=t2 - t0, peak_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    sha256=digest.hexdigest(), frames=clip.num_frames)))
"""


def _child(
    src: Path, clip: str, args, core: int | None, quick: bool | None = None
) -> subprocess.Popen:
    quick = args.quick if quick is None else quick
    env = dict(os.environ, PYTHONPATH=str(src), E2E_CLIP=clip, E2E_QUICK="1" if quick else "0",
               E2E_THREADS=str(args.threads), OMP_WAIT_POLICY="PASSIVE")  # fmt: skip
    preexec = None
    if core is not None:
        preexec = lambda: os.sched_setaffinity(0, {core})  # noqa: E731
    return subprocess.Popen([sys.executable, "-c", CHILD], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=preexec)  # fmt: skip


def _result(proc: subprocess.Popen, label: str) -> dict:
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise SystemExit(f"the {label} run failed (exit {proc.returncode}):\n{err[-3000:]}")
    line = next(s for s in out.splitlines() if s.startswith("E2E "))
    return json.loads(line[4:])


def run_clip(clip: str, index: int, args) -> dict:
    versions = [("ours", OURS), ("reference", Path(args.reference).resolve())]
    if index % 2:
        versions.reverse()  # alternate who goes first (or who gets core 0)
    results = {}
    if args.paired:
        procs = [
            (label, _child(src, clip, args, core)) for core, (label, src) in enumerate(versions)
        ]
        for label, proc in procs:
            results[label] = _result(proc, label)
    else:
        for label, src in versions:
            results[label] = _result(_child(src, clip, args, None), label)
    ours, ref = results["ours"], results["reference"]
    row = dict(clip=clip, ours=ours, reference=ref, ratio=ours["total_s"] / ref["total_s"],
               same_sketch=ours["sha256"] == ref["sha256"], first=versions[0][0])  # fmt: skip
    print(f"  {clip:<15} ours {ours['atlas_s']:6.0f} + {ours['sketch_s']:5.0f} = {ours['total_s']:6.0f} s "
          f"({ours['peak_mb']:4.0f} MB) | reference {ref['atlas_s']:6.0f} + {ref['sketch_s']:5.0f} = "
          f"{ref['total_s']:6.0f} s ({ref['peak_mb']:4.0f} MB) | ratio {row['ratio']:.3f} "
          f"{'MET' if row['ratio'] <= 1 else 'MISS'} | same sketch: {row['same_sketch']}", flush=True)  # fmt: skip
    return row


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--reference", required=True, help="the src folder of the checkout to compare with"
    )
    ap.add_argument("--clips", nargs="*", default=list(CLIPS), choices=CLIPS + ("synthetic",))
    ap.add_argument("--threads", type=int, default=1, help="torch threads per run")
    ap.add_argument(
        "--paired", action="store_true", help="run both versions at once, one core each"
    )
    ap.add_argument("--quick", action="store_true", help="short clips and budgets (a smoke test)")
    ap.add_argument(
        "--no-warmup", action="store_true", help="skip the untimed synthetic run per version"
    )
    ap.add_argument("--json", help="write the rows as JSON")
    args = ap.parse_args()
    if not (Path(args.reference) / "vecsketch" / "__init__.py").is_file():
        ap.error(f"--reference {args.reference!r}: expected a src folder holding vecsketch/")
    if args.paired and len(os.sched_getaffinity(0)) < 2:
        ap.error("--paired needs two cores")
    print(
        f"ours: {OURS}\nreference: {Path(args.reference).resolve()}\nload {os.getloadavg()}",
        flush=True,
    )
    if not args.no_warmup:
        for label, src in (("ours", OURS), ("reference", Path(args.reference).resolve())):
            _result(_child(src, "synthetic", args, None, quick=True), f"{label} warm-up")
        print("  warmed up (one untimed synthetic run per version)", flush=True)
    rows = [run_clip(clip, i, args) for i, clip in enumerate(args.clips)]
    print("\n| clip | ours: atlas + sketch = total (s) | reference (s) | ratio (<= 1) | peak MB ours / ref | "
          "same sketch |\n|---|---|---|---|---|---|")  # fmt: skip
    for r in rows:
        o, f = r["ours"], r["reference"]
        print(f"| {r['clip']} | {o['atlas_s']:.0f} + {o['sketch_s']:.0f} = {o['total_s']:.0f} | "
              f"{f['atlas_s']:.0f} + {f['sketch_s']:.0f} = {f['total_s']:.0f} | {r['ratio']:.3f} | "
              f"{o['peak_mb']:.0f} / {f['peak_mb']:.0f} | {'yes' if r['same_sketch'] else 'no'} |")  # fmt: skip
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(dict(
            time=time.strftime("%Y-%m-%d %H:%M:%S"), load=os.getloadavg(), threads=args.threads,
            paired=args.paired, reference=str(Path(args.reference).resolve()), rows=rows), indent=1))  # fmt: skip
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

"""A clip longer than one atlas holds: overlapping chunks, one sketch video with the same strokes.

    python examples/long_clip.py --out out/long_clip                  # ~1 min on 2 cores
    python examples/long_clip.py --frames 150 --chunk-frames 50       # the benchmark's shape

Writes the synthetic clip as an MP4 (``input.mp4``), reads it back with ``ClipReader`` (frames
are decoded as a chunk needs them, never all at once), and sketches it with
``sketch_long_clip``: chunk k+1 starts from chunk k's strokes in the frames they share and is
held there by ``AnchorLoss``, so stroke n is the same stroke from the first frame to the last.
Checkpoints are per chunk (``--resume`` after Ctrl-C continues from the first unfinished one).
Prints the chunk plan and the stroke jitter at each seam beside its mean inside the chunks, and
writes ``sketch.svg`` (animated).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from vecsketch import SketchConfig  # noqa: E402
from vecsketch.data import synthetic_clip  # noqa: E402
from vecsketch.export import animated_svg, write_mp4  # noqa: E402
from vecsketch.long_clip import plan_chunks, sketch_long_clip  # noqa: E402
from vecsketch.metrics import default_motion, stroke_jitter  # noqa: E402
from vecsketch.video import ClipReader  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", type=Path, default=Path("out/long_clip"))
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--chunk-frames", type=int, default=16)
    ap.add_argument("--overlap", type=int, default=4)
    ap.add_argument("--strokes", type=int, default=12)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--atlas-steps", type=int, default=150, help="per chunk")
    ap.add_argument("--resume", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)

    clip = synthetic_clip(frames=args.frames, size=args.size)
    movie = write_mp4(clip.frames, args.out / "input.mp4", fps=clip.fps)
    reader = ClipReader(movie)  # decodes on demand
    chunks = plan_chunks(reader.num_frames, args.chunk_frames, args.overlap)
    print(f"{reader.num_frames} frames in {len(chunks)} chunks (start, end): {chunks}")

    config = SketchConfig(num_strokes=args.strokes, steps=args.steps, atlas_steps=args.atlas_steps,
                          frames_per_step=4, progress=False)  # fmt: skip
    video = sketch_long_clip(reader, config, chunk_frames=args.chunk_frames, overlap=args.overlap,
                             checkpoint_dir=args.out / "checkpoints", resume=args.resume,
                             progress=True)  # fmt: skip
    assert video.points.shape[:2] == (reader.num_frames, args.strokes)  # one video, N strokes

    # Stroke jitter (control points against the object's motion, exact for the synthetic clip)
    # at each seam, where the later chunk takes over (it draws the shared frames), against the
    # pairs inside the chunks.
    per_pair = stroke_jitter(video.points, motion=default_motion(clip), masks=clip.masks).per_pair
    seams = [start - 1 for start, _ in chunks[1:]]  # pair (start - 1, start)
    inside = [t for t in range(len(per_pair)) if t not in seams]
    print("jitter at the seams (px):", [round(float(per_pair[t]), 2) for t in seams])
    print(f"jitter inside the chunks: {float(per_pair[inside].mean()):.2f} px (mean)")
    animated_svg(video, args.out / "sketch.svg")
    print(f"wrote {args.out / 'sketch.svg'}")


if __name__ == "__main__":
    main()

"""Small end-to-end runs whose results are pinned bit for bit (tests/test_golden_runs.py).

The composer may be refactored freely, but the same inputs and seeds must give the same strokes:
``python tests/golden_runs.py`` wrote ``tests/data/golden/*.npz`` from the main of 2026-12-24
(before the thin-composer refactor, issue 17); the test reruns every case and compares. Each run
goes through the real pieces: the atlas trains, the flow is computed, strokes are tracked,
re-anchored, optimised (main and refine phases) and faded by the visibility rule.

Regenerate only for a change that is meant to change results, and say so in the commit.
"""

from __future__ import annotations

import hashlib
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

GOLDEN = Path(__file__).parent / "data" / "golden"


def _config(**kw):
    from vecsketch import SketchConfig

    base = dict(num_strokes=6, steps=10, refine_steps=2, frames_per_step=3, atlas_steps=40,
                reanchor_every=3, checkpoint_every=4, progress=False, w_semantic=None)  # fmt: skip
    base.update(kw)
    return SketchConfig(**base)


def _clip(frames: int = 6, size: int = 40, dtype: str = "float32"):
    import torch

    from vecsketch.data import synthetic_clip

    return synthetic_clip(frames=frames, size=size, seed=1, dtype=getattr(torch, dtype))


def _fit(cfg, clip, checkpoint_dir=None):
    import warnings

    from vecsketch import VideoSketcher

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return VideoSketcher(cfg).fit(clip, checkpoint_dir=checkpoint_dir)


def coherent(dtype: str):
    return _fit(_config(dtype=dtype), _clip(dtype=dtype))


def coherent_checkpointed(dtype: str):
    with tempfile.TemporaryDirectory() as d:
        return _fit(_config(dtype=dtype), _clip(dtype=dtype), checkpoint_dir=d)


def frame_wise(dtype: str):
    return _fit(_config(dtype=dtype, frame_wise=True), _clip(dtype=dtype))


def paper(dtype: str):
    from vecsketch import SketchConfig

    cfg = SketchConfig.paper(num_strokes=6, steps=6, warmup_steps=4, frames_per_step=3,
                             atlas_steps=40, progress=False, dtype=dtype)  # fmt: skip
    return _fit(cfg, _clip(dtype=dtype))


def long_clip(dtype: str):
    import warnings

    from vecsketch.long_clip import sketch_long_clip

    clip = _clip(frames=20, size=32, dtype=dtype)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return sketch_long_clip(clip, _config(dtype=dtype, steps=6, atlas_steps=30),
                                chunk_frames=12, overlap=4, progress=False)  # fmt: skip


CASES = {
    "coherent": coherent,
    "coherent_checkpointed": coherent_checkpointed,
    "frame_wise": frame_wise,
    "paper": paper,
    "long_clip": long_clip,
}
DTYPES = ("float64", "float32")


def svg_sha256(video) -> str:
    from vecsketch.export import animated_svg_string

    return hashlib.sha256(animated_svg_string(video).encode()).hexdigest()


def summary(video) -> dict[str, np.ndarray]:
    return dict(
        points=video.points.numpy(),
        widths=video.widths.numpy(),
        colors=video.colors.numpy(),
        svg_sha256=np.array(svg_sha256(video)),
    )


def golden_path(case: str, dtype: str, backend: str) -> Path:
    return GOLDEN / f"{case}-{dtype}-{backend}.npz"


def main() -> None:
    import torch

    import vecsketch.raster as vr

    torch.set_num_threads(1)
    GOLDEN.mkdir(parents=True, exist_ok=True)
    for backend in ("numba", "torch"):
        vr.set_backend(backend)
        for case, run in CASES.items():
            for dtype in DTYPES:
                video = run(dtype)
                np.savez(golden_path(case, dtype, backend), **summary(video))
                print(backend, case, dtype, tuple(video.points.shape), flush=True)


if __name__ == "__main__":
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    main()

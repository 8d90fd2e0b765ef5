"""Results with 2 CPU threads: the same from run to run (issue 19: ``--threads 2`` was not).

The cause was the backward of advanced indexing (``affine[i]``, an ``index_put_`` with
accumulate), which CPU torch adds with atomics in parallel: with 2+ threads the order of the
additions, and so the rounding, changed from run to run once a step had more than ~5000 samples.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from vecsketch.atlas.coords import Normalizer
from vecsketch.atlas.mapping import AtlasMapping


def _affine_gradient(threads: int) -> torch.Tensor:
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        torch.manual_seed(0)
        m = AtlasMapping(Normalizer(24, 32, 6, 0.8), kind="grid")
        g = torch.Generator().manual_seed(1)
        n = 60_000  # above the size from which the indexing backward ran in parallel
        xyt = torch.rand(n, 3, generator=g) * 2 - 1
        out = m(xyt)
        weights = torch.randn(out.shape, generator=g)
        (grad,) = torch.autograd.grad((out * weights).sum(), m.affine)
        return grad
    finally:
        torch.set_num_threads(previous)


def test_mapping_gradient_is_the_same_with_2_threads_as_with_1():
    """The per-frame affine's gradient sums 60000 samples into 6 frames: the same bits in every
    2-thread run, and the same as with 1 thread (the sum runs in index order either way)."""
    one = _affine_gradient(1)
    for _ in range(3):
        torch.testing.assert_close(_affine_gradient(2), one, atol=0, rtol=0)


def _sketch(frames: Path, out: Path, threads: int) -> None:
    argv = [sys.executable, "-m", "vecsketch", "sketch", str(frames), "--out", str(out),
            "--threads", str(threads), "--size", "32", "--strokes", "4", "--steps", "4",
            "--warmup-steps", "2", "--atlas-steps", "6", "--frames-per-step", "2", "--quiet"]  # fmt: skip
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    r = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr


def _npz(path: Path) -> tuple[dict[str, bytes], dict]:
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k].tobytes() for k in z.files if k != "header"}
        header = json.loads(str(z["header"]))
    header["meta"].pop("timings")  # wall-clock seconds: the one thing a rerun changes
    return arrays, header


@pytest.mark.slow
def test_cli_sketch_with_2_threads_is_reproducible(tmp_path):
    """`vecsketch sketch --threads 2` twice on a tiny clip: sketch.svg byte for byte, and in
    sketch.npz the strokes' arrays byte for byte and the header but for its timings (what the
    --threads help promises). It differed before (the atlas' gradients, above)."""
    from vecsketch import export
    from vecsketch.data import synthetic_clip

    frames = tmp_path / "frames"
    export.write_png_frames(synthetic_clip(frames=4, size=32).frames, frames)
    runs = [tmp_path / "a", tmp_path / "b"]
    for out in runs:
        _sketch(frames, out, threads=2)
    assert (runs[0] / "sketch.svg").read_bytes() == (runs[1] / "sketch.svg").read_bytes()
    assert _npz(runs[0] / "sketch.npz") == _npz(runs[1] / "sketch.npz")

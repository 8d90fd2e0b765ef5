"""``torchrun --nproc_per_node=2 -m vecsketch sketch ...``: two CPU processes (gloo) sketch the
clip data-parallel over frames, rank 0 alone writes, and the result equals one process's."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from spawned import fresh_env
from vecsketch import SketchVideo, export
from vecsketch.data import synthetic_clip

pytestmark = pytest.mark.slow

ARGS = ["--strokes", "5", "--steps", "6", "--atlas-steps", "40", "--frames-per-step", "4",
        "--threads", "1", "--quiet"]  # fmt: skip


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_torchrun_two_processes_equal_one(tmp_path):
    frames = tmp_path / "frames"
    export.write_png_frames(synthetic_clip(frames=6, size=32).frames, frames)
    one = subprocess.run([sys.executable, "-m", "vecsketch", "sketch", str(frames), "--out",
                          str(tmp_path / "one"), *ARGS], env=fresh_env(tmp_path),
                         capture_output=True, text=True, timeout=600)  # fmt: skip
    assert one.returncode == 0, one.stderr
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2",
                          "--master_addr=127.0.0.1", f"--master_port={_free_port()}",
                          "-m", "vecsketch", "sketch", str(frames), "--out", str(tmp_path / "two"),
                          *ARGS], env=fresh_env(tmp_path), capture_output=True, text=True,
                         timeout=600)  # fmt: skip
    assert two.returncode == 0, two.stderr[-3000:]
    a = SketchVideo.load(tmp_path / "one" / "sketch.npz")
    b = SketchVideo.load(tmp_path / "two" / "sketch.npz")
    # float32: the 2-process sums round differently (atlas and sketch), a few 1e-4 px per step
    diff = (a.points - b.points).abs()
    assert float(diff.max()) < 0.05 and float(diff.mean()) < 1e-3, float(diff.max())
    assert two.stdout.count("done in") == 1  # rank 0 alone speaks (and writes)
    assert (tmp_path / "two" / "sketch.svg").is_file()


def _cli_worker(rank: int, port: int, frames: str, out: str, tmp: str) -> None:
    env = fresh_env(Path(tmp))
    env.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE="2", MASTER_ADDR="127.0.0.1",
               MASTER_PORT=str(port))  # fmt: skip
    os.environ.update(env)
    from spawned import gloo_threads
    from vecsketch.cli import main

    code = main(["sketch", frames, "--out", out, *ARGS])
    assert code == 0, f"rank {rank}: vecsketch sketch returned {code}"
    # main destroyed its group: nothing of it may be left to run into the interpreter's exit
    left = gloo_threads()
    assert not left, f"rank {rank}: gloo threads left after main returned: {left}"


def test_the_cli_frees_its_process_group(tmp_path):
    from spawned import run_spawned

    frames = tmp_path / "frames"
    export.write_png_frames(synthetic_clip(frames=6, size=32).frames, frames)
    args = (_free_port(), str(frames), str(tmp_path / "out"), str(tmp_path))
    run_spawned(_cli_worker, [(r, *args) for r in range(2)])
    assert (tmp_path / "out" / "sketch.svg").is_file()

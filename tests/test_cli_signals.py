"""``vecsketch sketch`` is reproducible, and SIGTERM stops it as Ctrl-C does: a real process is
killed mid-run, then ``--resume`` finishes with the result of a run that was never stopped."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from spawned import fresh_env, sigterm_when
from vecsketch import SketchVideo, export
from vecsketch.checkpoint import load_checkpoint
from vecsketch.cli import main
from vecsketch.data import synthetic_clip
from vecsketch.raster import set_backend

# Every process draws with the same rasterizer (the two backends agree to rounding, not bits);
# the tensor path needs no compiling in the fresh processes.
BACKEND = "torch"
STEPS = 60
# Long enough a main phase that a SIGTERM sent when it starts arrives before it ends; step
# budgets only (no --atlas-seconds), so every run does the same work.
ARGS = ["--size", "24", "--strokes", "3", "--steps", str(STEPS), "--warmup-steps", "2",
        "--atlas-steps", "5", "--frames-per-step", "2", "--checkpoint-every", "7",
        "--threads", "1", "--quiet"]  # fmt: skip


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("clip") / "frames"
    export.write_png_frames(synthetic_clip(frames=4, size=24).frames, folder)
    return folder


def _env(tmp: Path) -> dict[str, str]:
    """The environment of a fresh process, with the reference's rasterizer."""
    return fresh_env(tmp, backend=BACKEND)


def _command(frames: Path, out: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "vecsketch",
        "sketch",
        str(frames),
        "--out",
        str(out),
        *ARGS,
        *extra,
    ]


@pytest.fixture(scope="module")
def reference(frames, tmp_path_factory) -> torch.Tensor:
    """The points of an uninterrupted run (in this process, its own caches)."""
    tmp = tmp_path_factory.mktemp("reference")
    mp = pytest.MonkeyPatch()
    previous = set_backend(BACKEND)
    try:
        mp.setenv("HOME", str(tmp / "home"))
        mp.setenv("VECSKETCH_CACHE", str(tmp / "cache"))
        mp.delenv("VECSKETCH_CLIP_WEIGHTS", raising=False)
        argv = _command(frames, tmp / "out")[3:]
        assert main(argv) == 0
    finally:
        mp.undo()
        set_backend(previous)
    return SketchVideo.load(tmp / "out" / "sketch.npz").points


@pytest.mark.slow  # a third CLI run (the default suite stays under 15 minutes)
def test_two_runs_with_the_same_options_are_identical(reference, frames, tmp_path):
    r = subprocess.run(_command(frames, tmp_path / "out"), env=_env(tmp_path),
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    points = SketchVideo.load(tmp_path / "out" / "sketch.npz").points
    assert points.shape == reference.shape
    assert torch.equal(points, reference)


def test_sigterm_saves_and_resume_finishes_the_same_sketch(reference, frames, tmp_path):
    out = tmp_path / "out"
    ckpt = out / "checkpoints" / "sketch.pt"
    # the checkpoint is written when the main phase starts
    code, err = sigterm_when(_command(frames, out), _env(tmp_path), ckpt)
    assert code == 130, err
    assert "run the same command with --resume to continue" in err
    assert "Traceback" not in err
    state = load_checkpoint(ckpt)
    assert state["done"]["main"] < STEPS  # it really stopped early, and saved where it stopped
    assert state["config"]["checkpoint_every"] == 7
    assert not (out / "sketch.npz").exists()

    r = subprocess.run(_command(frames, out, "--resume"), env=_env(tmp_path),
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    resumed = SketchVideo.load(out / "sketch.npz")
    assert len(resumed.meta["history"]) == STEPS
    assert torch.equal(resumed.points, reference)


def test_sigterm_outside_training_ends_the_command_cleanly(frames, tmp_path):
    # SIGTERM while the clip loads (before any training): status 130 and a line, not a kill.
    code = (
        "import os, signal, sys, time\n"
        "import vecsketch.cli as cli\n"
        "def loading(args):\n"
        "    os.kill(os.getpid(), signal.SIGTERM)\n"
        "    time.sleep(30)\n"
        "cli._load_input_clip = loading\n"
        f"sys.exit(cli.main({['sketch', str(frames), '--out', str(tmp_path / 'out')]!r}))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], env=_env(tmp_path), capture_output=True,
                       text=True, timeout=120)  # fmt: skip
    assert r.returncode == 130, (r.returncode, r.stderr)
    assert r.stderr.strip().splitlines()[-1] == "interrupted"

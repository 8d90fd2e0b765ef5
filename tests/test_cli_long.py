"""``vecsketch sketch`` on a clip longer than --chunk-frames: chunks sketched one after another,
a line per chunk, checkpoints per chunk, --resume from the first unfinished chunk (also after a
real SIGTERM), outputs written a chunk at a time (no GIFs)."""

from __future__ import annotations

import contextlib
import io
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from spawned import fresh_env, sigterm_when
from vecsketch import SketchVideo, export
from vecsketch import cli as cli_module
from vecsketch.cli import main
from vecsketch.data import synthetic_clip
from vecsketch.video import read_image as load_image

pytestmark = pytest.mark.filterwarnings("ignore:no CLIP weights")

FRAMES = 20
# 2 chunks: frames 0-11 and 8-19; step budgets only, so every run does the same work.
ARGS = ["--size", "32", "--strokes", "4", "--steps", "12", "--warmup-steps", "2",
        "--atlas-steps", "5", "--frames-per-step", "2", "--checkpoint-every", "2",
        "--chunk-frames", "12", "--chunk-overlap", "4", "--threads", "1"]  # fmt: skip


ENV = dict(VECSKETCH_CLIP_WEIGHTS=None, VECSKETCH_DEBUG=None)


@pytest.fixture(scope="module")
def isolated(tmp_path_factory):
    """No CLIP weights from the environment or ~/.cache/clip; a private flow cache."""
    root = tmp_path_factory.mktemp("env")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HOME", str(root / "home"))
        mp.setenv("VECSKETCH_CACHE", str(root / "cache"))
        for name in ENV:
            mp.delenv(name, raising=False)
        yield root


@pytest.fixture(scope="module")
def clip_dirs(tmp_path_factory, isolated) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("long")
    clip = synthetic_clip(frames=FRAMES, size=40, seed=3)
    export.write_png_frames(clip.frames, root / "frames")
    export.write_png_frames(clip.masks.float().expand(-1, 3, -1, -1), root / "masks")
    return root / "frames", root / "masks"


@pytest.fixture(scope="module")
def whole(clip_dirs, tmp_path_factory) -> tuple[Path, str, str]:
    """A long-clip run never stopped: its folder, stdout and stderr."""
    from vecsketch.raster import set_backend

    out = tmp_path_factory.mktemp("whole") / "out"
    o, e = io.StringIO(), io.StringIO()
    # the subprocesses below draw with the tensor path (no numba compile): so does this run (the
    # two backends agree to rounding, not bits)
    previous = set_backend("torch")
    try:
        with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e):
            assert main(_sketch(clip_dirs, out)) == 0
    finally:
        set_backend(previous)
    return out, o.getvalue(), e.getvalue()


def _files(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}


def _sketch(clip_dirs, out: Path, *extra: str) -> list[str]:
    frames, masks = clip_dirs
    return ["sketch", str(frames), "--masks", str(masks), "--out", str(out), *ARGS, *extra]


def test_long_clip_in_chunks_writes_every_output_and_resumes(clip_dirs, whole, tmp_path, capsys):
    out = tmp_path / "out"
    shutil.copytree(whole[0], out)
    stdout, stderr = whole[1:]
    assert "long clip: 2 chunks of up to 12 frames, 4 shared by neighbours" in stdout
    for k, frames in enumerate(["0-11", "8-19"]):  # a line per chunk
        assert f"chunk {k + 1}/2: frames {frames} of {FRAMES}: done in" in stderr
    assert "no GIFs" in stdout
    video = SketchVideo.load(out / "sketch.npz")
    assert video.points.shape == (FRAMES, 4, 4, 2) and torch.isfinite(video.points).all()
    files = _files(out)
    assert sum(f.startswith("png/") for f in files) == FRAMES
    assert sum(f.startswith("svg/") for f in files) == FRAMES
    assert {"sketch.mp4", "input.webm", "overlay.mp4", "preview.png", "index.html"} <= files
    assert not any(f.endswith(".gif") for f in files) and "atlas.pt" not in files
    for k in range(2):
        assert f"checkpoints/chunk_{k:03d}/result.pt" in files
        assert f"checkpoints/chunk_{k:03d}/atlas.pt" in files
    # The CLI knows every file it wrote (else --force would leave some behind).
    assert {p.relative_to(out).as_posix() for p in cli_module._run_outputs(out)} == files

    # --resume of a finished run loads every chunk: nothing is sketched again
    assert main(_sketch(clip_dirs, out, "--resume")) == 0
    err = capsys.readouterr().err
    assert err.count("finished earlier, loaded from") == 2 and "done in" not in err
    assert torch.equal(SketchVideo.load(out / "sketch.npz").points, video.points)
    assert _files(out) == files

    # --force as one piece (a chunk as long as the clip): no file of the chunked run is left
    assert main(_sketch(clip_dirs, out, "--force", "--chunk-frames", str(FRAMES), "--quiet")) == 0
    assert "long clip" not in capsys.readouterr().out
    assert not (out / "checkpoints" / "chunk_000").exists() and (out / "atlas.pt").is_file()
    assert not (out / "checkpoints" / "chunks.json").exists()


@pytest.mark.parametrize("extra, message", [
    (["--chunk-overlap", "5"], "--chunk-frames must be at least 3 x --chunk-overlap"),
    (["--chunk-overlap", "12"], "--chunk-overlap must be smaller than --chunk-frames"),
    (["--frame-wise"], "--frame-wise is not sketched in chunks"),
    (["--atlas", "atlas.pt"], "--atlas is one atlas of the whole clip"),
])  # fmt: skip
def test_bad_long_clip_options_are_one_line(clip_dirs, tmp_path, capsys, extra, message):
    capsys.readouterr()
    (tmp_path / "atlas.pt").write_bytes(b"")
    extra = [str(tmp_path / e) if e == "atlas.pt" else e for e in extra]
    assert main(_sketch(clip_dirs, tmp_path / "out", *extra)) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if "warning" not in line]
    assert len(err) == 1 and err[0].startswith("vecsketch sketch: error: ") and message in err[0]
    assert not (tmp_path / "out" / "checkpoints").exists()  # refused before any training


@pytest.mark.slow  # two CLI runs of a chunked clip (the default suite stays under 15 minutes)
def test_sigterm_in_chunk_2_then_resume_gives_the_uninterrupted_result(clip_dirs, whole, tmp_path):
    out = tmp_path / "out"
    command = [sys.executable, "-m", "vecsketch", *_sketch(clip_dirs, out), "--quiet"]
    # chunk 2's main phase has started when its checkpoint appears
    code, err = sigterm_when(command, fresh_env(tmp_path),
                             out / "checkpoints" / "chunk_001" / "sketch.pt")  # fmt: skip
    assert code == 130, err
    assert "run the same command with --resume to continue" in err
    assert (out / "checkpoints" / "chunk_000" / "result.pt").is_file()
    assert not (out / "checkpoints" / "chunk_001" / "result.pt").exists()  # stopped inside it
    r = subprocess.run([*command, "--resume"], env=fresh_env(tmp_path), capture_output=True,
                       text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert torch.equal(SketchVideo.load(out / "sketch.npz").points,
                       SketchVideo.load(whole[0] / "sketch.npz").points)  # fmt: skip


def test_apply_exports_a_long_sketch_a_chunk_at_a_time(tmp_path, capsys, isolated):
    from vecsketch.export.demo import demo_sketch

    clip = synthetic_clip(frames=60, size=24, seed=1)  # longer than the default chunk of 50
    demo_sketch(clip).save(tmp_path / "in" / "sketch.npz")
    export.write_png_frames(clip.frames, tmp_path / "frames")
    export.write_png_frames(clip.frames.flip(-1), tmp_path / "plate")  # a background video
    out = tmp_path / "out"
    assert main(["apply", str(tmp_path / "in" / "sketch.npz"), "--out", str(out), "--input",
                 str(tmp_path / "frames"), "--background", str(tmp_path / "plate")]) == 0  # fmt: skip
    assert "long sketch (60 frames): no GIFs" in capsys.readouterr().out
    files = _files(out)
    assert not any(f.endswith(".gif") for f in files)
    assert {"overlay.mp4", "input.webm", "on_background.mp4", "index.html"} <= files
    assert sum(f.startswith("on_background/") for f in files) == 60
    # frame 55 over the background: the same as compositing it alone
    video = SketchVideo.load(out / "sketch.npz")
    want = export.on_background(video, clip.frames.flip(-1))[55]
    got = load_image(out / "on_background" / "frame_00055.png")
    assert (got - want).abs().max() <= 1.01 / 255

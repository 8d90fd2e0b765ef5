"""``vecsketch sketch``/``apply`` check every input before any training, refuse to mix a new run
with an earlier one in ``--out``, and tell user errors (one line, status 2) from bugs (traceback
and a request to report it, status 1)."""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from spawned import run_spawned
from vecsketch import SketchConfig, SketchVideo, export
from vecsketch import cli as cli_module
from vecsketch.atlas import AtlasConfig, LayeredAtlas
from vecsketch.cli import BUG_REPORT, build_parser, main
from vecsketch.clip import ModifiedResNet
from vecsketch.clip.resnet import RESNET_CONFIGS
from vecsketch.data import synthetic_clip
from vecsketch.export.demo import demo_sketch

# Small enough that a whole run takes seconds.
TINY = ["--size", "24", "--strokes", "3", "--steps", "4", "--warmup-steps", "2",
        "--atlas-steps", "5", "--frames-per-step", "2", "--quiet"]  # fmt: skip
# A CLIP-like ResNet small enough to run in a test (the layout of tests/test_clip.py's).
# (heads = width * 32 // 64: the loader infers it so, as CLIP's own does)
TINY_RESNET = dict(layers=(1, 1, 1, 1), output_dim=16, heads=4, input_resolution=32, width=8)


pytestmark = pytest.mark.usefixtures("isolated_user")  # tests/conftest.py


@pytest.fixture(scope="module")
def clip_dirs(tmp_path_factory) -> tuple[Path, Path]:
    """A folder of 4 frames (24 x 24) and a folder of their masks."""
    root = tmp_path_factory.mktemp("clip")
    clip = synthetic_clip(frames=4, size=24)
    export.write_png_frames(clip.frames, root / "frames")
    export.write_png_frames(clip.masks.float().expand(-1, 3, -1, -1), root / "masks")
    return root / "frames", root / "masks"


def _files(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}


def _one_error_line(capsys, command: str, *, after_warnings: bool = False) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    if after_warnings:  # library warnings (one line each) may come first
        err = [line for line in err if not line.startswith("vecsketch: warning: ")]
    assert len(err) == 1, err
    assert err[0].startswith(f"vecsketch {command}: error: "), err[0]
    return err[0]


def _nothing_trained(out: Path) -> bool:
    return not (out / "checkpoints").exists() or not any((out / "checkpoints").rglob("*"))


def _can_create_in(folder: Path) -> bool:
    try:
        (folder / "probe").write_bytes(b"")
    except OSError:
        return False
    (folder / "probe").unlink()
    return True


@pytest.fixture
def read_only_dir(tmp_path):
    """A folder in which creating a file really fails (chmod; for root also chattr +i)."""
    d = tmp_path / "read_only"
    d.mkdir()
    d.chmod(0o555)
    immutable = False
    if _can_create_in(d) and shutil.which("chattr"):  # root ignores the mode bits
        immutable = subprocess.run(["chattr", "+i", str(d)], capture_output=True).returncode == 0
    try:
        if _can_create_in(d):
            pytest.skip("cannot make a read-only folder here")
        yield d
    finally:
        if immutable:
            subprocess.run(["chattr", "-i", str(d)], check=True)
        d.chmod(0o755)


# -- every input is checked before training ----------------------------------------------------


def _bad_inputs(tmp: Path, frames: Path, masks: Path) -> dict[str, tuple[list[str], str]]:
    """name -> (extra argv, words the error must contain)."""
    broken = tmp / "broken_frames"
    shutil.copytree(frames, broken)
    (broken / "frame_00001.png").write_bytes(b"")
    few_masks = tmp / "few_masks"
    shutil.copytree(masks, few_masks)
    (few_masks / "frame_00003.png").unlink()
    garbage = tmp / "garbage.pt"
    garbage.write_bytes(os.urandom(2000))
    other_arch = tmp / "small_resnet.pt"
    torch.save(ModifiedResNet(**TINY_RESNET).state_dict(), other_arch)
    unsafe = tmp / "unsafe.pt"
    torch.save({"conv1.weight": torch.zeros(1), "extra": argparse.Namespace()}, unsafe)
    other_atlas = tmp / "atlas_other_clip.pt"
    LayeredAtlas(AtlasConfig.default(), 24, 24, 7).save(other_atlas)
    return {
        "no clip": (["--input", str(tmp / "nope")], "nope"),
        "unreadable frame": (["--input", str(broken)], "frame_00001.png"),
        "no masks": (["--masks", str(tmp / "no_masks")], "no_masks"),
        "mask count": (["--masks", str(few_masks)], "mask"),
        "no weights": (["--clip-weights", str(tmp / "RN101.pt")], "RN101.pt"),
        "garbage weights": (["--clip-weights", str(garbage)], "garbage.pt"),
        "other architecture": (["--clip-weights", str(other_arch)], "RN101"),
        "unsafe weights": (["--clip-weights", str(unsafe)], "refusing to load"),
        "no atlas": (["--atlas", str(tmp / "atlas.pt")], "atlas.pt"),
        "atlas of another clip": (["--atlas", str(other_atlas)], "7 frames"),
        "atlas with frame-wise": (["--atlas", str(other_atlas), "--frame-wise"], "--frame-wise"),
        "bad device": (["--device", "tpu"], "--device"),
        "out is a file": (["--out", str(garbage)], "is a file"),
    }


BAD = [
    "no clip", "unreadable frame", "no masks", "mask count", "no weights", "garbage weights",
    "other architecture", "unsafe weights", "no atlas", "atlas of another clip",
    "atlas with frame-wise", "bad device", "out is a file",
]  # fmt: skip


@pytest.mark.parametrize("case", BAD)
def test_a_bad_input_fails_in_one_line_before_training(case, clip_dirs, tmp_path, capsys):
    frames, masks = clip_dirs
    extra, words = _bad_inputs(tmp_path, frames, masks)[case]
    out = tmp_path / "out"
    argv = ["sketch", str(frames), "--out", str(out), *TINY]
    if extra[0] == "--input":  # replaces the clip
        argv[1] = extra[1]
        extra = []
    assert main(argv + extra) == 2
    line = _one_error_line(capsys, "sketch")
    assert words in line, line
    assert _nothing_trained(out)


def test_a_read_only_out_fails_at_once(read_only_dir, clip_dirs, capsys):
    frames, _ = clip_dirs
    for out in (read_only_dir, read_only_dir / "sub"):
        assert main(["sketch", str(frames), "--out", str(out), *TINY]) == 2
        line = _one_error_line(capsys, "sketch")
        assert "not writable" in line and str(out) in line
    assert list(read_only_dir.iterdir()) == []


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")
def test_cuda_without_cuda_is_one_line(clip_dirs, tmp_path, capsys):
    frames, _ = clip_dirs
    assert (
        main(["sketch", str(frames), "--out", str(tmp_path / "o"), "--device", "cuda", *TINY]) == 2
    )
    assert "CUDA is not available" in _one_error_line(capsys, "sketch")


@pytest.fixture
def tiny_rn50(monkeypatch, tmp_path) -> Path:
    """A weights file that loads as "RN50": the small ResNet is registered under that name, so
    the real loader, architecture check and semantic loss run at test cost."""
    monkeypatch.setitem(RESNET_CONFIGS, "RN50", TINY_RESNET)
    path = tmp_path / "weights" / "RN50.pt"
    path.parent.mkdir()
    tower = ModifiedResNet(**TINY_RESNET)
    with torch.no_grad():
        g = torch.Generator().manual_seed(3)
        for p in tower.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.1)
    torch.save(tower.state_dict(), path)
    return path


def test_resume_with_a_corrected_weights_path_continues(tiny_rn50, clip_dirs, tmp_path, capsys):
    frames, _ = clip_dirs
    out = tmp_path / "out"
    base = ["sketch", str(frames), "--out", str(out), *TINY, "--clip-model", "RN50"]
    assert main(base + ["--clip-weights", str(tiny_rn50)]) == 0
    first = SketchVideo.load(out / "sketch.npz")
    assert first.meta["semantic"] == "SemanticLoss"
    capsys.readouterr()
    moved = tiny_rn50.with_name("moved.pt")
    tiny_rn50.rename(moved)
    # The old path is gone: refused before any work, the checkpoint is untouched.
    ckpt = (out / "checkpoints" / "sketch.pt").read_bytes()
    assert main(base + ["--resume", "--steps", "7", "--clip-weights", str(tiny_rn50)]) == 2
    assert "RN50.pt" in _one_error_line(capsys, "sketch")
    assert (out / "checkpoints" / "sketch.pt").read_bytes() == ckpt
    # The corrected path continues the run: 3 more steps after the first 4, which are kept.
    assert main(base + ["--resume", "--steps", "7", "--clip-weights", str(moved)]) == 0
    assert "resuming with clip_weights" in capsys.readouterr().err
    second = SketchVideo.load(out / "sketch.npz")
    assert [h["step"] for h in second.meta["history"]] == list(range(7))
    assert second.meta["history"][:4] == first.meta["history"]
    assert not torch.equal(second.points, first.points)


def test_the_defaults_are_the_sketch_configs(monkeypatch, clip_dirs, tmp_path, capsys):
    frames, _ = clip_dirs
    seen = {}

    def fake_run(sketcher, clip, out, args, t0, atlas=None):
        seen["config"] = sketcher.config
        return 0

    monkeypatch.setattr(cli_module, "_run", fake_run)
    assert main(["sketch", str(frames), "--out", str(tmp_path / "o")]) == 0
    assert seen["config"] == SketchConfig()
    # Each --help line shows the config's default.
    d = SketchConfig.defaults()
    sketch = next(a for a in build_parser()._actions if a.dest == "command").choices["sketch"]
    options = {a.dest: a for a in sketch._actions}
    for dest, key in [("strokes", "num_strokes"), ("steps", "steps"), ("width", "width"),
                      ("warmup_steps", "warmup_steps"), ("refine_steps", "refine_steps"),
                      ("frames_per_step", "frames_per_step"), ("atlas_steps", "atlas_steps"),
                      ("checkpoint_every", "checkpoint_every"), ("seed", "seed"),
                      ("clip_model", "clip_model"), ("device", "device")]:  # fmt: skip
        assert options[dest].default == d[key], dest
        shown = f"{d[key]:g}" if isinstance(d[key], float) else str(d[key])
        assert f"(default {shown}" in options[dest].help, (dest, options[dest].help)
    assert options["atlas_seconds"].default is None is d["atlas_seconds"]
    args = build_parser().parse_args(["sketch", "x", "--out", "o", "--frames-per-step", "all"])
    assert args.frames_per_step is None  # SketchConfig's "every frame"


# -- an --out folder holds one run ---------------------------------------------------------------


def test_reusing_out_is_refused_without_resume_or_force(clip_dirs, tmp_path, capsys):
    frames, _ = clip_dirs
    out = tmp_path / "out"
    assert main(["sketch", str(frames), "--out", str(out), *TINY]) == 0
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*")}
    capsys.readouterr()
    assert main(["sketch", str(frames), "--out", str(out), *TINY, "--strokes", "2"]) == 2
    line = _one_error_line(capsys, "sketch")
    assert line.endswith(
        f"--out {out} holds an earlier run; use --resume to continue it or --force to replace it"
    )
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*")} == before


def test_force_replaces_only_vecsketchs_files(clip_dirs, tmp_path, capsys):
    frames, _ = clip_dirs
    out, fresh = tmp_path / "out", tmp_path / "fresh"
    assert main(["sketch", str(frames), "--out", str(out), *TINY]) == 0
    (out / "notes.txt").write_text("mine")
    (out / "svg" / "mine.svg").write_text("<svg/>")
    stale_tmp = out / f".sketch{'.vstmp'}999999999.svg"  # left by a killed writer
    stale_tmp.write_text("half")
    three = [*TINY, "--max-frames", "3"]
    assert main(["sketch", str(frames), "--out", str(out), *three, "--force"]) == 0
    assert main(["sketch", str(frames), "--out", str(fresh), *three]) == 0
    # Exactly what a run into an empty folder writes, plus the user's files.
    assert _files(out) == _files(fresh) | {"notes.txt", "svg/mine.svg"}
    assert len(list((out / "svg").glob("frame_*.svg"))) == 3
    assert SketchVideo.load(out / "sketch.npz").num_frames == 3


def test_resume_leaves_no_stale_exports(clip_dirs, tmp_path, capsys):
    frames, _ = clip_dirs
    out, fresh = tmp_path / "out", tmp_path / "fresh"
    bg = tmp_path / "bg.png"
    Image.fromarray(np.full((8, 8, 3), 120, np.uint8)).save(bg)
    assert main(["sketch", str(frames), "--out", str(out), *TINY, "--background", str(bg)]) == 0
    assert (out / "on_background").is_dir()
    # The CLI knows every file a run writes (else --force would leave some behind).
    assert {p.relative_to(out).as_posix() for p in cli_module._run_outputs(out)} == _files(out)
    assert main(["sketch", str(frames), "--out", str(out), *TINY, "--resume", "--steps", "6"]) == 0
    assert main(["sketch", str(frames), "--out", str(fresh), *TINY, "--steps", "6"]) == 0
    assert _files(out) == _files(fresh)
    # (the points differ: the learning rate's schedule follows the budget it was given)
    assert len(SketchVideo.load(out / "sketch.npz").meta["history"]) == 6


def test_apply_refuses_an_earlier_run_and_its_own_input(tmp_path, capsys):
    src = tmp_path / "src"
    demo_sketch(synthetic_clip(frames=2, size=32)).save(src / "sketch.npz")
    out = tmp_path / "out"
    assert main(["apply", str(src / "sketch.npz"), "--out", str(out)]) == 0
    (out / "notes.txt").write_text("mine")
    capsys.readouterr()
    assert main(["apply", str(src / "sketch.npz"), "--out", str(out), "--scale", "2"]) == 2
    assert "holds an earlier run; use --force to replace it" in _one_error_line(capsys, "apply")
    assert main(["apply", str(out / "sketch.npz"), "--out", str(out), "--force"]) == 2
    assert "choose another --out" in _one_error_line(capsys, "apply")
    assert (
        main(["apply", str(src / "sketch.npz"), "--out", str(out), "--scale", "2", "--force"]) == 0
    )
    assert SketchVideo.load(out / "sketch.npz").width == 64
    assert (out / "notes.txt").read_text() == "mine"


# -- user errors are one line, bugs keep their traceback -----------------------------------------


@pytest.fixture
def saved_sketch(tmp_path) -> Path:
    return demo_sketch(synthetic_clip(frames=2, size=32)).save(tmp_path / "in" / "sketch.npz")


@pytest.mark.parametrize("error", [TypeError, RuntimeError, KeyError])
def test_an_internal_error_keeps_its_traceback(error, saved_sketch, tmp_path, monkeypatch, capsys):
    def broken(*args, **kwargs):
        raise error("boom inside")

    monkeypatch.setattr(export, "export_all", broken)
    assert main(["apply", str(saved_sketch), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0] == "Traceback (most recent call last):"
    assert any("in broken" in line for line in err)
    assert err[-1].startswith(f"vecsketch apply: internal error: {error.__name__}: ")
    assert err[-1].endswith(BUG_REPORT)


def test_debug_reraises_everything(saved_sketch, tmp_path, monkeypatch):
    monkeypatch.setenv("VECSKETCH_DEBUG", "1")
    with pytest.raises(FileNotFoundError):
        main(["apply", str(tmp_path / "none.npz"), "--out", str(tmp_path / "o")])

    def broken(*args, **kwargs):
        raise TypeError("boom")

    monkeypatch.setattr(export, "export_all", broken)
    with pytest.raises(TypeError, match="boom"):
        main(["apply", str(saved_sketch), "--out", str(tmp_path / "o2")])


def _zero_bytes(path: Path) -> None:
    path.write_bytes(b"")


def _truncated(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:300])


@pytest.mark.parametrize("damage", [_zero_bytes, _truncated])
def test_apply_with_a_damaged_sketch_is_one_line(damage, saved_sketch, tmp_path, capsys):
    damage(saved_sketch)
    assert main(["apply", str(saved_sketch), "--out", str(tmp_path / "o")]) == 2
    assert "sketch.npz" in _one_error_line(capsys, "apply")


def test_resume_from_a_checkpoint_without_config_is_one_line(clip_dirs, tmp_path, capsys):
    frames, _ = clip_dirs
    out = tmp_path / "out"
    (out / "checkpoints").mkdir(parents=True)
    torch.save({"points": torch.zeros(3)}, out / "checkpoints" / "sketch.pt")
    assert main(["sketch", str(frames), "--out", str(out), *TINY, "--resume"]) == 2
    line = _one_error_line(capsys, "sketch", after_warnings=True)  # (no CLIP weights given)
    assert "not a sketch checkpoint" in line
    assert _files(out / "checkpoints") == {"sketch.pt"}


def test_an_atlas_file_holding_a_list_is_one_line(clip_dirs, tmp_path, capsys):
    frames, _ = clip_dirs
    bad = tmp_path / "list.pt"
    torch.save([1, 2, 3], bad)
    out = tmp_path / "out"
    assert main(["sketch", str(frames), "--out", str(out), *TINY, "--atlas", str(bad)]) == 2
    assert "list.pt" in _one_error_line(capsys, "sketch")
    assert _nothing_trained(out)


def test_stale_temporaries_are_cleaned_by_apply(saved_sketch, tmp_path):
    out = tmp_path / "o"
    (out / "svg").mkdir(parents=True)
    left = out / "svg" / f".frame_00000{'.vstmp'}999999999.svg"
    left.write_text("half written")
    assert main(["apply", str(saved_sketch), "--out", str(out)]) == 0
    assert not left.exists()
    assert np.isfinite(SketchVideo.load(out / "sketch.npz").points.numpy()).all()


def test_a_decompression_bomb_background_is_one_line(tmp_path, capsys):
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    bomb = tmp_path / "bomb.png"  # a header claiming 100000 x 100000 pixels, almost no data
    bomb.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 100_000, 100_000, 8, 2, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b""))  # fmt: skip
    src = tmp_path / "src"
    demo_sketch(synthetic_clip(frames=2, size=32)).save(src / "sketch.npz")
    assert main(["apply", str(src / "sketch.npz"), "--out", str(tmp_path / "o"),
                 "--background", str(bomb)]) == 2  # fmt: skip
    line = _one_error_line(capsys, "apply")
    assert "10,000,000,000 pixels" in line and "bomb.png" in line


def _probe_many(out: str, times: int, start, errors) -> None:
    start.wait()  # both processes probe in the same moment, as torchrun's ranks do
    try:
        for _ in range(times):
            cli_module._prepare_out(out, force=True)
    except cli_module.CliError as exc:
        errors.put(str(exc))


def test_processes_probing_one_out_at_once_do_not_collide(tmp_path):
    # torchrun starts every rank at once and each checks --out: one probe file name for all
    # made one rank's unlink fail ("not writable: No such file or directory").
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    out = tmp_path / "o"
    out.mkdir()
    start, errors = ctx.Barrier(2), ctx.Queue()
    run_spawned(_probe_many, [(str(out), 300, start, errors)] * 2, timeout=120, context=ctx)
    assert errors.empty(), errors.get()
    assert list(out.iterdir()) == []


def test_a_peer_process_stopping_is_one_line(monkeypatch, capsys):
    # Under torchrun, a rank whose collective fails because another rank stopped says so in one
    # line instead of a traceback and a bug report.
    monkeypatch.setattr(cli_module, "_start_distributed", lambda args: True)
    monkeypatch.setattr("torch.distributed.destroy_process_group", lambda: None)

    def dies(args):
        raise RuntimeError("[gloo/transport/tcp/pair.cc:553] Connection closed by peer [127.0.0.1]:1")

    monkeypatch.setattr(cli_module, "cmd_sketch", dies)
    assert main(["sketch", "x", "--out", "y"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["vecsketch sketch: error: another process of this run stopped (its message "
                   "is above); this one stops too"]  # fmt: skip

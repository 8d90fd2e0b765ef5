"""Ordinary faults are one line, and where they can be known, before training (issue 19, 4):
a full disk at any write, a clip too large for memory, frame rates players do not take, file
names that are not UTF-8, truncated videos and the decoder's own log lines, and the small ones."""

from __future__ import annotations

import errno
import json
import os
import shutil
import xml.etree.ElementTree as ET
from collections import namedtuple
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

from vecsketch import SketchVideo, atomic, export
from vecsketch.atomic import TEMP_MARKER
from vecsketch.cli import BUG_REPORT, main
from vecsketch.data import synthetic_clip
from vecsketch.export.demo import demo_sketch
from vecsketch.video import ClipReader, load_clip

TINY = ["--size", "24", "--strokes", "3", "--steps", "4", "--warmup-steps", "2",
        "--atlas-steps", "5", "--frames-per-step", "2", "--quiet"]  # fmt: skip
T = 4


pytestmark = pytest.mark.usefixtures("isolated_user")  # tests/conftest.py


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("clip")
    export.write_png_frames(synthetic_clip(frames=T, size=24).frames, root / "frames")
    return root / "frames"


def _errors(text: str) -> list[str]:
    return [line for line in text.strip().splitlines()
            if line.strip() and not line.startswith("vecsketch: warning: ")]  # fmt: skip


def _warnings(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("vecsketch: warning: ")]


def _nothing_trained(out: Path) -> bool:
    return not (out / "checkpoints").exists() or not any((out / "checkpoints").rglob("*"))


# -- a full disk ---------------------------------------------------------------------------------


def _video_frames(path: Path) -> int:
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.grab():
        n += 1
    cap.release()
    return n


def _assert_complete_or_absent(folder: Path) -> None:
    """No temporary is left, and every file there reads whole (parsed by its own reader)."""
    for p in folder.rglob("*"):
        if not p.is_file():
            continue
        assert TEMP_MARKER not in p.name, p
        suffix = p.suffix.lower()
        if suffix == ".png":
            with Image.open(p) as im:
                im.load()
        elif suffix == ".gif":
            with Image.open(p) as im:
                for i in range(im.n_frames):
                    im.seek(i)
                    im.load()
        elif suffix in (".mp4", ".webm"):
            assert _video_frames(p) == T, p
        elif suffix == ".svg":
            ET.parse(p)
        elif suffix == ".npz":
            assert SketchVideo.load(p).num_frames == T
        elif suffix == ".pt":
            torch.load(p, weights_only=True)
        elif suffix == ".json":
            json.loads(p.read_text())
        elif suffix == ".html":
            assert p.read_text().rstrip().endswith("</html>"), p


class _Writes:
    """The atomic writer's fsync, the last step every file of every writer passes through
    before it is put in place: records the files, and fails the k-th with ENOSPC, as a disk
    that fills up while that file is written."""

    def __init__(self, monkeypatch, fail_at: int | None = None):
        self.names: list[str] = []
        self.fail_at = fail_at
        real = atomic._fsync_file

        def fsync(path):
            self.names.append(Path(path).name)
            if len(self.names) == self.fail_at:
                raise OSError(errno.ENOSPC, "No space left on device")
            real(path)

        monkeypatch.setattr(atomic, "_fsync_file", fsync)


def _full_disk_run(argv, out: Path, capsys) -> None:
    capsys.readouterr()
    code = main(argv)
    err = _errors(capsys.readouterr().err)
    assert code == 2, (code, err)  # a user's condition: neither success nor a bug (1)
    assert len(err) == 1, err
    line = err[0]
    assert line.startswith("vecsketch sketch: error: ") and BUG_REPORT not in line
    assert "no space left on device" in line.lower(), line
    _assert_complete_or_absent(out)


@pytest.mark.slow  # every write of a run made to fail in turn: about a minute (the default suite stays under 15 minutes)
def test_a_full_disk_at_any_write_is_one_line_and_leaves_whole_files(frames_dir, tmp_path,
                                                                        monkeypatch, capsys):  # fmt: skip
    ref = tmp_path / "ref"
    with monkeypatch.context() as m:
        fresh = _Writes(m)
        assert main(["sketch", str(frames_dir), "--out", str(ref), *TINY]) == 0
    files = {p.relative_to(ref).as_posix() for p in ref.rglob("*") if p.is_file()}
    # Training's writes (the probe, the flow cache, the checkpoints), each in a fresh run.
    training = fresh.names.index(next(n for n in fresh.names if n.startswith(".sketch.") and n.endswith(".npz")))
    assert training >= 4, fresh.names
    for k in range(1, training + 1):
        out = tmp_path / f"fresh_{k}"
        with monkeypatch.context() as m:
            _Writes(m, fail_at=k)
            _full_disk_run(["sketch", str(frames_dir), "--out", str(out), *TINY], out, capsys)
    # The exports' writes: a finished run resumed (as the message advises), failing at each.
    out = tmp_path / "resumed"
    shutil.copytree(ref, out)
    with monkeypatch.context() as m:
        resumed = _Writes(m)
        assert main(["sketch", str(frames_dir), "--out", str(out), *TINY, "--resume"]) == 0
    assert len(resumed.names) > 30, resumed.names  # every output file is written again
    for k in range(1, len(resumed.names) + 1):
        with monkeypatch.context() as m:
            _Writes(m, fail_at=k)
            _full_disk_run(["sketch", str(frames_dir), "--out", str(out), *TINY, "--resume"],
                           out, capsys)  # fmt: skip
    capsys.readouterr()
    assert main(["sketch", str(frames_dir), "--out", str(out), *TINY, "--resume"]) == 0
    assert {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()} == files


def test_the_line_names_the_folder_and_the_way_on(frames_dir, tmp_path, monkeypatch, capsys):
    out = tmp_path / "o"
    real = atomic._fsync_file

    def fsync(path):  # the disk fills up at the page, the last export
        if Path(path).name.startswith(".index."):
            raise OSError(errno.ENOSPC, "No space left on device")
        real(path)

    monkeypatch.setattr(atomic, "_fsync_file", fsync)
    assert main(["sketch", str(frames_dir), "--out", str(out), *TINY]) == 2
    (line,) = _errors(capsys.readouterr().err)
    assert f"No space left on device writing into {out}: free " in line
    assert line.endswith(" MB and run again with --resume"), line
    assert not (out / "index.html").exists() and (out / "sketch.svg").is_file()
    monkeypatch.undo()
    assert main(["sketch", str(frames_dir), "--out", str(out), *TINY, "--resume"]) == 0
    assert (out / "index.html").is_file()


def test_a_run_that_cannot_fit_the_free_space_is_refused_before_training(frames_dir, tmp_path,
                                                                           monkeypatch, capsys):  # fmt: skip
    Usage = namedtuple("Usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: Usage(10**9, 10**9 - 50_000, 50_000))
    out = tmp_path / "o"
    assert main(["sketch", str(frames_dir), "--out", str(out), *TINY]) == 2
    (line,) = _errors(capsys.readouterr().err)
    assert f"not enough space in {out}: this run writes about " in line and "0 MB are free" in line
    assert _nothing_trained(out) and list(out.iterdir()) == []


def test_the_estimate_bounds_what_a_run_writes(frames_dir, tmp_path):
    from vecsketch.atlas import AtlasConfig, LayeredAtlas

    out = tmp_path / "o"
    assert main(["sketch", str(frames_dir), "--out", str(out), *TINY]) == 0
    written = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    params = sum(p.numel() for p in LayeredAtlas(AtlasConfig.default(), 24, 24, T).parameters())
    need = export.estimate_run_bytes(T, 24, 24, num_strokes=3, atlas_parameters=params)
    # generous (an upper bound) but honest (not wildly above: within 30 x for a tiny run,
    # whose files are mostly whole 4 kB blocks and fixed headers)
    assert written < need < 30 * written, (written, need)


# -- memory, before decoding ---------------------------------------------------------------------


def test_frames_that_cannot_fit_in_memory_are_refused_before_decoding(frames_dir, tmp_path,
                                                                        monkeypatch, capsys):  # fmt: skip
    decoded = []
    monkeypatch.setattr("vecsketch.video._read_rgb", lambda p: decoded.append(p))
    out = tmp_path / "o"
    assert main(["sketch", str(frames_dir), "--out", str(out), *TINY, "--size", "99999999"]) == 2
    (line,) = _errors(capsys.readouterr().err)
    assert "--size" in line and "--max-frames" in line and "of memory" in line, line
    assert decoded == [] and _nothing_trained(out)
    with pytest.raises(ValueError, match="size or max_frames"):
        load_clip(frames_dir, size=99999999)
    assert decoded == []


# -- frame rates ---------------------------------------------------------------------------------


def _mp4(path: Path, fps: float, frames: int = T) -> Path:
    clip = synthetic_clip(frames=frames, size=24)
    return export.write_mp4(clip.frames, path, fps=24.0, codec="h264") if fps == 24.0 else \
        _cv2_mp4(path, clip.frames, fps)


def _cv2_mp4(path: Path, frames: torch.Tensor, fps: float) -> Path:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (24, 24))
    assert w.isOpened()
    for im in (frames.permute(0, 2, 3, 1).numpy() * 255).astype(np.uint8):
        w.write(im[..., ::-1].copy())
    w.release()
    return path


def test_a_1000_fps_video_is_sketched_with_previews_players_take(tmp_path, capsys):
    src = _cv2_mp4(tmp_path / "fast.mp4", synthetic_clip(frames=T, size=24).frames, 1000.0)
    out = tmp_path / "o"
    assert main(["sketch", str(src), "--out", str(out), *TINY]) == 0
    out_text = capsys.readouterr()
    rate = [w for w in _warnings(out_text.err) if "fps" in w]
    assert len(rate) == 1, out_text.err  # said once, though many previews are written
    assert "1000 fps is outside what players take" in rate[0]
    assert "written at 240 fps (MP4, WebM) and 50 fps (GIF)" in rate[0]
    with Image.open(out / "sketch.gif") as im:
        durations = [im.seek(i) or im.info["duration"] for i in range(im.n_frames)]
    assert set(durations) == {20}  # 2 cs a frame: the fastest browsers play as written
    cap = cv2.VideoCapture(str(out / "sketch.webm"))
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(240, rel=1e-3)
    cap.release()


def test_previews_of_a_rate_players_do_not_take_are_written_at_one_they_do(tmp_path):
    frames = torch.rand(3, 3, 8, 8, generator=torch.Generator().manual_seed(0))
    with pytest.warns(UserWarning, match="0.001 fps is outside"):
        export.write_gif(frames, tmp_path / "a.gif", fps=0.001)
    with Image.open(tmp_path / "a.gif") as im:
        assert im.info["duration"] == 655350  # the longest GIF delay, 65535 cs
    with pytest.warns(UserWarning, match="1e\\+308 fps is outside"):
        export.write_webm(frames, tmp_path / "a.webm", fps=1e308)
    assert _video_frames(tmp_path / "a.webm") == 3
    assert export.playable_fps(30.0) == 30.0 and export.playable_fps(float("inf")) == 240.0
    assert export.preview_rates(12.5) == (12.5, 12.5)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="fps"):
            export.playable_fps(bad)


def test_an_absurd_fps_is_refused_at_load(frames_dir):
    for bad in (float("inf"), float("nan"), 0.0, -24.0):
        with pytest.raises(ValueError, match="fps must be a finite number > 0"):
            load_clip(frames_dir, fps=bad)
        with pytest.raises(ValueError, match="fps must be a finite number > 0"):
            ClipReader(frames_dir, fps=bad)


def test_apply_of_a_sketch_at_1e308_fps_writes_playable_previews(tmp_path, capsys):
    import dataclasses

    src = tmp_path / "in" / "sketch.npz"
    dataclasses.replace(demo_sketch(synthetic_clip(frames=2, size=32)), fps=1e308).save(src)
    out = tmp_path / "o"
    assert main(["apply", str(src), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert err.count("vecsketch: warning: 1e+308 fps is outside what players take") == 1, err
    assert _video_frames(out / "sketch.mp4") == 2


# -- file names that are not UTF-8 ---------------------------------------------------------------


def test_names_that_are_not_utf8_are_listed_escaped(frames_dir, tmp_path, capsys):
    odd = os.fsdecode(b"caf\xe9")  # Latin-1 bytes, not UTF-8 (Python keeps them as escapes)
    frames = tmp_path / "frames"
    frames.mkdir()
    for i, p in enumerate(sorted(frames_dir.iterdir())):  # a frame folder of such names
        shutil.copy(p, frames / f"{odd}_{i}.png")
    out = tmp_path / "o"
    out.mkdir()
    (out / f"{odd}.txt").write_text("mine")  # already in --out
    assert main(["sketch", str(frames), "--out", str(out), *TINY]) == 0
    page = (out / "index.html").read_text(encoding="utf-8")
    assert "caf\\xe9.txt</a>" in page and 'href="caf%E9.txt"' in page


# -- truncated videos, the decoder's log ---------------------------------------------------------


def test_a_truncated_video_says_how_many_frames_it_decoded(tmp_path, capfd):
    pytest.importorskip("imageio_ffmpeg")
    clip = synthetic_clip(frames=24, size=24)
    whole = export.write_mp4(clip.frames, tmp_path / "whole.mp4", fps=24.0, codec="h264")
    data = whole.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) * 85 // 100])  # the index (moov) first: frames are cut
    capfd.readouterr()
    out = tmp_path / "o"
    assert main(["sketch", str(cut), "--out", str(out), *TINY]) == 0
    err = capfd.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    trunc = [line for line in lines if "frames its header promises" in line]
    assert len(trunc) == 1, err
    n = SketchVideo.load(out / "sketch.npz").num_frames
    assert 0 < n < 24 and f"decoded {n} of the 24 frames its header promises" in trunc[0]
    # Nothing else on stderr but our one-line warnings: the decoder's own lines were captured.
    assert all(line.startswith("vecsketch: warning: ") for line in lines), err


# -- the small ones ------------------------------------------------------------------------------


def test_load_clip_of_none_names_source():
    for bad in (None, 3, ["a"]):
        with pytest.raises(TypeError, match="source must be a folder of frames or a video file"):
            load_clip(bad)
        with pytest.raises(TypeError, match="source must be"):
            ClipReader(bad)


def test_all_black_masks_are_named_at_load(frames_dir, tmp_path, capsys):
    masks = tmp_path / "masks"
    export.write_png_frames(torch.zeros(T, 3, 24, 24), masks)
    sane = synthetic_clip(frames=T, size=24).masks.float().expand(-1, 3, -1, -1).clone()
    sane[2] = 0
    some = tmp_path / "some"
    export.write_png_frames(sane, some)
    for folder, shown in ((masks, "4 of the 4 masks are empty (no pixel > 127: frames 0, 1, 2, 3)"),
                          (some, "1 of the 4 masks are empty (no pixel > 127: frames 2)")):  # fmt: skip
        out = tmp_path / f"o_{folder.name}"
        assert main(["sketch", str(frames_dir), "--out", str(out), *TINY, "--masks", str(folder),
                     "--crop", "none"]) == 2  # fmt: skip
        (line,) = _errors(capsys.readouterr().err)
        assert f"--masks {folder}: {shown}" in line, line
        assert _nothing_trained(out)


def test_render_into_a_folder_writes_a_png_named_after_the_svg(tmp_path, capsys):
    video = demo_sketch(synthetic_clip(frames=1, size=32))
    export.frame_svgs(video, tmp_path / "svg")
    folder = tmp_path / "pngs"
    folder.mkdir()
    assert main(["render", str(tmp_path / "svg" / "frame_00000.svg"), "--png", str(folder)]) == 0
    assert f"wrote {folder / 'frame_00000.png'} (32x32" in capsys.readouterr().out
    with Image.open(folder / "frame_00000.png") as im:
        got = np.asarray(im.convert("RGB"))
    want = export.render(video)[0]
    from vecsketch.video import to_uint8

    assert np.abs(got.astype(int) - to_uint8(want).astype(int)).max() <= 1
    assert sorted(p.name for p in folder.iterdir()) == ["frame_00000.png"]


@pytest.mark.parametrize("value", ["inf", "-inf", "nan", "0"])
def test_scale_inf_is_refused_at_parsing_with_its_dashes(value, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["apply", str(tmp_path / "none.npz"), "--out", str(tmp_path / "o"), f"--scale={value}"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "argument --scale: expected a finite number > 0" in err and "none.npz" not in err


# -- the background, a library function ----------------------------------------------------------


def test_export_on_background_is_alpha_over_by_hand(tmp_path):
    video = demo_sketch(synthetic_clip(frames=3, size=16))
    g = torch.Generator().manual_seed(1)
    bg = torch.rand(3, 3, 16, 16, generator=g)
    # "over": out = a c + (1 - a) bg; on black it is a c, on white a c + 1 - a.
    on_black = export.render(video, background=torch.zeros(3, 16, 16))
    on_white = export.render(video, background=torch.ones(3, 16, 16))
    want = on_black + (on_white - on_black) * bg
    paths = export.export_on_background(video, bg.double(), tmp_path / "a")
    assert set(paths) == {"background_png", "background_mp4", "background_gif"}
    from vecsketch.video import to_uint8

    for t in range(3):
        with Image.open(tmp_path / "a" / "on_background" / f"frame_{t:05d}.png") as im:
            got = np.asarray(im.convert("RGB")).astype(int)
        assert np.abs(got - to_uint8(want[t]).astype(int)).max() <= 1
    assert _video_frames(paths["background_mp4"]) == 3
    # a video background read a chunk at a time gives the same PNGs
    export.write_png_frames(bg, tmp_path / "bg")
    reader = export.load_background(tmp_path / "bg", 16, 16, 3, stream=True)
    with reader:
        streamed = export.export_on_background(video, reader, tmp_path / "b", chunk=2)
    assert "background_gif" not in streamed
    for t in range(3):
        name = f"on_background/frame_{t:05d}.png"
        a, b = (np.asarray(Image.open(tmp_path / d / name)).astype(int) for d in ("a", "b"))
        assert np.abs(a - b).max() <= 1  # the PNG round trip of the background: 1/255


def test_load_background_fits_the_canvas(tmp_path):
    Image.fromarray(np.full((10, 20, 3), 200, np.uint8)).save(tmp_path / "still.png")
    still = export.load_background(tmp_path / "still.png", 6, 8, 5)
    assert still.shape == (3, 6, 8) and torch.allclose(still, torch.full_like(still, 200 / 255),
                                                       atol=1e-3)  # fmt: skip
    export.write_png_frames(torch.rand(2, 3, 12, 12), tmp_path / "short")
    with pytest.raises(ValueError, match="has 2 frames, the sketch has 5"):
        export.load_background(tmp_path / "short", 6, 8, 5)
    with pytest.raises(FileNotFoundError, match="background not found"):
        export.load_background(tmp_path / "nope.png", 6, 8, 5)

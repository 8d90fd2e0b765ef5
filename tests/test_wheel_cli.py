"""The first minute with the installed command: ``--version``, the line that says where to look,
``--quiet``, and an MP4 that plays everywhere (H.264, yuv420p, even sizes, the index first),
checked with the bundled ffmpeg as an independent reader.

The wheel itself (built, installed outside the checkout, the demo run there) is checked by
``.ci/run``: building and installing takes minutes and needs the package index."""

from __future__ import annotations

import os
import re
import struct
import subprocess
import sys
from pathlib import Path

import pytest

import vecsketch
from vecsketch.cli import main

ROOT = Path(__file__).resolve().parents[1]
# tqdm draws a bar as "label:  40%|####      | 4/10 [00:01<00:02, ...]", redrawn after "\r".
BAR = re.compile(r"\d+%\|.*\| *\d+/\d+ \[\d")


def _cli(*argv: str, timeout: float = 900) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    return subprocess.run([sys.executable, "-m", "vecsketch", *argv], capture_output=True,
                          text=True, timeout=timeout, env=env)  # fmt: skip


def test_version_is_the_projects(capsys, monkeypatch):
    # The truth is pyproject.toml's version: what the installed metadata was made from.
    want = re.search(r'^version = "([^"]+)"', (ROOT / "pyproject.toml").read_text(), re.M)[1]
    run = _cli("--version", timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout == f"vecsketch {want}\n"
    # Not installed (a checkout on PYTHONPATH): the package's own __version__.
    import importlib.metadata as md

    def missing(name):
        raise md.PackageNotFoundError(name)

    monkeypatch.setattr(md, "version", missing)
    monkeypatch.setattr(vecsketch, "__version__", "9.9.9-test")
    assert main(["--version"]) == 0
    assert capsys.readouterr().out == "vecsketch 9.9.9-test\n"


@pytest.fixture(scope="module")
def quiet_demo(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    out = tmp_path_factory.mktemp("first_minute") / "demo out"  # a space: printed as given
    run = _cli("demo", "--quick", "--out", str(out), "--quiet")
    assert run.returncode == 0, run.stderr[-3000:]
    return out, run


@pytest.mark.slow  # the demo runs once for these (about a minute); .ci/run's wheel step checks its H.264 too
def test_demo_ends_with_the_one_file_to_open(quiet_demo):
    out, run = quiet_demo
    lines = run.stdout.strip().splitlines()
    assert lines[-1] == f"open {out / 'index.html'} in a browser", lines[-3:]
    assert (out / "index.html").is_file()
    assert lines[-2].startswith("done in ") and lines[-2].endswith(f"the results are in {out}")


@pytest.mark.slow  # the demo runs once for these (about a minute); .ci/run's wheel step checks its H.264 too
def test_quiet_prints_no_progress_bar(quiet_demo, tmp_path):
    out, run = quiet_demo
    assert "\r" not in run.stderr and not BAR.search(run.stderr), run.stderr[-2000:]
    # The same detector finds the bars of a command that shows them (apply without --quiet):
    # without that, the check above could never fail; with --quiet apply shows none either.
    shown = _cli("apply", str(out / "sketch.npz"), "--out", str(tmp_path / "a"))
    assert shown.returncode == 0, shown.stderr[-2000:]
    assert BAR.search(shown.stderr), shown.stderr[-2000:]
    quiet = _cli("apply", str(out / "sketch.npz"), "--out", str(tmp_path / "b"), "--quiet")
    assert quiet.returncode == 0, quiet.stderr[-2000:]
    assert "\r" not in quiet.stderr and not BAR.search(quiet.stderr), quiet.stderr[-2000:]


# ------------------------------------------------------------------------------ the MP4


def _top_level_boxes(path: Path) -> list[bytes]:
    """The types of an ISO-BMFF file's top-level boxes, in file order."""
    kinds, data, pos = [], path.read_bytes(), 0
    while pos + 8 <= len(data):
        size, kind = struct.unpack(">I4s", data[pos : pos + 8])
        if size == 1:
            size = struct.unpack(">Q", data[pos + 8 : pos + 16])[0]
        elif size == 0:
            size = len(data) - pos
        assert size >= 8, f"bad box at {pos} in {path}"
        kinds.append(kind)
        pos += size
    return kinds


def _probe(path: Path) -> tuple[str, int]:
    """(the video stream line of ``ffmpeg -i``, the number of frames ffmpeg decodes)."""
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    exe = imageio_ffmpeg.get_ffmpeg_exe()
    info = subprocess.run([exe, "-hide_banner", "-i", str(path)], capture_output=True, text=True,
                          timeout=60)  # fmt: skip
    streams = [ln for ln in info.stderr.splitlines() if "Video:" in ln]
    assert len(streams) == 1, info.stderr
    decoded = subprocess.run([exe, "-hide_banner", "-nostdin", "-i", str(path), "-map", "0:v:0",
                              "-f", "null", "-"], capture_output=True, text=True, timeout=60)  # fmt: skip
    assert decoded.returncode == 0, decoded.stderr
    counts = re.findall(r"frame=\s*(\d+)", decoded.stderr)
    assert counts, decoded.stderr
    return streams[0], int(counts[-1])


def _assert_plays_everywhere(path: Path, frames: int, width: int, height: int, fps: float):
    line, decoded = _probe(path)
    assert "Video: h264" in line and "yuv420p" in line, line
    assert f" {width}x{height}" in line, line
    assert f"{fps:g} fps" in line, line
    assert decoded == frames, (decoded, frames)
    boxes = _top_level_boxes(path)
    assert b"moov" in boxes and b"mdat" in boxes, boxes
    assert boxes.index(b"moov") < boxes.index(b"mdat"), boxes  # +faststart


@pytest.mark.slow  # the demo runs once for these (about a minute); .ci/run's wheel step checks its H.264 too
def test_demo_mp4_is_h264_that_plays_everywhere(quiet_demo):
    from vecsketch import SketchVideo

    out, _ = quiet_demo
    video = SketchVideo.load(out / "sketch.npz")
    assert video.height % 2 == 0 and video.width % 2 == 0
    for name in ("sketch.mp4", "input.mp4", "overlay.mp4"):
        _assert_plays_everywhere(out / name, video.num_frames, video.width, video.height,
                                 video.fps)  # fmt: skip


@pytest.mark.slow  # the demo runs once for these (about a minute); .ci/run's wheel step checks its H.264 too
def test_odd_sized_sketch_mp4_is_padded_to_even(quiet_demo, tmp_path):
    from vecsketch import SketchVideo

    out, _ = quiet_demo
    run = _cli("apply", str(out / "sketch.npz"), "--out", str(tmp_path / "odd"), "--scale", "0.7")
    assert run.returncode == 0, run.stderr[-2000:]
    video = SketchVideo.load(tmp_path / "odd" / "sketch.npz")
    assert video.height % 2 == 1 and video.width % 2 == 1  # 64 x 0.7 = 44.8 -> 45
    _assert_plays_everywhere(tmp_path / "odd" / "sketch.mp4", video.num_frames,
                             video.width + 1, video.height + 1, video.fps)  # fmt: skip


def test_missing_encoder_warns_once_with_the_install_command(tmp_path, monkeypatch, caplog):
    import logging

    import torch

    from vecsketch.export import previews

    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import fails: not installed
    monkeypatch.setitem(previews._state, "told_mp4v", False)
    frames = torch.rand(2, 3, 8, 8)
    with caplog.at_level(logging.WARNING, logger="vecsketch"):
        for k in range(3):
            previews.write_mp4(frames, tmp_path / f"{k}.mp4", fps=4)
    told = [r.getMessage() for r in caplog.records if "MPEG-4 Part 2" in r.getMessage()]
    assert len(told) == 1, told
    assert "pip install imageio-ffmpeg" in told[0] and "not installed" in told[0], told
    assert previews.mp4_codec(tmp_path / "0.mp4") == "mp4v"

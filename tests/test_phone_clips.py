"""A phone clip, as ``vecsketch sketch phone.mp4 --out out/`` meets it (issue 18, item 2).

Every clip here is made by the test with the encoder that ships with imageio-ffmpeg (nothing is
downloaded): portrait with the display matrix phones write and without, 30 and 60 fps and a
variable frame rate, with and without an audio track. The truth each test checks against comes
from outside the reader: ffmpeg's own upright decoding and its own time stamps (``showinfo``),
or the frame index each test frame carries as a row of coloured blocks.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

import vecsketch.video as video_mod
from vecsketch import cli
from vecsketch.video import ClipReader, load_clip, probe_clip

imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
FFMPEG = imageio_ffmpeg.get_ffmpeg_exe()

pytestmark = pytest.mark.filterwarnings("ignore:no CLIP weights")

# Stored frames are landscape, as a phone's sensor writes them: 64 wide, 36 high.
W, H = 64, 36
BITS = 8  # frame index in 8 green blocks of 8 x 12 pixels along the bottom (robust to H.264)


def _frame(i: int, w: int = W, h: int = H) -> np.ndarray:
    """A stored frame: a red square in its top-left corner (where a turned frame's corner
    lands shows the rotation) and frame index ``i`` as bright/dark green blocks at the bottom."""
    im = np.zeros((h, w, 3), np.uint8)
    im[:12, :16, 0] = 255  # red: the corner
    bw = w // BITS
    for b in range(BITS):
        if (i >> b) & 1:
            im[h - 12:, b * bw:(b + 1) * bw, 1] = 255
    return im


def _index(frame: np.ndarray) -> int:
    """The index :func:`_frame` drew, read back from an (H, W, 3) uint8 frame as stored."""
    h, w = frame.shape[:2]
    bw = w // BITS
    # Block centres only: chroma is subsampled, so edges bleed.
    return sum(1 << b for b in range(BITS)
               if frame[h - 9:h - 3, b * bw + 2:(b + 1) * bw - 2, 1].mean() > 127)  # fmt: skip


def _encode(path: Path, frames: int, fps: float, *, rotation: int | None = None,
            audio: bool = False, size: tuple[int, int] = (W, H)) -> Path:  # fmt: skip
    """An H.264 MP4 of ``frames`` frames of :func:`_frame` at a constant ``fps``; ``rotation``:
    the display matrix (degrees anticlockwise, ffmpeg's ``-display_rotation``: a phone held
    upright writes -90, ffprobe's old ``rotate=90``); ``audio``: a sine track as long."""
    w, h = size
    quiet = [FFMPEG, "-hide_banner", "-loglevel", "error", "-y"]
    cmd = [*quiet, "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}", "-r", str(fps), "-i", "-"]
    if audio:
        cmd += ["-f", "lavfi", "-i", f"sine=frequency=440:sample_rate=8000:duration={frames / fps}"]
    cmd += ["-c:v", "libx264", "-preset", "ultrafast", "-pix_fmt", "yuv420p"]
    cmd += ["-c:a", "aac", "-shortest"] if audio else []
    data = b"".join(_frame(i, w, h).tobytes() for i in range(frames))
    plain = path if rotation is None else path.with_name("plain_" + path.name)
    subprocess.run([*cmd, str(plain)], input=data, check=True)
    if rotation is not None:
        # The matrix set on a copy, as a phone writes it. (Given to the encoding itself, ffmpeg
        # would turn the frames instead; and the old "-metadata:s:v rotate=90" is ignored by
        # the bundled ffmpeg.)
        subprocess.run([*quiet, "-display_rotation", str(rotation), "-i", str(plain), "-c", "copy",
                        str(path)], check=True)  # fmt: skip
        plain.unlink()
    return path


def _stream_info(path: Path) -> str:
    """What ``ffmpeg -i`` says of the file (no ffprobe ships with imageio-ffmpeg)."""
    r = subprocess.run([FFMPEG, "-hide_banner", "-i", str(path)], capture_output=True, text=True)
    return r.stderr


def _ffmpeg_first_frame(path: Path, tmp: Path) -> np.ndarray:
    """Frame 0 as ffmpeg itself shows it (its autorotate on): the independent upright truth."""
    png = tmp / (path.stem + "_ffmpeg.png")
    subprocess.run([FFMPEG, "-hide_banner", "-loglevel", "error", "-y", "-i", str(path),
                    "-frames:v", "1", str(png)], check=True)  # fmt: skip
    return np.asarray(Image.open(png).convert("RGB"))


def _red_centre(rgb: np.ndarray) -> tuple[float, float]:
    red = (rgb[..., 0] > 127) & (rgb[..., 1] < 100)
    ys, xs = np.nonzero(red)
    return float(ys.mean()), float(xs.mean())


def _uint8(frames: torch.Tensor) -> np.ndarray:
    return (frames.permute(0, 2, 3, 1).numpy() * 255 + 0.5).astype(np.uint8)


# -- orientation ---------------------------------------------------------------------------------

# display matrix -> where the stored top-left corner (row 5.5, col 7.5 of a 36 x 64 frame) is
# seen, worked out by hand: -90 turns the picture clockwise (a phone held upright), 90
# anticlockwise, 180 upside down.
CORNER = {None: ((H, W), (5.5, 7.5)), -90: ((W, H), (7.5, H - 1 - 5.5)),
          90: ((W, H), (W - 1 - 7.5, 5.5)), 180: ((H, W), (H - 1 - 5.5, W - 1 - 7.5))}  # fmt: skip


@pytest.mark.parametrize("rotation", [None, -90, 90, 180])
def test_rotated_clip_comes_out_upright_once(rotation, tmp_path, monkeypatch):
    path = _encode(tmp_path / "phone.mp4", 6, 30.0, rotation=rotation)
    said = _stream_info(path)
    if rotation is None:
        assert "rotation" not in said
    else:  # the file really carries what phones write
        angle = rf"-?{abs(rotation):.2f}" if abs(rotation) == 180 else rf"{float(rotation):.2f}"
        assert re.search(rf"[Dd]isplay ?[Mm]atrix: rotation of {angle}", said), said
    shape, corner = CORNER[rotation]
    truth = _ffmpeg_first_frame(path, tmp_path)
    assert truth.shape[:2] == shape and _red_centre(truth) == pytest.approx(corner, abs=1.0)

    clip = load_clip(path)
    assert (clip.height, clip.width) == shape  # portrait stays portrait: turned once, not twice
    ours = _uint8(clip.frames)[0]
    assert _red_centre(ours) == pytest.approx(corner, abs=1.0)
    # The same pixels as ffmpeg's own upright decoding (up to its YUV -> RGB rounding).
    assert np.abs(ours.astype(int) - truth.astype(int)).mean() < 4
    info = probe_clip(path, size=32)
    assert (info.height, info.width) == _fit(shape, 32)
    with ClipReader(path, sample_fps=10.0, size=32) as reader:
        assert (reader.height, reader.width) == _fit(shape, 32)
        assert _red_centre(_uint8(reader.read(0, 1).frames)[0]) == pytest.approx(
            (corner[0] * 32 / max(shape), corner[1] * 32 / max(shape)), abs=1.0)

    # Where the decoder does not apply the matrix itself, the readers turn the frames: the
    # same frames again (so the rotation is applied exactly once either way).
    monkeypatch.setattr(video_mod, "_AUTO_ORIENT", False)
    assert torch.equal(load_clip(path).frames, clip.frames)
    with ClipReader(path) as reader:
        assert torch.equal(reader.read().frames, clip.frames)
    assert (probe_clip(path).height, probe_clip(path).width) == shape


def _fit(shape: tuple[int, int], long_side: int) -> tuple[int, int]:
    h, w = shape
    return (long_side, round(w * long_side / h)) if h >= w else (round(h * long_side / w), long_side)


# -- frame rates ---------------------------------------------------------------------------------


@pytest.mark.parametrize("fps, audio", [(30.0, True), (60.0, False), (60.0, True)])
def test_constant_rate_clip_is_sampled_every_kth_frame(fps, audio, tmp_path):
    path = _encode(tmp_path / "c.mp4", int(2 * fps), fps, audio=audio)
    assert ("Audio:" in _stream_info(path)) == audio
    clip = load_clip(path, sample_fps=10.0)
    step = round(fps / 10)
    assert [_index(f) for f in _uint8(clip.frames)] == list(range(0, int(2 * fps), step))
    assert clip.fps == 10.0 and len(clip) == 20
    info = probe_clip(path, sample_fps=10.0)
    assert (info.num_frames, info.fps, info.source_fps, info.duration) == (20, 10.0, fps, 2.0)
    # Without sampling: every frame, in order (what a frame folder gives too).
    every = load_clip(path)
    assert [_index(f) for f in _uint8(every.frames)] == list(range(int(2 * fps)))
    assert every.fps == fps


def _vfr(tmp: Path, durations: list[float]) -> Path:
    """A variable-frame-rate MP4 from an image sequence with a concat list of durations."""
    lines = []
    for i, d in enumerate(durations):
        Image.fromarray(_frame(i)).save(tmp / f"f{i}.png")
        lines += [f"file 'f{i}.png'", f"duration {d}"]
    lines.append(f"file 'f{len(durations) - 1}.png'")  # the concat demuxer's last-frame rule
    (tmp / "list.txt").write_text("\n".join(lines) + "\n")
    path = tmp / "vfr.mp4"
    subprocess.run([FFMPEG, "-hide_banner", "-loglevel", "error", "-y", "-f", "concat", "-safe",
                    "0", "-i", str(tmp / "list.txt"), "-fps_mode", "vfr", "-c:v", "libx264",
                    "-preset", "ultrafast", "-pix_fmt", "yuv420p", str(path)], check=True)  # fmt: skip
    return path


def _pts(path: Path) -> list[float]:
    """Every frame's presentation time in seconds, as ffmpeg's showinfo filter prints it."""
    r = subprocess.run([FFMPEG, "-hide_banner", "-i", str(path), "-vf", "showinfo", "-f", "null",
                        "-"], capture_output=True, text=True, check=True)  # fmt: skip
    return [float(t) for t in re.findall(r"pts_time:\s*([-\d.e]+)", r.stderr)]


def test_variable_rate_clip_is_sampled_by_time_stamps_not_index(tmp_path):
    durations = [0.2, 0.04, 0.36, 0.08, 0.24, 0.12, 0.04, 0.4, 0.08, 0.2]
    path = _vfr(tmp_path, durations)
    pts = _pts(path)
    assert len(pts) >= len(durations) and len(set(np.round(np.diff(pts), 3))) > 2  # irregular
    rate = 12.5
    want, k = [], 0
    while k / rate <= pts[-1] + 1e-6:  # the frame on screen at each sample time
        shown = max(i for i, t in enumerate(pts) if t <= k / rate + 1e-6)
        want.append(min(shown, len(durations) - 1))  # the list's last file is shown twice
        k += 1
    clip = load_clip(path, sample_fps=rate)
    got = [_index(f) for f in _uint8(clip.frames)]
    assert got == want
    assert got != list(range(len(got)))[: len(got)]  # by index it would be another clip
    assert clip.fps == rate
    # Chunks read on from each other and a reopened reader give the same frames (repeats too).
    with ClipReader(path, sample_fps=rate) as reader:
        assert len(reader) == len(want)
        parts = [reader.read(0, 3), reader.read(3, 11), reader.read(11)]
        again = reader.read(2, 5)
    assert torch.equal(torch.cat([p.frames for p in parts]), clip.frames)
    assert torch.equal(again.frames, clip.frames[2:5])
    with ClipReader(path, sample_fps=rate, max_frames=5) as reader:
        assert [_index(f) for f in _uint8(reader.read().frames)] == want[:5]


class _Counting:
    def __init__(self, cap, counts):
        self.cap, self.counts = cap, counts

    def grab(self):
        self.counts["decoded"] += 1
        return self.cap.grab()

    def read(self):
        self.counts["decoded"] += 1
        return self.cap.read()

    def __getattr__(self, name):
        return getattr(self.cap, name)


def test_sampling_decodes_only_up_to_the_last_frame_it_keeps(tmp_path, monkeypatch):
    path = _encode(tmp_path / "long.mp4", 300, 30.0)  # 10 s
    counts = {"decoded": 0}
    real_open = video_mod._open_video

    def counting_open(p):
        cap, fps = real_open(p)
        return _Counting(cap, counts), fps

    monkeypatch.setattr(video_mod, "_open_video", counting_open)
    with ClipReader(path, sample_fps=8.0, max_frames=8) as reader:  # frames 0, 3.75, ... 26.25
        opened = counts["decoded"]
        frames = reader.read().frames
    # Opening read the time stamps up to the first frame past the last sample (0.875 s), and
    # reading decoded up to the last frame kept: about 1 s of the 10 s, twice.
    assert opened <= 28 and counts["decoded"] - opened <= 27
    assert [_index(f) for f in _uint8(frames)] == [int(k * 30 / 8 + 1e-9) for k in range(8)]


def test_masks_are_sampled_with_their_frames(tmp_path):
    path = _encode(tmp_path / "m.mp4", 30, 30.0)
    masks = tmp_path / "masks"
    masks.mkdir()
    for i in range(30):  # mask i: the first i + 1 pixels of the top row
        m = np.zeros((H, W), np.uint8)
        m[0, : i + 1] = 255
        Image.fromarray(m).save(masks / f"{i:05d}.png")
    with ClipReader(path, masks, sample_fps=6.0) as reader:  # every fifth frame
        clip = reader.read()
    assert [_index(f) for f in _uint8(clip.frames)] == [0, 5, 10, 15, 20, 25]
    assert clip.masks[:, 0, 0].sum(-1).tolist() == [1, 6, 11, 16, 21, 26]
    with pytest.raises(ValueError, match="29 masks in .* but 30 frames"):
        (masks / "00029.png").unlink()
        ClipReader(path, masks, sample_fps=6.0)


def test_sampling_a_folder_keeps_folders_as_they_were(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(12):
        Image.fromarray(_frame(i)).save(folder / f"{i:05d}.png")
    assert torch.equal(load_clip(folder).frames, ClipReader(folder).read().frames)
    # A folder's frames are 1/24 s apart: sampled at 8 fps, every third.
    clip = load_clip(folder, sample_fps=8.0)
    assert [_index(f) for f in _uint8(clip.frames)] == [0, 3, 6, 9] and clip.fps == 8.0
    args = cli.build_parser().parse_args(["sketch", str(folder), "--out", str(tmp_path / "o")])
    cli._choose_frames(args)
    assert (args.max_frames, args.sample_fps) == (None, None)  # every frame, at 24, as before


# -- the command's choice ------------------------------------------------------------------------


def _choice(path: Path, tmp: Path, capsys, *options: str) -> tuple[argparse.Namespace, str]:
    args = cli.build_parser().parse_args(["sketch", str(path), "--out", str(tmp / "o"), *options])
    cli._choose_frames(args)
    return args, capsys.readouterr().out.strip()


@pytest.mark.parametrize("seconds, fps, frames, rate, covers", [
    (1.0, 30.0, 30, 30.0, "the whole clip"),     # short: every frame at its own rate
    (4.8, 30.0, 48, 10.0, "the whole clip"),     # lowered to cover it in 48 frames
    (10.0, 60.0, 48, 8.0, "its first 6.0 s"),    # not below 8 fps: the first 6 s
    (60.0, 30.0, 48, 8.0, "its first 6.0 s"),
])  # fmt: skip
def test_a_video_without_options_gets_a_sketch_sized_choice_said_in_one_line(
        seconds, fps, frames, rate, covers, tmp_path, capsys):  # fmt: skip
    path = _encode(tmp_path / "phone.mp4", round(seconds * fps), fps, rotation=-90, audio=True)
    args, said = _choice(path, tmp_path, capsys)
    assert (args.max_frames, args.sample_fps) == (cli.DEFAULT_SKETCH_FRAMES, rate)
    assert said == (f"phone.mp4: {seconds:.1f} s at {fps:g} fps, {H}x{W} -> sketching {frames} "
                    f"frames at {rate:g} fps ({covers}) at {round(224 * H / W)}x224 "
                    "(--max-frames, --fps, --size to change)")  # fmt: skip
    with ClipReader(path, max_frames=args.max_frames, sample_fps=args.sample_fps) as reader:
        assert len(reader) == frames  # what the line says is what is read


def test_max_frames_and_fps_change_the_choice(tmp_path, capsys):
    path = _encode(tmp_path / "phone.mp4", 300, 30.0)
    args, said = _choice(path, tmp_path, capsys, "--max-frames", "20")
    assert (args.max_frames, args.sample_fps) == (20, None)  # the first 20, as before
    assert said == ""
    args, said = _choice(path, tmp_path, capsys, "--fps", "5")
    assert (args.max_frames, args.sample_fps) == (48, 5.0) and "48 frames at 5 fps" in said
    args, said = _choice(path, tmp_path, capsys, "--fps", "5", "--max-frames", "all")
    assert (args.max_frames, args.sample_fps) == (None, 5.0)
    assert "50 frames at 5 fps (the whole clip)" in said
    args, _ = _choice(path, tmp_path, capsys, "--max-frames", "all")
    assert (args.max_frames, args.sample_fps) == (None, None)


TINY = ["--strokes", "3", "--steps", "4", "--warmup-steps", "2", "--atlas-steps", "5",
        "--frames-per-step", "2", "--quiet", "--size", "24"]  # fmt: skip


def test_phone_clip_sketched_with_no_options_writes_the_chosen_rate_everywhere(
        tmp_path, capsys, monkeypatch):  # fmt: skip
    from vecsketch import SketchVideo

    monkeypatch.setenv("VECSKETCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("VECSKETCH_CLIP_WEIGHTS", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    # 4.8 s at 30 fps, portrait as a phone writes it, with sound: 48 frames at 10 fps.
    path = _encode(tmp_path / "phone.mp4", 144, 30.0, rotation=-90, audio=True)
    out = tmp_path / "out"
    assert cli.main(["sketch", str(path), "--out", str(out), *TINY]) == 0  # budgets only
    said = capsys.readouterr().out
    assert "sketching 48 frames at 10 fps (the whole clip) at 14x24" in said
    video = SketchVideo.load(out / "sketch.npz")
    assert (video.num_frames, video.fps, video.height, video.width) == (48, 10.0, 24, 14)
    # The chosen rate in all four: the MP4's header, the GIF's delays, the SVG's timing and
    # the page's clock.
    mp4 = _stream_info(out / "sketch.mp4")
    assert re.search(r"Video: h264.*, 10 fps", mp4), mp4
    assert re.search(r"Duration: 00:00:04\.80", mp4), mp4
    with Image.open(out / "sketch.gif") as im:
        delays = [im.seek(i) or im.info["duration"] for i in range(im.n_frames)]
    assert im.n_frames == 48 and set(delays) == {100}
    svg = (out / "sketch.svg").read_text()
    assert set(re.findall(r'dur="([^"]+)"', svg)) == {"4.8s"}
    page = (out / "index.html").read_text()
    assert 'data-fps="10.0"' in page and 'data-frames="48"' in page
    # The input beside it: upright, at the same rate.
    inp = load_clip(out / "input.mp4")
    assert (inp.height, inp.width) == (24, 14) and len(inp) == 48
    assert re.search(r"Video: h264.*, 10 fps", _stream_info(out / "input.mp4"))
    # apply --input samples the clip as the sketch did: the same input frames, not the first 48.
    again = tmp_path / "again"
    assert cli.main(["apply", str(out / "sketch.npz"), "--input", str(path), "--out", str(again),
                     "--quiet"]) == 0  # fmt: skip
    assert torch.equal(load_clip(again / "input.mp4").frames, inp.frames)


# -- memory: a 60 s 4K clip ----------------------------------------------------------------------

_MEASURE = textwrap.dedent("""
    import resource, sys
    from vecsketch.cli import main
    rc = main(sys.argv[1:])
    print("peak-rss-kb", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
    sys.exit(rc)
""")

_MEASURE_READER = textwrap.dedent("""
    import resource, sys
    from vecsketch.video import ClipReader
    with ClipReader(sys.argv[1], sample_fps=0.8, size=224) as r:  # 48 frames over 60 s
        n = len(r.read())
    print("frames", n)
    print("peak-rss-kb", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
""")


def _peak_mb(text: str) -> float:
    return int(re.search(r"peak-rss-kb (\d+)", text).group(1)) / 1024


@pytest.mark.slow
def test_a_60_s_4k_phone_clip_stays_under_2_gb(tmp_path):
    path = tmp_path / "phone4k.mp4"
    subprocess.run([FFMPEG, "-hide_banner", "-loglevel", "error", "-y", "-display_rotation", "-90",
                    "-f", "lavfi", "-i", "testsrc2=size=3840x2160:rate=30:duration=60",
                    "-f", "lavfi", "-i", "sine=frequency=440:duration=60", "-c:v", "libx264",
                    "-preset", "ultrafast", "-pix_fmt", "yuv420p", "-c:a", "aac", "-shortest",
                    str(path)], check=True)  # fmt: skip
    info = probe_clip(path)
    assert (info.width, info.height, info.source_fps, info.duration) == (2160, 3840, 30.0, 60.0)
    env = {**__import__("os").environ, "VECSKETCH_CACHE": str(tmp_path / "cache"),
           "HOME": str(tmp_path / "home")}  # fmt: skip
    env.pop("VECSKETCH_CLIP_WEIGHTS", None)
    run = subprocess.run([sys.executable, "-c", _MEASURE, "sketch", str(path), "--out",
                          str(tmp_path / "out"), *TINY], capture_output=True, text=True, env=env)  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert "sketching 48 frames at 8 fps (its first 6.0 s)" in run.stdout
    assert _peak_mb(run.stdout) < 2048, run.stdout
    print(f"sketch of a 60 s 4K clip (48 frames, tiny budgets): peak RSS {_peak_mb(run.stdout):.0f} MB")
    # The whole minute sampled (every frame decoded, 48 kept): memory still follows the kept.
    run = subprocess.run([sys.executable, "-c", _MEASURE_READER, str(path)], capture_output=True,
                         text=True, env=env)  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert "frames 48" in run.stdout and _peak_mb(run.stdout) < 2048, run.stdout
    print(f"48 frames sampled over the whole 60 s 4K clip: peak RSS {_peak_mb(run.stdout):.0f} MB")

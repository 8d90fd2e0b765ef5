"""export_streamed and MovieWriter: a long video's outputs written a chunk of frames at a time,
the same as export_all writes them all at once."""

from __future__ import annotations

import pytest
import torch

from vecsketch import export
from vecsketch.data import demo_sketch, synthetic_clip
from vecsketch.video import load_clip


@pytest.fixture(scope="module")
def scene():
    clip = synthetic_clip(frames=11, size=32, seed=2)
    video = export.fill_closed(demo_sketch(clip), "#3366cc")  # fills must survive the chunks
    return clip, video


# Largest difference allowed, in 8-bit levels: one for pictures written as they are; lossy movies
# may spread that one level over a few neighbouring pixels.
_LEVELS = {".png": 1, ".mp4": 3, "webm": 3}


def _files(folder):
    return {p.relative_to(folder).as_posix(): p for p in folder.rglob("*") if p.is_file()}


def test_streamed_outputs_equal_export_all(scene, tmp_path):
    clip, video = scene
    whole = export.export_all(video, tmp_path / "all", clip=clip, progress=False)
    asked = []

    def frames(a, b):
        asked.append((a, b))
        return clip.frames[a:b]

    streamed = export.export_streamed(
        video, tmp_path / "streamed", frames=frames, chunk=4, progress=False
    )
    assert set(streamed) == set(whole) - {"gif", "input_gif", "overlay_gif"}
    # frames were asked for a chunk at a time, once for the movies, and for the contact sheet's
    assert asked == [(0, 4), (4, 8), (8, 11), (0, 1), (5, 6), (10, 11)]
    a, b = _files(tmp_path / "all"), _files(tmp_path / "streamed")
    assert set(b) == {k for k in a if not k.endswith(".gif")}
    for name in b:
        if name.endswith((".mp4", ".webm", ".png")):
            # Pictures compared by what they hold (encoders stamp files), to a level of 8 bits:
            # the rasterizer's sums round differently with another batch of frames (~1e-5).
            x, y = load_clip(a[name]).frames, load_clip(b[name]).frames
            assert x.shape == y.shape and (x - y).abs().max() <= (_LEVELS[name[-4:]] + 0.01) / 255
        elif name != "index.html":  # the page lists the files, which differ by the GIFs
            assert a[name].read_bytes() == b[name].read_bytes(), name
    page = (tmp_path / "streamed" / "index.html").read_text()
    assert "input.mp4" in page and "overlay.webm" in page and ".gif" not in page


def test_streamed_without_frames_and_format_checks(scene, tmp_path):
    _, video = scene
    out = export.export_streamed(video, tmp_path, formats="png,mp4", chunk=3, progress=False)
    assert sorted(out) == ["mp4", "png"]
    assert len(list((tmp_path / "png").glob("frame_*.png"))) == 11
    assert load_clip(out["mp4"]).num_frames == 11
    with pytest.raises(ValueError, match="'gif' is not written by export_streamed"):
        export.export_streamed(video, tmp_path, formats="gif", progress=False)
    with pytest.raises(ValueError, match=r"frames\(0, 3\) must return \(3, 3, 32, 32\) frames"):
        export.export_streamed(video, tmp_path / "x", frames=lambda a, b: torch.zeros(2, 3, 32, 32),
                               formats="mp4", chunk=3, progress=False)  # fmt: skip
    assert not (tmp_path / "x" / "sketch.mp4").exists()  # no half-written movie left


@pytest.mark.parametrize("name", ["m.mp4", "m.webm"])
def test_movie_writer_chunks_equal_one_write(tmp_path, name):
    frames = torch.rand(7, 3, 15, 21, generator=torch.Generator().manual_seed(4))  # odd sizes
    one = tmp_path / f"one_{name}"
    (export.write_mp4 if name.endswith(".mp4") else export.write_webm)(frames, one, fps=6)
    path = tmp_path / name
    with export.MovieWriter(path, fps=6) as movie:
        for a in range(0, 7, 3):
            movie.write(frames[a : a + 3])
            assert not path.exists()  # the file appears complete, at the end
    assert movie.frames == 7
    assert torch.equal(load_clip(path).frames, load_clip(one).frames)


def test_movie_writer_failure_keeps_the_earlier_file(tmp_path):
    path = tmp_path / "m.mp4"
    export.write_mp4(torch.rand(2, 3, 8, 8), path, fps=5)
    good = path.read_bytes()
    with pytest.raises(ValueError, match="every chunk must have frames of 8x8, got 10x8"):
        with export.MovieWriter(path, fps=5) as movie:
            movie.write(torch.rand(3, 3, 8, 8))
            movie.write(torch.rand(3, 3, 8, 10))
    assert path.read_bytes() == good and sorted(p.name for p in tmp_path.iterdir()) == ["m.mp4"]
    with pytest.raises(ValueError, match="no frames were written"):
        export.MovieWriter(tmp_path / "n.mp4", fps=5).close()
    with pytest.raises(ValueError, match="path must end in .mp4 or .m4v or .webm"):
        export.MovieWriter(tmp_path / "n.gif", fps=5)
    with pytest.raises(ValueError, match="fps must be a number > 0"):
        export.MovieWriter(tmp_path / "n.mp4", fps=0)

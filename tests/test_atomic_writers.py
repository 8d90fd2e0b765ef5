"""Every writer is atomic: killed or failing mid-file, the previous good file stays in place.

The writers here are the ones that encode many frames (videos, GIFs) or many files (atlas
export), where a shortened file under the final name would otherwise be the result of Ctrl-C,
``kill -9`` or a full disk.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from PIL import Image

import vecsketch
from vecsketch import atomic
from vecsketch.atlas import AtlasConfig, LayeredAtlas
from vecsketch.export import previews
from vecsketch.video import Clip, load_clip, write_image, write_video

TINY_ATLAS = dict(samples=64, color_grid_finest=16, color_grid_levels=2, alpha_grid_finest=8,
                  alpha_grid_levels=2, mapping_grid_finest=8, mapping_grid_levels=2)  # fmt: skip


def _frames(seed: int, t: int = 4, h: int = 16, w: int = 20) -> torch.Tensor:
    return torch.rand(t, 3, h, w, generator=torch.Generator().manual_seed(seed))


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if atomic.TEMP_MARKER in p.name)


# A child process that patches OpenCV's writer to SIGKILL itself right after the first frame.
KILL_AFTER_FIRST_FRAME = """
import os, signal, sys
import cv2, torch
torch.set_num_threads(1)
real = cv2.VideoWriter

class Killing:
    def __init__(self, *args):
        self.writer = real(*args)
    def isOpened(self):
        return self.writer.isOpened()
    def release(self):
        self.writer.release()
    def write(self, image):
        self.writer.write(image)
        os.kill(os.getpid(), signal.SIGKILL)

cv2.VideoWriter = Killing
frames = torch.rand(4, 3, 16, 20, generator=torch.Generator().manual_seed(9))
kind, path = sys.argv[1], sys.argv[2]
if kind == "write_video":
    from vecsketch.video import write_video
    write_video(path, frames, fps=5)
else:
    from vecsketch.export import previews
    getattr(previews, kind)(frames, path, fps=5)
print("not killed")
"""


# write_mp4 shares write_webm's code (previews._write_cv2); one child process each costs seconds.
@pytest.mark.parametrize("kind, name", [("write_video", "v.mp4"), ("write_webm", "p.webm")])
def test_writer_killed_after_the_first_frame_leaves_the_previous_file(tmp_path, kind, name):
    path = tmp_path / name
    first = _frames(1)
    if kind == "write_video":
        write_video(path, first, fps=5)
    else:
        getattr(previews, kind)(first, path, fps=5)
    good = path.read_bytes()
    assert good and load_clip(path).num_frames == 4
    env = dict(os.environ, PYTHONPATH=str(Path(vecsketch.__file__).parents[1]))
    proc = subprocess.run([sys.executable, "-c", KILL_AFTER_FIRST_FRAME, kind, str(path)],
                          capture_output=True, text=True, env=env, timeout=120)  # fmt: skip
    assert proc.returncode == -signal.SIGKILL, proc.stderr  # really killed mid-file
    assert "not killed" not in proc.stdout
    assert path.read_bytes() == good  # the previous good file, whole
    assert load_clip(path).num_frames == 4
    assert len(_leftovers(tmp_path)) == 1  # the killed writer's temporary...
    atomic.clean_stale_temporaries(tmp_path)  # ...which the commands clean before writing
    assert _leftovers(tmp_path) == [] and [p.name for p in tmp_path.iterdir()] == [name]


def test_pillow_writers_failing_midway_leave_the_previous_file(tmp_path, monkeypatch):
    frames = _frames(2)
    targets = {
        "image": (lambda: write_image(tmp_path / "a.png", frames[0]), tmp_path / "a.png"),
        "gif": (lambda: previews.write_gif(frames, tmp_path / "a.gif", fps=5), tmp_path / "a.gif"),
        "png_frames": (
            lambda: previews.write_png_frames(frames, tmp_path / "pngs"),
            tmp_path / "pngs" / "frame_00000.png",
        ),
    }
    good = {}
    for key, (write, path) in targets.items():
        write()
        good[key] = path.read_bytes()
    frames.mul_(0.5)  # different content from here on
    real = Image.Image.save

    def failing(self, fp, *args, **kwargs):
        real(self, fp, *args, **kwargs)
        Path(fp).write_bytes(Path(fp).read_bytes()[:20])  # a shortened file...
        raise OSError(28, "No space left on device")  # ...and the encoder's error

    monkeypatch.setattr(Image.Image, "save", failing)
    for key, (write, path) in targets.items():
        with pytest.raises(OSError, match="No space left"):
            write()
        assert path.read_bytes() == good[key], key
        assert _leftovers(path.parent) == [], key


@pytest.mark.parametrize(
    "failing", ["reconstruction.mp4", "frame_0002_alpha.png", "atlas_background.png", "psnr.json"]
)
def test_failed_atlas_export_leaves_the_previous_file(tmp_path, monkeypatch, failing):
    g = torch.Generator().manual_seed(0)
    clip = Clip(torch.rand(3, 3, 12, 16, generator=g), torch.rand(3, 1, 12, 16, generator=g) > 0.5)
    atlas = LayeredAtlas(AtlasConfig.default(**TINY_ATLAS), 12, 16, 3)
    written = atlas.export(tmp_path, clip, atlas_resolution=16)
    assert failing in written
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    with torch.no_grad():
        for p in atlas.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.3)  # every output changes

    class LostDisk:  # the atomic writer's os, whose final rename of one file fails
        def __getattr__(self, name):
            return getattr(os, name)

        @staticmethod
        def replace(src, dst):
            if Path(dst).name == failing:
                raise OSError(5, "Input/output error")
            os.replace(src, dst)

    monkeypatch.setattr(atomic, "os", LostDisk())
    with pytest.raises(OSError, match="Input/output error"):
        atlas.export(tmp_path, clip, atlas_resolution=16)
    assert (tmp_path / failing).read_bytes() == before[failing]  # the previous file, whole
    assert _leftovers(tmp_path) == []
    monkeypatch.undo()
    atlas.export(tmp_path, clip, atlas_resolution=16)  # a good export replaces it
    assert (tmp_path / failing).read_bytes() != before[failing]
    assert _leftovers(tmp_path) == []

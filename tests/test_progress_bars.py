"""Every long stage of ``vecsketch sketch`` shows a progress bar with an ETA; ``--quiet`` none.

Issue 18 item 6. The stages that had none: the initial strokes, the atlas's initialisation from
the flow (one registration per frame) and the atlas exports (reconstruction, alpha and
comparison videos, textures, PSNR). A tiny clip is sketched twice in-process with stderr
captured: without ``--quiet`` each of those bars is drawn (tqdm's "label: 40%|##  | 4/10 [" form,
the detector of ``tests/test_wheel_cli.py``); with it, nothing of a bar is written at all.
The bars must not move a result: the two runs' sketches are equal.
"""

from __future__ import annotations

import re

import numpy as np

from test_wheel_cli import BAR
from vecsketch import SketchVideo, export
from vecsketch.cli import main
from vecsketch.data import synthetic_clip

#: The bars this change added, and ones that were there before (they show the run is the same
#: kind of run with and without --quiet).
NEW = ("initial strokes", "atlas init (background)", "atlas export")
OLD = ("atlas", "sketch (main)", "export")


def _bars(stderr: str) -> dict[str, tuple[int, int]]:
    """label -> (n, total) of the last drawing of each tqdm bar in ``stderr``."""
    last = {}
    for m in re.finditer(r"([A-Za-z][\w ()\-]*): +\d+%\|[^|]*\| *(\d+)/(\d+) \[\d", stderr):
        last[m.group(1).strip()] = (int(m.group(2)), int(m.group(3)))
    return last


def _sketch(tmp_path, capsys, *extra: str) -> tuple[str, SketchVideo]:
    frames, out = tmp_path / "frames", tmp_path / ("out" + "".join(extra))
    if not frames.exists():
        export.write_png_frames(synthetic_clip(frames=3, size=24).frames, frames)
    capsys.readouterr()
    args = ["sketch", str(frames), "--out", str(out), "--steps", "2", "--atlas-steps", "5",
            "--strokes", "3", "--warmup-steps", "2", "--threads", "1", *extra]  # fmt: skip
    assert main(args) == 0
    return capsys.readouterr().err, SketchVideo.load(out / "sketch.npz")


def test_long_stages_show_bars_and_quiet_silences_them(tmp_path, capsys):
    shown, video = _sketch(tmp_path, capsys)
    bars = _bars(shown)
    for label in NEW + OLD:
        assert label in bars, f"no '{label}' bar; bars drawn: {sorted(bars)}"
    # The atlas export's steps are counted ahead (frames' worth of work per pass, one per
    # file): the bar must end exactly full, or its ETA was wrong all along.
    n, total = bars["atlas export"]
    assert n == total > 3 * 2, bars["atlas export"]  # at least the renders and the coverage

    quiet, quiet_video = _sketch(tmp_path, capsys, "--quiet")
    assert "\r" not in quiet and not BAR.search(quiet), quiet[-2000:]
    assert not _bars(quiet)
    # Bars only: the same run draws the same strokes.
    np.testing.assert_array_equal(quiet_video.points.numpy(), video.points.numpy())
    np.testing.assert_array_equal(quiet_video.widths.numpy(), video.widths.numpy())

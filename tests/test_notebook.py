"""Notebook display: SketchVideo, Clip and ``vecsketch.show`` inline, and the quickstart notebook.

Truth used here: Python's HTML parser (the fragments are well formed), resvg (an independent SVG
renderer) for what the embedded SVG draws, compared with ``render_strokes``; Pillow decoding the
inline PNGs; nbclient executing ``examples/quickstart.ipynb`` in a real kernel (slow suite).
"""

from __future__ import annotations

import base64
import io
import os
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
import torch

import vecsketch
from test_export import hwc, moving_video, resvg
from vecsketch import SketchVideo, render_strokes, show
from vecsketch.data import synthetic_clip
from vecsketch.export import animated_svg_string
from vecsketch.notebook import SketchDisplay, display_scale, video_html

ROOT = Path(__file__).resolve().parents[1]
VOID = {"img", "input", "br", "hr", "meta", "link", "source"}
URL = re.compile(r"https?://", re.I)
#: The SVG namespace is a name, never fetched: the one http string allowed.
SVG_NS = "http://www.w3.org/2000/svg"


class Checker(HTMLParser):
    """Well-formedness (every element closed, in order), ids, attributes, script text."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.stack: list[str] = []
        self.errors: list[str] = []
        self.ids: list[str] = []
        self.tags: list[tuple[str, dict]] = []
        self.script = ""
        self._in_script = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.append((tag, a))
        if "id" in a:
            self.ids.append(a["id"])
        if tag not in VOID:
            self.stack.append(tag)
        self._in_script = tag == "script"

    def handle_startendtag(self, tag, attrs):
        a = dict(attrs)
        self.tags.append((tag, a))
        if "id" in a:
            self.ids.append(a["id"])

    def handle_endtag(self, tag):
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes {self.stack[-1:] or 'nothing'}")
        else:
            self.stack.pop()
        self._in_script = False

    def handle_data(self, data):
        if self._in_script:
            self.script += data


def check_html(text: str) -> Checker:
    c = Checker()
    c.feed(text)
    c.close()
    assert not c.errors and not c.stack, (c.errors, c.stack)
    for tag, attrs in c.tags:  # nothing is fetched: no http(s) in any attribute but xmlns
        for k, v in attrs.items():
            if k != "xmlns":
                assert not URL.search(v or ""), (tag, k, v[:80])
            else:
                assert v == SVG_NS
    assert not URL.search(c.script)
    assert len(c.ids) == len(set(c.ids))
    return c


def svg_of(fragment: str) -> str:
    m = re.search(r"<svg\b.*</svg>", fragment, re.S)
    assert m, "no <svg> element"
    return m.group(0)


def black_video(T=4, N=8, H=48, W=64):
    v = moving_video(T=T, N=N, H=H, W=W, seed=3)
    return SketchVideo(v.points, v.widths, torch.tensor([[0.0, 0, 0, 1]]).repeat(N, 1), H, W, 10.0)


# ------------------------------------------------------------------------- SketchVideo


def test_sketch_video_player_is_well_formed_local_and_draws_frame_0():
    v = black_video()
    page = v._repr_html_()
    c = check_html(page)
    scale = display_scale(v.height, v.width)
    # The embedded SVG is the animated SVG of the video, at the displayed size.
    expected = animated_svg_string(v, background="white", scale=scale)
    assert svg_of(page) == expected[expected.index("<svg") :].strip()
    # Controls: a button, a slider over the T frames; the script drives this player's SVG.
    inputs = [a for t, a in c.tags if t == "input"]
    assert len(inputs) == 1 and (inputs[0]["min"], inputs[0]["max"]) == ("0", str(v.num_frames - 1))
    assert sum(t == "button" for t, _ in c.tags) == 1
    for needed in ("pauseAnimations", "unpauseAnimations", "setCurrentTime", "fps = 10.0"):
        assert needed in c.script
    root = c.ids[0]
    assert all(i == root or i.startswith(root + "-") for i in c.ids)
    assert set(re.findall(r'getElementById\("([^"]+)"\)', c.script)) == set(c.ids)
    # What a renderer without SMIL draws (frame 0) is our render of frame 0 at that size.
    ref = resvg(svg_of(page))
    ours = hwc(render_strokes(v.points[0] * scale, v.widths[0] * scale, v.colors,
                              height=round(v.height * scale), width=round(v.width * scale)))  # fmt: skip
    assert ref.shape == ours.shape
    assert np.abs(ours - ref).mean() < 0.02


def test_two_players_do_not_share_ids():
    v = black_video(T=3)
    a, b = check_html(v._repr_html_()), check_html(v._repr_html_())
    assert not set(a.ids) & set(b.ids)
    both = check_html(v._repr_html_() + v._repr_html_())
    assert len(both.ids) == 2 * len(a.ids)


def test_one_frame_is_a_still_without_script():
    v = black_video(T=1)
    c = check_html(video_html(v, scale=2.0))
    assert not c.script and not any(t in ("input", "button") for t, _ in c.tags)
    assert not re.search(r"<animate", svg_of(video_html(v)))


def test_player_escapes_and_checks_its_arguments():
    with pytest.raises(TypeError, match="video must be a vecsketch.SketchVideo"):
        video_html("not a video")
    with pytest.raises(ValueError, match="scale"):
        video_html(black_video(T=2), scale=-1.0)


# ------------------------------------------------------------------------------- Clip


@pytest.mark.parametrize("frames,size,shown", [(8, 64, 6), (3, 200, 3), (1, 32, 1)])
def test_clip_strip_has_a_few_downscaled_frames(frames, size, shown):
    from PIL import Image

    clip = synthetic_clip(frames=frames, size=size)
    c = check_html(clip._repr_html_())
    imgs = [a for t, a in c.tags if t == "img"]
    assert len(imgs) == shown
    assert [a["alt"] for a in imgs][0] == "frame 0" and imgs[-1]["alt"] == f"frame {frames - 1}"
    for a in imgs:
        head, data = a["src"].split(",", 1)
        assert head == "data:image/png;base64"
        im = Image.open(io.BytesIO(base64.b64decode(data)))
        assert im.format == "PNG" and im.height == min(size, 96)
        assert (im.width, im.height) == (int(a["width"]), int(a["height"]))
        # The picture is the frame, downscaled: against torch's area average of it.
        t = int(a["alt"].split()[1])
        want = torch.nn.functional.interpolate(clip.frames[t : t + 1].double(),
                                               size=(im.height, im.width), mode="area")[0]  # fmt: skip
        got = np.asarray(im.convert("RGB"), dtype=np.float64) / 255.0
        assert np.abs(got - hwc(want)).mean() < 0.03


# ------------------------------------------------------------------------------- show


def test_show_one_frame_draws_our_render():
    from PIL import Image

    v = black_video(T=1)
    shown = show(v.points[0], v.widths[0], v.colors, height=v.height, width=v.width)
    assert isinstance(shown, SketchDisplay)
    page = shown._repr_html_()
    c = check_html(page)
    assert not c.script
    s = shown.scale
    ours = render_strokes(v.points[0] * s, v.widths[0] * s, v.colors,
                          height=round(v.height * s), width=round(v.width * s))  # fmt: skip
    assert np.abs(hwc(ours) - resvg(svg_of(page))).mean() < 0.02
    png = Image.open(io.BytesIO(shown._repr_png_()))
    got = np.asarray(png.convert("RGB"), dtype=np.float64) / 255.0
    assert np.abs(got - hwc(ours)).max() <= 0.5 / 255 + 1e-9  # the same render, 8-bit rounded


def test_show_frames_plays_and_sizes_the_canvas_to_the_strokes():
    P = torch.tensor([[[2.0, 3.0], [10.0, 1.0], [20.0, 30.0], [40.5, 12.0]]], dtype=torch.float64)
    frames = P[None] + torch.arange(3.0, dtype=torch.float64)[:, None, None, None]
    shown = show(frames, 2.0)  # colors None: opaque black
    v = shown.video
    assert (v.num_frames, v.num_strokes) == (3, 1) and v.points.dtype == torch.float64
    # Largest x is 42.5, largest y 32 (frame 2), plus the width 2: ceil -> 45 x 34.
    assert (v.width, v.height) == (45, 34)
    assert v.colors.tolist() == [[0.0, 0.0, 0.0, 1.0]]
    c = check_html(shown._repr_html_())
    assert "setCurrentTime" in c.script
    assert shown._repr_png_()[:8] == b"\x89PNG\r\n\x1a\n"


def test_show_rejects_bad_input_naming_it():
    with pytest.raises(ValueError, match="points must have shape"):
        show(torch.zeros(4, 2), 1.0)
    with pytest.raises(ValueError, match="widths must"):
        show(torch.zeros(2, 4, 2), torch.ones(3))
    with pytest.raises(ValueError, match="colors must be the same in every frame"):
        show(torch.zeros(2, 1, 4, 2), 1.0, torch.rand(2, 1, 4))


def test_show_is_exported_from_vecsketch():
    assert vecsketch.show is show and "show" in vecsketch.__all__
    assert "export_lottie" in vecsketch.__all__ and "export_lottie" in vecsketch.export.__all__


# ------------------------------------------------------------------- the quickstart notebook


@pytest.mark.slow
def test_quickstart_notebook_runs_without_an_error_cell(tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    nb = nbformat.read(ROOT / "examples" / "quickstart.ipynb", as_version=4)
    # The kernel is a child process: it imports this checkout's vecsketch, torch as the tests do.
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT / "src"),
                                                      os.environ.get("PYTHONPATH", "")]))  # fmt: skip
    monkeypatch.setenv("OMP_WAIT_POLICY", "PASSIVE")
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})  # fmt: skip
    client.execute()  # raises CellExecutionError on the first cell that fails
    outputs = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    html = [o.data["text/html"] for o in outputs if "text/html" in o.get("data", {})]
    # The clip strip, two show() outputs and the sketch video's player.
    assert sum("vecsketch-clip" in h for h in html) == 1
    assert sum("vecsketch-player" in h for h in html) == 2
    assert sum("vecsketch-sketch" in h for h in html) == 1
    for h in html:
        check_html(h)
    assert (tmp_path / "quickstart_out" / "sketch.json").is_file()
    assert (tmp_path / "quickstart_out" / "anim.json").is_file()

"""vecsketch.export: SVG/raster outputs and the applications, against independent truth.

Truth used here: the video's own tensors (exact round trips through the text formats), an
independent SVG renderer (resvg) for what the SVG files mean, ``render_strokes`` called directly
for compositing, Pillow/OpenCV decoders for the movie files, and Green's theorem for fill areas.
"""

from __future__ import annotations

import importlib.util
import io
import json
import logging
import math
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from html.parser import HTMLParser

import numpy as np
import pytest
import torch

from vecsketch import export as E
from vecsketch import load_svg, render_strokes, save_svg
from vecsketch.export import previews
from vecsketch.export.previews import mp4_codec
from vecsketch.sketch_video import SketchVideo
from vecsketch.svg import svg_string

NS = "{http://www.w3.org/2000/svg}"
NUM = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def moving_video(T=5, N=6, H=48, W=64, dtype=torch.float32, vary_widths=True, seed=0, fps=10.0):
    """Random short strokes that rotate and drift a few pixels per frame (every frame differs)."""
    g = torch.Generator().manual_seed(seed)
    start = torch.rand(N, 1, 2, generator=g, dtype=torch.float64) * torch.tensor([W, H]) * 0.6
    start = start + torch.tensor([W, H]) * 0.2
    steps = (torch.rand(N, 3, 2, generator=g, dtype=torch.float64) * 2 - 1) * 0.12 * min(H, W)
    base = torch.cat([start, start + steps.cumsum(1)], 1)
    centre = torch.tensor([W / 2, H / 2], dtype=torch.float64)
    frames = []
    for t in range(T):
        a = 0.12 * t
        R = torch.tensor(
            [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=torch.float64
        )
        frames.append((base - centre) @ R.T + centre + torch.tensor([1.5 * t, -0.7 * t]))
    points = torch.stack(frames).to(dtype)
    w = 1.5 + torch.rand(N, generator=g, dtype=torch.float64) * 2
    widths = w.expand(T, N).clone()
    if vary_widths:
        widths = widths * (1 + 0.2 * torch.sin(torch.arange(T, dtype=torch.float64)))[:, None]
    colors = torch.rand(N, 4, generator=g, dtype=torch.float64)
    colors[:, 3] = colors[:, 3] * 0.5 + 0.5
    return SketchVideo(points, widths.to(dtype), colors.to(dtype), H, W, fps)


def teardrop(cx=32.0, cy=44.0, s=20.0):
    """A closed cubic (end points equal) enclosing a round region: (4, 2) float64."""
    return torch.tensor([[cx, cy], [cx - 1.3 * s, cy - s * 1.6], [cx + 1.3 * s, cy - s * 1.6],
                         [cx, cy]], dtype=torch.float64)  # fmt: skip


def one_stroke_video(P, width=2.0, T=1, H=64, W=64, color=(0.0, 0.0, 0.0, 1.0)):
    pts = P.to(torch.float32).expand(T, 1, 4, 2).clone()
    return SketchVideo(pts, torch.full((T, 1), width), torch.tensor([color]), H, W, 12.0)


def resvg(svg_text: str) -> np.ndarray:
    resvg_py = pytest.importorskip("resvg_py")
    from PIL import Image

    png = bytes(resvg_py.svg_to_bytes(svg_string=svg_text, background="#ffffff"))
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64) / 255.0


def hwc(img: torch.Tensor) -> np.ndarray:
    return img.permute(1, 2, 0).double().numpy()


def iou_dark(a: np.ndarray, b: np.ndarray) -> float:
    da, db = a.mean(-1) < 0.5, b.mean(-1) < 0.5
    return (da & db).sum() / max((da | db).sum(), 1)


def green_area(P: torch.Tensor) -> float:
    """Exact area enclosed by the cubic and the chord p3 -> p0 (Green's theorem, polynomials)."""
    from numpy.polynomial import Polynomial as Poly

    t = Poly([0, 1])
    s = 1 - t
    basis = [s**3, 3 * s * s * t, 3 * s * t * t, t**3]
    p = P.double().numpy()
    x = sum(b * p[i, 0] for i, b in enumerate(basis))
    y = sum(b * p[i, 1] for i, b in enumerate(basis))
    curve = (x * y.deriv() - y * x.deriv()).integ()
    chord = p[3, 0] * p[0, 1] - p[3, 1] * p[0, 0]
    return abs(0.5 * (curve(1.0) - curve(0.0) + chord))


# ------------------------------------------------------------------------------ animated SVG


def parse_numbers(text: str) -> list[float]:
    return [float(m) for m in NUM.findall(text)]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_animated_svg_structure_and_exact_values(tmp_path, dtype):
    v = moving_video(T=5, N=6, dtype=dtype)
    path = E.animated_svg(v, tmp_path / "a.svg")
    root = ET.parse(path).getroot()
    assert root.tag == NS + "svg" and root.get("viewBox") == "0 0 64 48"
    assert (root.get("width"), root.get("height")) == ("64", "48")
    paths = root.findall(NS + "path")
    assert len(paths) == v.num_strokes
    ref = ET.fromstring(svg_string(*v.frame(0), height=48, width=64)).findall(NS + "path")
    for n, (el, ref_el) in enumerate(zip(paths, ref, strict=True)):
        # Static attributes are save_svg's for frame 0 (what a renderer without SMIL shows).
        for a in ("d", "fill", "stroke", "stroke-opacity", "stroke-width", "stroke-linecap",
                  "stroke-linejoin"):  # fmt: skip
            assert el.get(a) == ref_el.get(a), a
        anims = {a.get("attributeName"): a for a in el.findall(NS + "animate")}
        assert set(anims) == {"d", "stroke-width"}  # the widths vary in this video
        for a in anims.values():
            assert a.get("calcMode") == "discrete" and a.get("repeatCount") == "indefinite"
            assert a.get("dur").endswith("s") and float(a.get("dur")[:-1]) == pytest.approx(0.5)
            keys = [float(k) for k in a.get("keyTimes").split(";")]
            assert keys == pytest.approx([t / 5 for t in range(5)], abs=1e-11)
        values = anims["d"].get("values").split(";")
        assert len(values) == v.num_frames
        got = torch.tensor([parse_numbers(d) for d in values], dtype=torch.float64)
        assert all(d.startswith("M ") and " C " in d for d in values)
        assert torch.equal(got.to(dtype).reshape(5, 4, 2), v.points[:, n])
        w = torch.tensor(parse_numbers(anims["stroke-width"].get("values")), dtype=torch.float64)
        assert torch.equal(w.to(dtype), v.widths[:, n])


def test_animated_svg_frame_timing_and_options():
    v = moving_video(T=4, N=2, vary_widths=False, fps=8.0)
    root = ET.fromstring(E.animated_svg_string(v, background="white", scale=2.5))
    assert (root.get("width"), root.get("height"), root.get("viewBox")) == (
        "160",
        "120",
        "0 0 64 48",
    )
    assert root.find(NS + "rect").get("fill") == "white"
    for el in root.findall(NS + "path"):  # constant widths: only d is animated
        (anim,) = el.findall(NS + "animate")
        assert anim.get("attributeName") == "d" and anim.get("dur") == "0.5s"
        assert anim.get("keyTimes") == "0;0.25;0.5;0.75"  # frame t from t/fps to (t+1)/fps
    assert E.key_times(4) == [0.0, 0.25, 0.5, 0.75]
    single = moving_video(T=1, N=2)
    assert "<animate" not in E.animated_svg_string(single)
    # Without SMIL (and at scale 1) the file reads as frame 0.
    r = load_svg_text(E.animated_svg_string(v))
    assert torch.equal(r.points, v.points[0]) and torch.equal(r.widths, v.widths[0])


def load_svg_text(text: str):
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "x.svg"
        f.write_text(text)
        return load_svg(f)


# ------------------------------------------------------------------------ per-frame SVGs


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_frame_svgs_load_back_exactly(tmp_path, dtype):
    v = moving_video(T=3, dtype=dtype)
    files = E.frame_svgs(v, tmp_path / "svg")
    assert [f.name for f in files] == ["frame_00000.svg", "frame_00001.svg", "frame_00002.svg"]
    for t, f in enumerate(files):
        r = load_svg(f, dtype=dtype)
        assert (r.height, r.width) == (48, 64)
        assert torch.equal(r.points, v.points[t]) and torch.equal(r.widths, v.widths[t])
        torch.testing.assert_close(r.colors, v.colors, atol=2e-16, rtol=0)
        assert f.read_text() == svg_string(*v.frame(t), height=48, width=64)


def test_frame_svgs_agree_with_resvg():
    """resvg of each frame's SVG against our render: MAD and dark-pixel IoU as in test_svg."""
    v = moving_video(T=4, N=8, H=64, W=64, seed=3)
    v = SketchVideo(v.points, v.widths, torch.tensor([[0.0, 0, 0, 1]]).repeat(8, 1), 64, 64, 10.0)
    ours = E.render(v)
    for t in range(v.num_frames):
        ref = resvg(E.frame_svg_string(v, t))
        assert np.abs(hwc(ours[t]) - ref).mean() < 0.02
        assert iou_dark(hwc(ours[t]), ref) > 0.85


# --------------------------------------------------------------------------- raster files


def test_png_frames_are_our_render(tmp_path):
    from PIL import Image

    from vecsketch.video import to_uint8

    v = moving_video(T=3)
    files = E.write_png_frames(v, tmp_path / "png", scale=1.5)
    expected = to_uint8(v.render(scale=1.5))
    assert len(files) == 3
    for f, e in zip(files, expected, strict=True):
        with Image.open(f) as im:
            assert im.size == (96, 72) and im.mode == "RGB"
            assert np.array_equal(np.asarray(im), e)


def test_gif_frames_size_and_timing(tmp_path):
    from PIL import Image

    v = moving_video(T=5, fps=12.0)
    f = E.write_gif(v, tmp_path / "s.gif")
    with Image.open(f) as im:
        assert im.size == (64, 48) and im.n_frames == 5 and im.info.get("loop") == 0
        durations = []
        for k in range(im.n_frames):
            im.seek(k)
            durations.append(im.info["duration"])
            if k == 0:
                first = np.asarray(im.convert("RGB"), dtype=np.float64) / 255
    assert durations == E.gif_durations(5, 12.0) and sum(durations) == 420  # round(500 / 12) cs
    assert np.abs(first - hwc(v.render([0])[0])).mean() < 0.02  # palette quantisation only
    assert E.gif_durations(3, 30.0) == [30, 40, 30]  # frame starts at 0, 3, 7, 10 cs: no drift


@pytest.mark.parametrize("writer, suffix", [(E.write_mp4, ".mp4"), (E.write_webm, ".webm")])
@pytest.mark.parametrize("size", [(48, 64), (47, 63)])
def test_movies_decode_with_opencv(tmp_path, writer, suffix, size):
    cv2 = pytest.importorskip("cv2")
    H, W = size
    v = moving_video(T=4, H=H, W=W)
    f = writer(v, tmp_path / f"s{suffix}")
    cap = cv2.VideoCapture(str(f))
    frames = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(bgr[..., ::-1].astype(np.float64) / 255)
    cap.release()
    assert len(frames) == 4
    assert frames[0].shape == (H + H % 2, W + W % 2, 3)  # odd sizes padded to even
    ours = v.render()
    for got, want in zip(frames, ours, strict=True):  # lossy codecs: loose agreement
        assert np.abs(got[:H, :W] - hwc(want)).mean() < 0.05


def test_raster_writers_accept_frames_and_check_arguments(tmp_path):
    frames = torch.rand(3, 3, 16, 20)
    assert E.write_gif(frames, tmp_path / "a.gif", fps=5).is_file()
    with pytest.raises(ValueError, match="fps is required"):
        E.write_mp4(frames, tmp_path / "a.mp4")
    with pytest.raises(ValueError, match="path must end in .webm"):
        E.write_webm(frames, tmp_path / "a.mp4", fps=5)
    with pytest.raises(ValueError, match="scale and background"):
        E.write_png_frames(frames, tmp_path / "p", scale=2.0)
    with pytest.raises(TypeError, match="source must be a SketchVideo"):
        E.write_gif([1, 2], tmp_path / "a.gif", fps=5)
    with pytest.raises(ValueError, match=r"source frames must have shape \(T, 3, H, W\)"):
        E.write_gif(torch.rand(3, 16, 20), tmp_path / "a.gif", fps=5)
    assert not list(tmp_path.glob(".*tmp*"))  # failed writes leave no temporary files


# ------------------------------------------------------------------------------ compositing


def test_overlay_equals_render_strokes_over_the_frames():
    v = moving_video(T=3, dtype=torch.float64)  # float64: batching changes float32 sums by ~1e-6
    clip = torch.rand(3, 3, 48, 64, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    out = E.overlay_frames(v, clip)
    for t in range(3):
        ref = render_strokes(v.points[t], v.widths[t], v.colors, height=48, width=64,
                             background=clip[t])  # fmt: skip
        torch.testing.assert_close(out[t], ref, atol=1e-12, rtol=0)
    assert torch.equal(E.overlay_frames(v, clip, opacity=0.0), clip)
    half = v.colors.clone()
    half[:, 3] *= 0.5
    ref = render_strokes(v.points[1], v.widths[1], half, height=48, width=64, background=clip[1])
    torch.testing.assert_close(E.overlay_frames(v, clip, opacity=0.5)[1], ref, atol=1e-12, rtol=0)


def test_on_background_still_and_video():
    v = moving_video(T=3, dtype=torch.float64)
    plate = torch.rand(3, 48, 64, dtype=torch.float64)
    out = E.on_background(v, plate)
    assert out.shape == (3, 3, 48, 64)
    for t in range(3):
        ref = render_strokes(
            v.points[t], v.widths[t], v.colors, height=48, width=64, background=plate
        )
        torch.testing.assert_close(out[t], ref, atol=1e-12, rtol=0)
    torch.testing.assert_close(E.on_background(v, plate[None]), out)
    movie = torch.rand(3, 3, 48, 64, dtype=torch.float64)
    torch.testing.assert_close(E.on_background(v, movie), E.overlay_frames(v, movie))


# ----------------------------------------------------------------------------- applications


def test_resize_is_vector():
    v = moving_video(T=3)
    big = E.resize(v, scale=2.0)
    assert (big.height, big.width) == (96, 128)
    assert torch.equal(big.render(), v.render(scale=2.0))  # same arithmetic: bit-identical
    by_size = E.resize(v, height=96)
    assert (by_size.height, by_size.width) == (96, 128)
    assert torch.equal(by_size.points, big.points) and torch.equal(by_size.widths, big.widths)
    wide = E.resize(v, height=48, width=128)  # new aspect: x doubles, y stays, widths by sqrt(2)
    assert torch.equal(wide.points[..., 0], v.points[..., 0] * 2) and torch.equal(
        wide.points[..., 1], v.points[..., 1]
    )
    torch.testing.assert_close(wide.widths, v.widths * math.sqrt(2.0))
    assert torch.equal(wide.colors, v.colors) and wide.fps == v.fps


def test_recolor_changes_only_colours():
    v = moving_video(T=2)
    r = E.recolor(v, "#ff8000")
    assert torch.equal(r.points, v.points) and torch.equal(r.widths, v.widths)
    torch.testing.assert_close(r.colors[:, :3], torch.tensor([1.0, 128 / 255, 0.0]).expand(6, 3))
    assert torch.equal(r.colors[:, 3], v.colors[:, 3])  # three components keep the opacity
    assert torch.equal(E.recolor(v, (0.2, 0.3, 0.4, 0.5)).colors,
                       torch.tensor([0.2, 0.3, 0.4, 0.5]).expand(6, 4))  # fmt: skip
    per = torch.rand(6, 3)
    assert torch.equal(E.recolor(v, per).colors[:, :3], per)
    some = E.recolor(v, "navy", strokes=[1, 4])
    assert torch.equal(some.colors[[0, 2, 3, 5]], v.colors[[0, 2, 3, 5]])
    assert some.colors[1, :3].tolist() == pytest.approx([0.0, 0.0, 128 / 255])
    assert torch.equal(v.colors, moving_video(T=2).colors)  # the input is not modified


def test_scale_widths_changes_only_widths():
    v = moving_video(T=2)
    s = E.scale_widths(v, 1.5)
    assert torch.equal(s.widths, v.widths * 1.5)
    assert torch.equal(s.points, v.points) and torch.equal(s.colors, v.colors)
    per = torch.linspace(0.5, 2.0, 6)
    assert torch.equal(E.scale_widths(v, per).widths, v.widths * per)


# ------------------------------------------------------------------------------------ fills


def test_closed_and_open_strokes():
    P = teardrop()
    arc = torch.tensor([[10.0, 50], [20, 10], [44, 10], [54, 50]], dtype=torch.float64)
    curl = torch.tensor([[20.0, 40], [60, 10], [4, 10], [44, 40]], dtype=torch.float64)
    gap = P.clone()
    gap[3, 0] += 3.0  # end points 3 px apart
    v = SketchVideo(torch.stack([P, arc, curl, gap])[None].float(), torch.full((1, 4), 2.0),
                    torch.tensor([[0.0, 0, 0, 1]] * 4), 64, 64, 12.0)  # fmt: skip
    assert E.closed_strokes(v).tolist() == [[True, False, True, False]]
    assert E.closed_strokes(v, loops=False).tolist() == [[True, False, False, False]]
    # The tolerance is in stroke widths: a 3-px gap closes at 1.5 widths of 2 px.
    assert E.closed_strokes(v, tolerance=1.5).tolist() == [[True, False, True, True]]
    assert E.fill_closed(v, "red").meta["fills"]["strokes"] == [0, 2]


def test_filled_teardrop_interior_resvg_and_area():
    P = teardrop()
    v = one_stroke_video(P, width=2.0)
    f = E.fill_closed(v, (1.0, 0.5, 0.0))
    assert E.get_fills(f) == E.Fills((0,), ((1.0, 0.5, 0.0, 1.0),), "evenodd")
    img = E.render(f)[0]
    # Deep inside: exactly the fill colour; far outside: the background.
    assert torch.equal(img[:, 30, 32], torch.tensor([1.0, 0.5, 0.0]))
    assert torch.equal(img[:, 5, 5], torch.ones(3))
    ref = resvg(E.frame_svg_string(f, 0))
    assert np.abs(hwc(img) - ref).mean() < 0.02
    orange = np.abs(ref - [1.0, 0.5, 0.0]).max(-1) < 0.1
    ours_orange = np.abs(hwc(img) - [1.0, 0.5, 0.0]).max(-1) < 0.1
    assert (orange & ours_orange).sum() / (orange | ours_orange).sum() > 0.95
    # The coverage integrates to the region's area (Green's theorem on the polynomials).
    area = green_area(P)
    assert area > 200  # about a 16-px disc
    cov = E.fill_coverage(P, height=64, width=64)
    assert float(cov.sum()) == pytest.approx(area, rel=0.005)


def test_open_stroke_is_not_filled():
    arc = torch.tensor([[10.0, 50], [20, 10], [44, 10], [54, 50]], dtype=torch.float64)
    v = one_stroke_video(arc)
    f = E.fill_closed(v, "red")
    assert E.get_fills(f) is None and "fills" not in f.meta
    assert torch.equal(E.render(f), v.render())


@pytest.mark.parametrize("rule", ["evenodd", "nonzero"])
def test_self_intersecting_fill_agrees_with_resvg(rule):
    """A loop and a closed drop, both filled, under each fill rule, against resvg."""
    curl = torch.tensor([[20.0, 40], [60, 10], [4, 10], [44, 40]], dtype=torch.float64)
    P = torch.stack([curl, teardrop(32, 60, 8)])[None].float()
    v = SketchVideo(P, torch.full((1, 2), 1.5), torch.tensor([[0.0, 0, 0, 1], [0.2, 0.2, 0.8, 0.7]]),
                    64, 64, 12.0)  # fmt: skip
    f = E.fill_closed(v, torch.tensor([[0.1, 0.7, 0.3, 0.8], [0.9, 0.2, 0.1, 1.0]]), rule=rule)
    assert E.get_fills(f).strokes == (0, 1)
    ours, ref = hwc(E.render(f)[0]), resvg(E.frame_svg_string(f, 0))
    assert np.abs(ours - ref).mean() < 0.02
    assert ET.fromstring(E.frame_svg_string(f, 0)).find(NS + "path").get("fill-rule") == rule


def test_fills_are_stored_losslessly_and_exported(tmp_path):
    v = moving_video(T=3, N=3)
    P = teardrop(32, 40, 10).float().expand(3, 1, 4, 2)
    v = SketchVideo(torch.cat([v.points, P], 1), torch.cat([v.widths, torch.full((3, 1), 2.0)], 1),
                    torch.cat([v.colors, torch.tensor([[0.0, 0, 0, 1]])]), 48, 64, 10.0)  # fmt: skip
    f = E.fill_closed(v, (0.3, 0.6, 0.9, 0.75), loops=False)
    assert f.meta["fills"] == {"strokes": [3], "colors": [[0.3, 0.6, 0.9, 0.75]], "rule": "evenodd"}
    for suffix in (".npz", ".json"):
        back = SketchVideo.load(f.save(tmp_path / f"v{suffix}"))
        assert E.get_fills(back) == E.get_fills(f)
        assert torch.equal(E.render(back), E.render(f))
    # Static SVGs: fill on the filled path, strokes still load back exactly.
    files = E.frame_svgs(f, tmp_path / "svg")
    r = load_svg(files[2])
    assert torch.equal(r.points, f.points[2]) and torch.equal(r.widths, f.widths[2])
    el = ET.parse(files[2]).getroot().findall(NS + "path")
    assert [p.get("fill") for p in el] == ["none"] * 3 + ["rgb(30%,60%,90%)"]
    assert el[3].get("fill-opacity") == "0.75" and el[3].get("fill-rule") == "evenodd"
    # The animated SVG carries the same static fill attributes.
    anim = ET.fromstring(E.animated_svg_string(f)).findall(NS + "path")
    for a, b in zip(anim, el, strict=True):
        assert (a.get("fill"), a.get("fill-opacity"), a.get("fill-rule")) == (
            b.get("fill"), b.get("fill-opacity"), b.get("fill-rule"))  # fmt: skip
    # Fill painted before its stroke and after earlier strokes: resvg agrees on every frame.
    ours = E.render(f)
    for t in range(3):
        assert np.abs(hwc(ours[t]) - resvg(E.frame_svg_string(f, t))).mean() < 0.02


def test_fill_decided_per_stroke_over_frames():
    P = teardrop().float()
    open_ = P.clone()
    open_[3, 0] += 10.0
    v = SketchVideo(torch.stack([P, P, open_])[:, None], torch.full((3, 1), 2.0),
                    torch.tensor([[0.0, 0, 0, 1]]), 64, 64, 12.0)  # fmt: skip
    assert E.get_fills(E.fill_closed(v, "red")) is not None  # closed in 2 of 3 frames
    assert E.get_fills(E.fill_closed(v, "red", min_fraction=1.0)) is None


# ------------------------------------------------------------------------------ export_all


def test_export_all_writes_everything(tmp_path):
    v = E.fill_closed(moving_video(T=3, N=3), "orange")
    clip = torch.rand(3, 3, 48, 64)
    out = E.export_all(v, tmp_path / "out", clip=clip, progress=False)
    assert list(out) == ["npz", "svg", "lottie", "svg_frames", "png", "mp4", "webm", "gif", "input_mp4",
                         "input_webm", "input_gif", "overlay_mp4", "overlay_webm", "overlay_gif",
                         "preview", "html"]  # fmt: skip
    for key, p in out.items():
        assert p.exists(), key
    assert (
        len(list(out["png"].glob("*.png"))) == 3 and len(list(out["svg_frames"].glob("*.svg"))) == 3
    )
    assert json.loads(json.dumps(SketchVideo.load(out["npz"]).meta)) == v.meta
    page = _parse_page(out["html"])
    # The videos: H.264 first (with the video extra), the WebM as the alternative.
    mp4 = ["input.mp4", "overlay.mp4"] if mp4_codec(out["mp4"]).startswith("avc1") else []
    assert sorted(page.sources) == sorted(mp4 + ["input.webm", "overlay.webm"])
    # The page links every output, each to a file or folder that exists.
    top = {h.split("/")[0] for h in page.hrefs}
    assert top == {p.relative_to(tmp_path / "out").parts[0] for p in out.values()} - {"index.html"}
    for href in page.hrefs:
        assert (out["html"].parent / href).exists(), href
    assert not list((tmp_path / "out").glob(".*tmp*"))


def test_export_all_format_selection(tmp_path):
    v = moving_video(T=2, N=2)
    out = E.export_all(v, tmp_path, formats="gif,html", clip=torch.rand(2, 3, 48, 64),
                       progress=False)  # fmt: skip
    assert set(out) == {"svg", "gif", "input_gif", "overlay_gif", "html"}  # html pulls in svg
    assert 'src="input.gif"' in out["html"].read_text()
    out = E.export_all(v, tmp_path / "b", formats=["png"], scale=2.0, progress=False)
    assert set(out) == {"png"}
    with pytest.raises(ValueError, match="formats: unknown"):
        E.export_all(v, tmp_path, formats=["svg", "avi"], progress=False)


def test_html_page(tmp_path):
    v = moving_video(T=2, N=2)
    E.animated_svg(v, tmp_path / "sketch.svg")
    E.write_gif(v, tmp_path / "media" / "in.gif")
    page = E.html_page(tmp_path, original="media/in.gif", inline_svg=True, title="A & B")
    text = page.read_text()
    assert 'src="media/in.gif"' in text and "<svg" in text and "A &amp; B" in text
    with pytest.raises(FileNotFoundError, match="overlay: file not found"):
        E.html_page(tmp_path, overlay="missing.webm")


class _Page(HTMLParser):
    """What a page holds: elements by id, <source>/<img>/<video> src, <a> href, scripts."""

    def __init__(self, text: str):
        super().__init__()
        self.ids, self.sources, self.types, self.images, self.hrefs = {}, [], {}, [], []
        self.tags, self.scripts, self.external, self.videos = [], [], [], []
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.append(tag)
        if "id" in a:
            self.ids[a["id"]] = (tag, a)
        if tag == "source":
            self.sources.append(a["src"])
            self.types[a["src"]] = a.get("type")
        elif tag == "video":
            self.videos.append(a)
        elif tag == "img":
            self.images.append(a["src"])
        elif tag == "a":
            self.hrefs.append(a["href"])
        if tag in ("script", "link", "img", "video", "source", "iframe") and (
            "://" in a.get("src", "") + a.get("href", "") or (tag == "script" and "src" in a)
        ):
            self.external.append((tag, a))

    def handle_data(self, data):
        if self.tags and self.tags[-1] == "script":
            self.scripts.append(data)


def _parse_page(path) -> _Page:
    return _Page(path.read_text(encoding="utf-8"))


def test_viewer_page_structure(tmp_path):
    """The page export_all writes is the viewer: controls, timing and counts of the video, the
    sketch inline with its animation, videos the page's clock drives, no external resource,
    and a link to every output (folders included), each resolving to what exists."""
    v = E.fill_closed(moving_video(T=4, N=3), "orange")
    clip = torch.rand(4, 3, 48, 64)
    out = E.export_all(v, tmp_path, clip=clip, progress=False)
    (tmp_path / "atlas").mkdir()  # atlas outputs (the CLI writes them before export_all)
    (tmp_path / "atlas" / "reconstruction.mp4").write_bytes(out["mp4"].read_bytes())
    (tmp_path / "atlas.pt").write_bytes(b"weights")
    html = E.html_page(tmp_path, original=["input.mp4", "input.webm"], video=v)
    page = _parse_page(html)
    tag, main = page.ids["vs-viewer"]
    assert (main["data-frames"], main["data-fps"], main["data-strokes"]) == ("4", "10.0", "3")
    for control in ("vs-prev", "vs-play", "vs-next"):
        assert page.ids[control][0] == "button"
    tag, slider = page.ids["vs-slider"]
    assert (tag, slider["type"], slider["min"], slider["max"]) == ("input", "range", "0", "3")
    text = html.read_text()
    assert "frame 0 / 4" in text and "3 strokes" in text and "10 fps" in text
    assert text.count("<svg") == 1 and text.count('attributeName="d"') == 3  # the sketch, inline
    assert "window.vecsketchViewer" in "".join(page.scripts)
    assert "pauseAnimations" in "".join(page.scripts)
    assert page.external == [] and "http" not in "".join(page.scripts)
    assert all("autoplay" not in a and "loop" not in a for a in page.videos)  # the clock drives
    # Every output is linked; folders get a link each and (when small) links to their files.
    linked = set(page.hrefs)
    for entry in tmp_path.iterdir():
        if entry.name != "index.html":
            assert (entry.name + "/" if entry.is_dir() else entry.name) in linked, entry.name
    assert {"svg/frame_00000.svg", "png/frame_00003.png", "atlas/reconstruction.mp4"} <= linked
    for ref in page.hrefs + page.sources:
        assert (tmp_path / ref).exists(), ref
    # An MP4's type names its real codec (so a browser skips an mp4v file).
    assert page.types["input.mp4"] == f'video/mp4; codecs="{mp4_codec(out["input_mp4"])}"'
    assert page.types["input.webm"] == "video/webm"


def test_viewer_timing_from_our_svg_and_plain_page_without_it(tmp_path):
    v = moving_video(T=5, N=2, fps=12.5)
    E.animated_svg(v, tmp_path / "sketch.svg")
    page = _parse_page(E.html_page(tmp_path))  # timing read from the animated SVG
    main = page.ids["vs-viewer"][1]
    assert (main["data-frames"], float(main["data-fps"]), main["data-strokes"]) == ("5", 12.5, "2")
    # Without timing (a movie as the sketch, no video=): no controls, the videos autoplay.
    E.write_webm(v, tmp_path / "s.webm")
    plain = _parse_page(E.html_page(tmp_path, sketch="s.webm", filename="plain.html"))
    assert "vs-slider" not in plain.ids and not plain.scripts
    assert "autoplay" in plain.videos[0] and "loop" in plain.videos[0]
    # An <img> sketch keeps its own clock, and the caption says so.
    text = E.html_page(tmp_path, inline_svg=False, filename="img.html").read_text()
    assert '<img src="sketch.svg"' in text and "plays on its own clock" in text


def test_html_page_checks_its_arguments(tmp_path):
    v = moving_video(T=2, N=2)
    E.animated_svg(v, tmp_path / "sketch.svg")
    E.write_gif(v, tmp_path / "a.gif")
    E.write_webm(v, tmp_path / "a.webm")
    with pytest.raises(TypeError, match="original must be a file name or a non-empty list"):
        E.html_page(tmp_path, original=[])
    with pytest.raises(ValueError, match="original: several files must all be videos"):
        E.html_page(tmp_path, original=["a.webm", "a.gif"])
    with pytest.raises(FileNotFoundError, match=r"overlay\[1\]: file not found"):
        E.html_page(tmp_path, overlay=["a.webm", "b.webm"])
    with pytest.raises(TypeError, match="inline_svg must be True, False or None"):
        E.html_page(tmp_path, inline_svg="yes")
    with pytest.raises(TypeError, match="video must be a vecsketch.SketchVideo"):
        E.html_page(tmp_path, video="sketch.npz")


# ------------------------------------------------------------------------------ MP4 codecs


def _ffmpeg_stream_line(path) -> str:
    """The video stream line of ``ffmpeg -i`` (the bundled binary): an independent reader."""
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    proc = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(path)],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    lines = [ln for ln in proc.stderr.splitlines() if "Video:" in ln]
    assert len(lines) == 1, proc.stderr
    return lines[0]


@pytest.mark.parametrize("size", [(48, 64), (47, 63)])
def test_mp4_is_h264_with_the_video_extra(tmp_path, size):
    pytest.importorskip("imageio_ffmpeg")
    cv2 = pytest.importorskip("cv2")
    H, W = size
    v = moving_video(T=5, H=H, W=W, fps=12.0)
    f = E.write_mp4(v, tmp_path / "s.mp4")
    line = _ffmpeg_stream_line(f)
    assert "Video: h264" in line and "yuv420p" in line and f"{W + W % 2}x{H + H % 2}" in line
    assert "12 fps" in line
    codec = mp4_codec(f)
    assert codec.startswith("avc1.") and len(codec) == 11  # avc1.PPCCLL
    assert codec[5:7] == "64"  # profile_idc 100: High, as ffmpeg says
    assert "(High)" in line
    cap = cv2.VideoCapture(str(f))
    assert int(cap.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little") in (b"h264", b"avc1")
    cap.release()
    data = f.read_bytes()
    assert data.index(b"moov") < data.index(b"mdat")  # +faststart: the index comes first


def test_mp4_without_the_extra_is_mp4v_and_says_so_once(tmp_path, monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import fails as if not installed
    monkeypatch.setitem(previews._state, "told_mp4v", False)
    frames = torch.rand(3, 3, 16, 20)
    with caplog.at_level(logging.WARNING, logger="vecsketch"):
        a = E.write_mp4(frames, tmp_path / "a.mp4", fps=5)
        b = E.write_mp4(frames, tmp_path / "b.mp4", fps=5)
    told = [r for r in caplog.records if "vecsketch[video]" in r.getMessage()]
    assert len(told) == 1 and "MPEG-4 Part 2" in told[0].getMessage()
    assert mp4_codec(a) == mp4_codec(b) == "mp4v"
    with pytest.raises(ImportError, match=r"pip install 'vecsketch\[video\]'"):
        E.write_mp4(frames, tmp_path / "c.mp4", fps=5, codec="h264")
    assert not (tmp_path / "c.mp4").exists()
    monkeypatch.undo()
    if importlib.util.find_spec("imageio_ffmpeg") is not None:
        assert "mpeg4" in _ffmpeg_stream_line(E.write_mp4(frames, tmp_path / "d.mp4", fps=5,
                                                          codec="mp4v"))  # fmt: skip


def test_mp4_writer_errors(tmp_path, monkeypatch):
    frames = torch.rand(2, 3, 16, 20)
    with pytest.raises(ValueError, match="codec must be one of auto, h264, mp4v, got 'x264'"):
        E.write_mp4(frames, tmp_path / "a.mp4", fps=5, codec="x264")
    # An encoder that fails: a clear error with its exit code; nothing left behind.
    monkeypatch.setattr(previews, "_ffmpeg_exe", lambda: shutil.which("false"))
    with pytest.raises(
        RuntimeError, match=r"ffmpeg \(.*false\) failed to write H.264 to .*a\.mp4 \(exit 1\)"
    ):
        E.write_mp4(frames, tmp_path / "a.mp4", fps=5)
    assert list(tmp_path.iterdir()) == []


def test_mp4_codec_reads_the_sample_description(tmp_path):
    v = moving_video(T=2)
    E.write_gif(v, tmp_path / "a.gif")
    assert mp4_codec(tmp_path / "a.gif") is None  # not an MP4
    E.write_mp4(v, tmp_path / "m.mp4", codec="mp4v")  # OpenCV: moov after mdat
    assert mp4_codec(tmp_path / "m.mp4") == "mp4v"
    data = (tmp_path / "m.mp4").read_bytes()
    (tmp_path / "cut.mp4").write_bytes(data[: len(data) // 2])  # truncated: no moov
    assert mp4_codec(tmp_path / "cut.mp4") is None
    with pytest.raises(FileNotFoundError):
        mp4_codec(tmp_path / "missing.mp4")


# ------------------------------------------------------------------------------ bad input


@pytest.mark.parametrize(
    "call, err, match",
    [
        (lambda v: E.recolor(v, (1.0, 0.0)), ValueError, "color must have shape"),
        (lambda v: E.recolor(v, "#12345"), ValueError, "color must be '#rgb'"),
        (lambda v: E.recolor(v, (2.0, 0.0, 0.0)), ValueError, r"color must lie in \[0.0, 1.0\]"),
        (lambda v: E.recolor(v, "red", strokes=[9]), ValueError, "strokes must be indices"),
        (lambda v: E.scale_widths(v, -1.0), ValueError, "factor must be a finite float >= 0"),
        (
            lambda v: E.scale_widths(v, torch.ones(5)),
            ValueError,
            "factor must be a float or have shape",
        ),
        (lambda v: E.resize(v, height=0), ValueError, "height must be >= 1"),
        (lambda v: E.resize(v, scale=-2.0), ValueError, "scale must be a finite float > 0"),
        (lambda v: E.resize(v, 10, scale=2.0), ValueError, "either scale or height/width"),
        (lambda v: E.resize(v), ValueError, "needs height, width or scale"),
        (lambda v: E.fill_closed(v, "red", tolerance=-1.0), ValueError, "tolerance must be"),
        (lambda v: E.fill_closed(v, "red", rule="winding"), ValueError, "rule must be one of"),
        (lambda v: E.fill_closed(v, "red", min_fraction=0.0), ValueError, "min_fraction must be"),
        (
            lambda v: E.on_background(v, torch.rand(3, 10, 10)),
            ValueError,
            "background must have shape",
        ),
        (
            lambda v: E.on_background(v, torch.rand(3, 48, 64) * 2),
            ValueError,
            "background must lie in",
        ),
        (
            lambda v: E.overlay_frames(v, torch.rand(3, 48, 64)),
            ValueError,
            "clip_frames must have shape",
        ),
        (
            lambda v: E.overlay_frames(v, torch.rand(2, 3, 48, 64), opacity=2.0),
            ValueError,
            "opacity must",
        ),
        (lambda v: E.animated_svg_string(v, scale=0), ValueError, "scale must be a float > 0"),
        (lambda v: E.render(v, frames=[7]), ValueError, r"frames must be indices in \[0, 2\)"),
        (lambda v: E.frame_svg_string(v, 5), IndexError, r"t must be in \[0, 2\)"),
        (
            lambda v: E.animated_svg_string("video.npz"),
            TypeError,
            "video must be a vecsketch.SketchVideo",
        ),
        (lambda v: E.recolor(None, "red"), TypeError, "video must be a vecsketch.SketchVideo"),
    ],
)
def test_bad_input_names_the_argument(call, err, match):
    with pytest.raises(err, match=match):
        call(moving_video(T=2, N=3))


def test_malformed_fills_meta_is_a_clear_error():
    v = moving_video(T=2, N=3)
    v.meta["fills"] = {"strokes": [5], "colors": [[1, 0, 0, 1]]}
    with pytest.raises(ValueError, match=r"video.meta\['fills'\] names strokes \[5\]"):
        E.render(v)
    v.meta["fills"] = [1, 2]
    with pytest.raises(ValueError, match=r"video.meta\['fills'\] must be a dict"):
        E.get_fills(v)


def test_save_svg_is_what_frame_svgs_uses(tmp_path):
    """Without fills a per-frame file is byte-identical to save_svg's."""
    v = moving_video(T=1, N=3)
    (f,) = E.frame_svgs(v, tmp_path / "a", background="white")
    g = save_svg(tmp_path / "b.svg", *v.frame(0), height=48, width=64, background="white")
    assert f.read_bytes() == g.read_bytes()


def test_contact_sheet_places_input_sketch_and_overlay():
    v = moving_video(T=5, N=3)
    clip = torch.rand(5, 3, v.height, v.width)
    sheet = E.contact_sheet(v, clip, frames=3, gap=2)
    H, W = v.height, v.width
    assert sheet.shape == (3, 3 * H + 4, 3 * W + 4)
    sketch = E.render(v, [0, 2, 4])
    over = E.overlay_frames(v, clip)
    for r, t in enumerate([0, 2, 4]):
        y = r * (H + 2)
        assert torch.equal(sheet[:, y : y + H, :W], clip[t])
        assert torch.allclose(sheet[:, y : y + H, W + 2 : 2 * W + 2], sketch[r])
        assert torch.allclose(sheet[:, y : y + H, 2 * W + 4 :], over[t], atol=1e-6)
    assert torch.all(sheet[:, H : H + 2] == 1)  # white gaps
    only = E.contact_sheet(v, frames=[1])
    assert torch.allclose(only, E.render(v, [1])[0])
    with pytest.raises(ValueError, match="frames must be indices"):
        E.contact_sheet(v, frames=[7])
    # indices as render takes them: -1 is the last frame
    assert torch.equal(E.contact_sheet(v, clip, frames=[-1]), E.contact_sheet(v, clip, frames=[4]))
    with pytest.raises(ValueError, match="at least one frame"):
        E.contact_sheet(v, frames=[])
    with pytest.raises(ValueError, match="clip_frames must have shape"):
        E.contact_sheet(v, torch.rand(5, 3, 8, 8))


def test_load_svg_reads_back_the_fills_of_frame_svgs(tmp_path):
    from vecsketch.svg import load_svg

    v = E.fill_closed(
        moving_video(T=2, N=3), [0.2, 0.4, 0.6, 0.5], min_fraction=1e-9, tolerance=1e9
    )
    fills = E.get_fills(v)
    assert fills is not None and len(fills) == 3
    E.frame_svgs(v, tmp_path)
    s = load_svg(tmp_path / "frame_00001.svg", dtype=torch.float64)
    assert s.fill_rule == fills.rule
    torch.testing.assert_close(
        s.fills, torch.tensor(fills.colors, dtype=torch.float64), atol=1e-6, rtol=0
    )
    torch.testing.assert_close(s.points, v.points[1].double(), atol=1e-6, rtol=0)
    unfilled = moving_video(T=1, N=2)
    E.frame_svgs(unfilled, tmp_path / "b")
    assert load_svg(tmp_path / "b" / "frame_00000.svg").fills.abs().sum() == 0

"""vecsketch.export.lottie: the Lottie JSON against the format and against an independent player.

Truth used here: the fields the Lottie schema requires and the players read (animation, shape
layer, group/path/stroke/transform, keyframes), the video's own tensors (the cubic rebuilt from
vertices and tangents), and rlottie (Samsung's C++ player, through ``rlottie-python``) rendering
every frame, compared with our rasterizer.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from test_export import moving_video
from vecsketch import SketchVideo
from vecsketch import export as E
from vecsketch.export.demo import demo_sketch
from vecsketch.export.lottie import HIDDEN_WIDTH, lottie_dict

#: Required by the Lottie schema (lottie.github.io/lottie-spec): the animation, a shape layer.
ANIMATION_FIELDS = {"v", "fr", "ip", "op", "w", "h", "layers"}
LAYER_FIELDS = {"ty", "ks", "ip", "op", "st", "shapes"}
TRANSFORM_FIELDS = {"a", "p", "s", "r", "o"}


def items_of(layer: dict) -> dict:
    (group,) = layer["shapes"]
    assert group["ty"] == "gr"
    return {it["ty"]: it for it in group["it"]}


def values(prop: dict, T: int) -> list:
    """The value a property holds in each of T frames (hold keyframes, or one static value)."""
    if prop["a"] == 0:
        return [prop["k"]] * T
    keys = prop["k"]
    assert [k["t"] for k in keys] == list(range(T)) and all(k["h"] == 1 for k in keys)
    return [k["s"][0] for k in keys]


def cubic(shape: dict) -> list[list[float]]:
    """The four control points of a one-segment open Lottie path."""
    (x0, y0), (x3, y3) = shape["v"]
    assert not shape["c"] and shape["i"][0] == [0.0, 0.0] and shape["o"][1] == [0.0, 0.0]
    (ox, oy), (ix, iy) = shape["o"][0], shape["i"][1]
    return [[x0, y0], [x0 + ox, y0 + oy], [x3 + ix, y3 + iy], [x3, y3]]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_lottie_fields_players_read_and_exact_values(tmp_path, dtype):
    v = moving_video(T=5, N=6, dtype=dtype, fps=10.0)
    path = E.export_lottie(v, tmp_path / "a.json")
    doc = json.loads(path.read_text())
    assert ANIMATION_FIELDS <= doc.keys()
    assert isinstance(doc["v"], str)
    assert (doc["fr"], doc["ip"], doc["op"], doc["w"], doc["h"]) == (10.0, 0, 5, 64, 48)
    layers = doc["layers"]
    assert len(layers) == v.num_strokes
    # The first layer is painted on top: strokes in reverse index order.
    assert [layer["nm"] for layer in layers] == [f"stroke {n}" for n in reversed(range(6))]
    assert len({layer["ind"] for layer in layers}) == 6
    pts = v.points.double().tolist()
    for layer in layers:
        n = int(layer["nm"].split()[1])
        assert LAYER_FIELDS <= layer.keys() and layer["ty"] == 4
        assert (layer["ip"], layer["op"], layer["st"]) == (0, 5, 0)
        assert TRANSFORM_FIELDS <= layer["ks"].keys()
        items = items_of(layer)
        assert {"sh", "st", "tr"} <= items.keys()
        assert TRANSFORM_FIELDS <= items["tr"].keys()
        st = items["st"]
        assert {"c", "o", "w", "lc", "lj"} <= st.keys() and (st["lc"], st["lj"]) == (2, 2)
        shapes = values(items["sh"]["ks"], 5)
        for t in range(5):  # the cubic of every frame: end points exact, tangents to rounding
            assert shapes[t]["v"] == [pts[t][n][0], pts[t][n][3]]
            np.testing.assert_allclose(cubic(shapes[t]), pts[t][n], rtol=0, atol=1e-12)
        assert values(st["w"], 5) == v.widths[:, n].double().tolist()
        r, g, b, a = v.colors[n].double().tolist()
        assert values(st["c"], 5) == [[r, g, b, 1.0]] * 5
        assert values(st["o"], 5) == pytest.approx([100 * a] * 5)


def test_constant_properties_are_static_and_zero_width_is_hidden():
    T = 4
    P = torch.tensor([[[4.0, 4.0], [10.0, 2.0], [20.0, 20.0], [28.0, 10.0]]]).repeat(T, 2, 1, 1)
    P[:, 1] += 2.0
    widths = torch.tensor([[2.0, 3.0], [2.0, 1.0], [2.0, 0.0], [2.0, 0.5 * HIDDEN_WIDTH]])
    v = SketchVideo(P, widths, torch.tensor([[0.0, 0, 0, 1], [1.0, 0, 0, 0.5]]), 32, 32, 8.0)
    top, bottom = lottie_dict(v)["layers"]  # stroke 1, stroke 0
    still = items_of(bottom)
    assert still["sh"]["ks"]["a"] == 0 and still["st"]["w"] == {"a": 0, "k": 2.0}
    assert still["st"]["o"] == {"a": 0, "k": 100.0}
    fading = items_of(top)["st"]
    assert values(fading["w"], T) == widths[:, 1].double().tolist()
    assert values(fading["o"], T) == [50.0, 50.0, 0.0, 0.0]


def test_fills_become_a_fill_under_the_stroke():
    from vecsketch.data import synthetic_clip

    v = E.fill_closed(demo_sketch(synthetic_clip(frames=3, size=32)), "#ff8000")
    fills = E.get_fills(v)
    layers = {int(la["nm"].split()[1]): la for la in lottie_dict(v)["layers"]}
    for n, layer in layers.items():
        group = layer["shapes"][0]["it"]
        kinds = [it["ty"] for it in group]
        if n in fills.strokes:
            assert kinds == ["sh", "st", "fl", "tr"]  # listed first = painted on top
            fl = group[2]
            assert fl["c"]["k"][:3] == pytest.approx([1.0, 128 / 255, 0.0])
            assert fl["r"] == (2 if fills.rule == "evenodd" else 1)
        else:
            assert kinds == ["sh", "st", "tr"]


def test_export_lottie_rejects_what_is_not_a_video(tmp_path):
    with pytest.raises(TypeError, match="video must be a vecsketch.SketchVideo"):
        E.export_lottie({"points": 1}, tmp_path / "x.json")
    with pytest.raises(TypeError, match="indent"):
        E.export_lottie(moving_video(T=2), tmp_path / "x.json", indent="2")
    with pytest.raises(ValueError, match="fps must be a finite number"):
        moving_video(T=2, fps=float("inf"))  # refused when the video is made
    video = moving_video(T=2)
    video.fps = float("inf")  # set afterwards: the exporter checks again
    with pytest.raises(ValueError, match="fps must be finite"):
        E.export_lottie(video, tmp_path / "x.json")
    assert not (tmp_path / "x.json").exists()


def test_export_all_writes_sketch_json(tmp_path):
    v = moving_video(T=3)
    out = E.export_all(v, tmp_path, formats="npz,lottie", progress=False)
    assert list(out) == ["npz", "lottie"] and out["lottie"] == tmp_path / "sketch.json"
    assert json.loads(out["lottie"].read_text()) == json.loads(json.dumps(lottie_dict(v)))
    streamed = E.export_streamed(v, tmp_path / "s", formats=["lottie"], progress=False)
    assert streamed["lottie"].read_text() == out["lottie"].read_text()


# ------------------------------------------------------------------------------ rlottie


def rlottie_frames(video: SketchVideo, scale: int) -> np.ndarray:
    """Every frame played by rlottie at ``scale`` x the canvas, over white: (T, H, W, 3)."""
    rl = pytest.importorskip("rlottie_python", reason="rlottie-python (test extra) not installed")
    anim = rl.LottieAnimation.from_data(json.dumps(lottie_dict(video)))
    H, W = video.height * scale, video.width * scale
    out = []
    for t in range(video.num_frames):
        rgba = np.asarray(anim.render_pillow_frame(frame_num=t, width=W, height=H), np.float64)
        rgba /= 255.0
        out.append(rgba[..., :3] + (1.0 - rgba[..., 3:]))  # rlottie's pixels are premultiplied
    return np.stack(out)


# Measured (rlottie-python 1.3.8, the two videos below): mean absolute difference per frame up
# to 0.0094 at 1x and 0.0025 at 4x; the two renderers' antialiasing differs on the edges of
# 1-3 px strokes, which weigh less at 4x. The bounds leave ~60% headroom; each frame must also
# match ours 4x better than our next frame does (measured 10x), so a frame off by one fails.
BOUNDS = {1: 0.015, 4: 0.004}


@pytest.mark.parametrize("scale", [1, 4])
@pytest.mark.parametrize("which", ["moving", "demo"])
def test_rlottie_plays_every_frame_as_we_render_it(which, scale):
    from vecsketch.data import synthetic_clip

    v = (
        moving_video(T=5, N=6)
        if which == "moving"
        else demo_sketch(synthetic_clip(frames=6, size=64))
    )
    theirs = rlottie_frames(v, scale)
    ours = E.render(v, scale=scale).permute(0, 2, 3, 1).double().numpy()
    mad = np.abs(theirs - ours).mean(axis=(1, 2, 3))
    assert (mad < BOUNDS[scale]).all(), mad
    neighbours = np.abs(theirs[1:] - ours[:-1]).mean(axis=(1, 2, 3))
    assert (neighbours > 4 * mad[1:]).all(), (neighbours, mad)  # frame t is frame t


def test_rlottie_hides_a_stroke_faded_to_zero_width():
    P = torch.tensor([[[4.0, 16.0], [12.0, 4.0], [20.0, 28.0], [28.0, 16.0]]]).repeat(2, 1, 1, 1)
    v = SketchVideo(P, torch.tensor([[3.0], [0.0]]), torch.tensor([[0.0, 0, 0, 1]]), 32, 32, 4.0)
    theirs = rlottie_frames(v, 1)
    assert (1 - theirs[0]).mean() > 0.02  # frame 0 has ink
    assert np.abs(theirs[1] - 1.0).max() == 0.0  # frame 1 is blank, as our render is
    assert float((1 - E.render(v, [1])).abs().max()) == 0.0


def test_cli_apply_writes_the_lottie_of_the_edited_sketch(tmp_path, capsys):
    from vecsketch.cli import main

    v = moving_video(T=3, N=2)
    v.save(tmp_path / "in.npz")
    out, extra = tmp_path / "out", tmp_path / "extra" / "anim.json"
    rc = main(["apply", str(tmp_path / "in.npz"), "--out", str(out), "--scale", "2",
               "--lottie", str(extra)])  # fmt: skip
    assert rc == 0
    doc = json.loads(extra.read_text())
    assert (doc["w"], doc["h"], doc["op"]) == (128, 96, 3)  # the applications applied
    assert json.loads((out / "sketch.json").read_text()) == doc
    assert str(extra) in capsys.readouterr().out

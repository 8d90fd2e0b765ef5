"""SVG out and back, and agreement with an independent SVG renderer (resvg)."""

import io
import re

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from vecsketch import load_svg, render_strokes, save_svg
from vecsketch.svg import SvgStrokes, svg_string


def _scene(seed, n=12, size=96, dtype=torch.float32, short=True):
    g = torch.Generator().manual_seed(seed)
    start = torch.rand(n, 1, 2, generator=g) * size * 0.8 + size * 0.1
    spread = 0.08 if short else 0.3
    steps = (torch.rand(n, 3, 2, generator=g) * 2 - 1) * spread * size
    P = torch.cat([start, start + steps.cumsum(1)], 1)
    w = torch.rand(n, generator=g) * 3 + 1.0
    c = torch.rand(n, 4, generator=g)
    c[:, 3] = c[:, 3] * 0.5 + 0.5
    return P.to(dtype), w.to(dtype), c.to(dtype)


@given(st.integers(0, 10_000), st.sampled_from([torch.float32, torch.float64]))
def test_roundtrip_is_exact(tmp_path_factory, seed, dtype):
    P, w, c = _scene(seed, n=5, dtype=dtype)
    f = save_svg(tmp_path_factory.mktemp("svg") / "a.svg", P, w, c, height=96, width=80)
    r = load_svg(f, dtype=dtype)
    assert (r.height, r.width) == (96, 80)
    if dtype == torch.float32:  # 9 significant digits identify a float32 exactly
        assert torch.equal(r.points, P) and torch.equal(r.widths, w) and torch.equal(r.colors, c)
    else:  # 17 digits: exact for coordinates; colours pass through a percentage (1 ulp)
        assert torch.equal(r.points, P) and torch.equal(r.widths, w)
        torch.testing.assert_close(r.colors, c, atol=2e-16, rtol=0)


def test_default_black_and_float_width(tmp_path):
    P = torch.rand(3, 4, 2) * 20
    r = load_svg(save_svg(tmp_path / "b.svg", P, 2.5, height=20, width=20))
    assert torch.equal(r.colors, torch.tensor([[0.0, 0, 0, 1]] * 3)) and (r.widths == 2.5).all()


def test_written_file_is_plain_svg(tmp_path):
    P, w, c = _scene(1, n=2)
    text = (
        save_svg(tmp_path / "c.svg", P, w, c, height=96, width=96, background="white")
    ).read_text()
    assert text.count("<path") == 2 and 'stroke-linecap="round"' in text and 'fill="none"' in text
    assert 'viewBox="0,0,96,96"' in text and "<rect" in text


def test_reads_what_editors_write(tmp_path):
    f = tmp_path / "edited.svg"
    f.write_text(
        '<svg xmlns="http://www.w3.org/2000/svg" width="50px" height="40">'
        '<g style="stroke:#ff0000;stroke-width:2">'
        '<path d="m 1,2 c 1,1 2,2 3,3 L 10 10" style="stroke-opacity:0.5"/>'
        "</g>"
        '<path d="M0 0C1 1 2 2 3 3" stroke="rgb(0, 128, 255)" opacity="0.5" stroke-width="1.5"/>'
        '<path d="M0 0 L 5 5" stroke="none"/>'
        "</svg>"
    )
    r = load_svg(f, dtype=torch.float64)
    assert (r.height, r.width) == (40, 50) and r.points.shape == (3, 4, 2)
    torch.testing.assert_close(
        r.points[0], torch.tensor([[1.0, 2], [2, 3], [3, 4], [4, 5]], dtype=torch.float64)
    )
    torch.testing.assert_close(r.points[1, 3], torch.tensor([10.0, 10.0], dtype=torch.float64))
    torch.testing.assert_close(r.colors[0], torch.tensor([1.0, 0, 0, 0.5], dtype=torch.float64))
    torch.testing.assert_close(
        r.colors[2], torch.tensor([0.0, 128 / 255, 1.0, 0.5], dtype=torch.float64)
    )
    assert r.widths.tolist() == [2.0, 2.0, 1.5]


# ------------------------------------------------------------------ the named API (issue 2)


def test_load_svg_unpacks_as_the_five_tuple_of_issue_2(tmp_path):
    P, w, c = _scene(3, n=4)
    f = save_svg(tmp_path / "a.svg", P, w, c, height=96, width=80)
    p, wd, col, H, W = load_svg(f)
    assert torch.equal(p, P) and torch.equal(wd, w) and torch.equal(col, c)
    assert (H, W) == (96, 80) and isinstance(H, int) and isinstance(W, int)
    assert len(load_svg(f)) == 5


def test_load_svg_fields_by_name(tmp_path):
    P, w, c = _scene(4, n=3)
    r = load_svg(save_svg(tmp_path / "a.svg", P, w, c, height=40, width=50))
    assert isinstance(r, SvgStrokes) and isinstance(r, tuple)
    assert all(
        a is b for a, b in zip(r, (r.points, r.widths, r.colors, r.height, r.width), strict=True)
    )
    assert r.points.shape == (3, 4, 2) and r.widths.shape == (3,) and r.colors.shape == (3, 4)
    assert (r.height, r.width) == (40, 50)


def test_load_svg_fills_are_attributes_beside_the_tuple(tmp_path):
    f = tmp_path / "filled.svg"
    f.write_text(
        '<svg xmlns="http://www.w3.org/2000/svg" width="10" height="10">'
        '<path d="M 1 1 C 9 1 9 9 1 9" stroke="black" fill="#ff0000" fill-opacity="0.5" '
        'fill-rule="evenodd"/>'
        '<path d="M 1 1 L 5 5 L 9 1" stroke="black" fill="blue"/>'  # 2 strokes: fill dropped
        "</svg>"
    )
    r = load_svg(f, dtype=torch.float64)
    assert len(r) == 5 and r.points.shape == (3, 4, 2)
    expected = torch.tensor([[1.0, 0, 0, 0.5], [0, 0, 0, 0], [0, 0, 0, 0]], dtype=torch.float64)
    assert torch.equal(r.fills, expected) and r.fill_rule == "evenodd"
    moved = r._replace(width=20)
    assert moved.width == 20 and moved.fills is r.fills and moved.fill_rule == "evenodd"
    # The 7-argument form still builds one; without fills, nothing is filled.
    again = SvgStrokes(r.points, r.widths, r.colors, 10, 10, r.fills, "nonzero")
    assert again.fill_rule == "nonzero" and torch.equal(again.fills, r.fills)
    assert SvgStrokes(*r).fills.abs().sum() == 0


# ---------------------------------------------------------------------------- bad input


def _svg_file(tmp_path, body, head='width="64" height="48"'):
    f = tmp_path / "bad.svg"
    f.write_text(f'<svg xmlns="http://www.w3.org/2000/svg" {head}>{body}</svg>')
    return f


@pytest.mark.parametrize(
    "body, head, match",
    [
        # garbage in path data names the token and the path (it used to load 3 strokes)
        (
            '<path d="M 8 40 X 20 4 foo 30 30" stroke="black"/>',
            None,
            r"<path> #1: .*unexpected 'X'",
        ),
        (
            '<path id="s3" d="M 8 40 L 20 4 foo" stroke="black"/>',
            None,
            r"<path id=\"s3\">: .*'foo'",
        ),
        (
            '<path d="M 0 0 L 1 1"/><path d="M 0 0 C 1 1 2" stroke="black"/>',
            None,
            r"<path> #2: malformed path data",
        ),
        (
            '<path d="M 0 0 L 1 1" stroke="black"/>',
            'width="64" height="48" viewBox="0 0 64"',
            re.escape("viewBox must have 4 numbers (min-x min-y width height), got '0 0 64'"),
        ),
        (
            '<path d="M 0 0 L 1 1" stroke="black" stroke-width="thick"/>',
            None,
            r"stroke-width of <path> #1 must be a number with an optional unit .* got 'thick'",
        ),
        (
            '<path d="M 0 0 L 1 1" style="stroke:black;stroke-width:-2"/>',
            None,
            r"stroke-width of <path> #1 must be >= 0, got '-2'",
        ),
        ('<path d="M 0 0 L 1e999 1" stroke="black"/>', None, "number out of range: '1e999'"),
        ('<path d="M 0 0 L 1e39 1" stroke="black"/>', None, "beyond torch.float32's range"),
        (
            '<g transform="scale(1e300)"><path d="M 0 0 L 1e10 1" stroke="black"/></g>',
            None,
            "not finite",
        ),
        ('<path d="M 0 0 L 1 1" stroke="black" opacity="NaN"/>', None, "opacity of <path> #1"),
        (
            '<g style="opacity:nan"><path d="M 0 0 L 1 1" stroke="black"/></g>',
            None,
            "opacity of <g> #1",
        ),
        ('<path d="M 0 0 L 1 1" stroke="black" stroke-opacity="inf"/>', None, "stroke-opacity"),
        (
            '<path d="M0 0C1 1 2 2 3 3" stroke="hsl(0,0%,0%)"/>',
            None,
            "stroke of <path> #1 must be a CSS colour",
        ),
        ('<path d="M0 0C1 1 2 2 3 3" stroke="url(#gradient)"/>', None, "must be a CSS colour"),
        (
            '<g transform="rotate()"><path d="M0 0 L 1 1" stroke="black"/></g>',
            None,
            r"<g> #1: invalid transform 'rotate\(\)'",
        ),
        (
            '<path d="M0 0 L 1 1" stroke="black" transform="translate(1,2) bogus(3)"/>',
            None,
            "invalid transform 'bogus",
        ),
        ('<path d="M 0 0 L 1 1" stroke="black"/>', 'width="100%" height="48"', "needs a viewBox"),
        ('<path d="M 0 0 L 1 1" stroke="black"/>', 'width="0.4" height="48"', "at least 1 px"),
        ('<path d="M 0 0 L 1 1" stroke="black"/>', 'width="64em" height="48"', "the <svg> width"),
        ('<path d="M 0 0 L 1 1" stroke="black"/>', "", "needs width and height"),
        # what svgelements itself raises comes back as a ValueError naming the file
        (
            '<g id="a"><use xmlns:xlink="http://www.w3.org/1999/xlink" xlink:href="#a"/></g>',
            None,
            "not a readable SVG file .svgelements: RecursionError",
        ),
    ],
)
def test_bad_svg_is_one_clear_line(tmp_path, body, head, match):
    f = _svg_file(tmp_path, body, 'width="64" height="48"' if head is None else head)
    with pytest.raises(ValueError, match=match) as exc:
        load_svg(f)
    assert str(exc.value).startswith(f"{f}: ") and "\n" not in str(exc.value)


def test_float64_reads_what_float32_cannot_hold(tmp_path):
    f = _svg_file(tmp_path, '<path d="M 0 0 L 1e39 1" stroke="black"/>')
    assert load_svg(f, dtype=torch.float64).points[0, 3].tolist() == [1e39, 1.0]


# Pieces of SVG for the property below, mostly valid (with extreme numbers: large, tiny, beyond
# float32) and sometimes malformed: any file load_svg accepts must render.
_EXTREME = st.sampled_from(["1e30", "-1e30", "3e38", "1e39", "0", "-0", "1e-30", "1e999"])
_PLAIN = st.floats(-80, 80).map(lambda v: f"{v:.4g}")
# 1 in 20 extreme (hypothesis favours the first choice: plain numbers)
_NUMBER = st.sampled_from([_PLAIN] * 19 + [_EXTREME]).flatmap(lambda s: s)
_ARGS = {"M": 2, "L": 2, "H": 1, "V": 1, "C": 6, "S": 4, "Q": 4, "T": 2, "Z": 0}


def _segment(cmd: str):
    if cmd.upper() == "A":  # rx ry rotation large-arc sweep x y
        return st.tuples(_NUMBER, _NUMBER, _NUMBER, st.sampled_from("01"), st.sampled_from("01"),
                         _NUMBER, _NUMBER).map(lambda a: f"{cmd} {' '.join(a)}")  # fmt: skip
    return st.lists(_NUMBER, min_size=_ARGS[cmd.upper()], max_size=_ARGS[cmd.upper()]).map(
        lambda a: f"{cmd} {' '.join(a)}"
    )


_VALID_D = st.tuples(
    _segment("M"),
    st.lists(st.sampled_from("LCQAlcqaHhVvSsTtZzm").flatmap(_segment), min_size=1, max_size=5),
).map(lambda t: " ".join([t[0], *t[1]]))
_GARBAGE_D = st.lists(
    st.tuples(st.sampled_from("MLCQAZXm,"), st.lists(_NUMBER | st.just("x"), max_size=7)),
    min_size=1, max_size=4,
).map(lambda segs: " ".join(f"{c} {' '.join(n)}" for c, n in segs))  # fmt: skip
_D = st.sampled_from([_VALID_D] * 7 + [_GARBAGE_D]).flatmap(lambda s: s)  # 1 in 8 garbage
_ATTR = {  # mostly valid values, then bad ones
    "stroke": ["black", "#f00", "rgb(10%,20.5%,30%)", "currentColor", "transparent",
               "rgba(0,0,0,0.5)", "none", "url(#g)", "rgba(0,0,0,nan)", "#12345"],
    # Huge widths on long strokes are correct but slow to render (a tube of width 1e6 around a
    # curve 1e6 px long takes the kernels ~10 s): kept out of the random draws, which may also
    # scale the curve; the explicit examples below keep huge values on short strokes.
    "stroke-width": ["1", "0", "2mm", "10%", "1e3", "-1", "nan", "1e39", "thick"],
    "opacity": ["0.5", "1", "0", "50%", "2", "-1", "nan"],
    "stroke-opacity": ["0.5", "1e9", "-0", "25%", "inf"],
    "fill": ["none", "red", "#0f08", "bad"],
    "fill-rule": ["evenodd", "nonzero", "odd"],
    "transform": ["scale(2)", "rotate(30, 5, 5)", "matrix(1 0 0 1 1e38 0)", "scale(1e3)",
                  "scale(0)", "skewX(89.999)", "matrix(1e200 0 0 1 0 0)", "translate(nan)",
                  "bogus(1)"],
}  # fmt: skip
_ATTRS = st.dictionaries(st.sampled_from(sorted(_ATTR)), st.integers(0, 99), max_size=3).map(
    lambda d: " ".join(f'{k}="{_ATTR[k][i % len(_ATTR[k])]}"' for k, i in d.items())
)
_HEAD = st.sampled_from(
    ['width="24" height="16"', 'width="24" height="16" viewBox="-5 -5 48 32"', 'viewBox="0 0 24 16"',
     'width="6mm" height="4mm" viewBox="0 0 6 4"', 'width="100%" height="100%" viewBox="0 0 24 16"']
)  # fmt: skip


@settings(max_examples=80)
@given(
    _HEAD,
    st.lists(st.tuples(_D, _ATTRS), min_size=1, max_size=3),
    _ATTRS,
    st.sampled_from([torch.float32, torch.float64]),
)
# Files the hand-written reader accepted (or crashed on) and render_strokes then refused:
@example('width="24" height="16"', [("M 0 0 L 9 9", 'opacity="nan"')], "", torch.float32)
@example('width="24" height="16"', [("M 0 0 L 1e999 9", "")], "", torch.float32)
@example('width="24" height="16"', [("M 0 0 L 9 9", 'stroke-width="-1"')], "", torch.float64)
@example('width="24" height="16"', [("M 0 0 L 9 9", 'stroke-width="thick"')], "", torch.float32)
@example('width="24" height="16"', [("M 0 0 L 1e39 9", "")], "", torch.float32)
@example('width="24" height="16"', [("M 0 0 L 9 9", 'stroke-width="3e38"')], "", torch.float32)
@example('width="24" height="16"', [("M 0 0 L 9 9", 'stroke-width="1e30"')], "", torch.float64)
def test_what_load_svg_accepts_renders(tmp_path_factory, head, paths, group, dtype):
    body = "".join(f'<path d="{d}" {a}/>' for d, a in paths)
    f = _svg_file(
        tmp_path_factory.mktemp("prop"), f'<g stroke="black"><g {group}>{body}</g></g>', head
    )
    try:
        r = load_svg(f, dtype=dtype)
    except ValueError as exc:  # refused: one line naming the file (never another exception)
        assert str(exc).startswith(f"{f}: ") and "\n" not in str(exc)
        return
    img = render_strokes(r.points, r.widths, r.colors, height=r.height, width=r.width)
    assert img.shape == (3, r.height, r.width) and bool(torch.isfinite(img).all())
    assert bool(torch.isfinite(r.fills).all()) and r.fill_rule in ("evenodd", "nonzero")


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        load_svg(tmp_path / "missing.svg")
    (tmp_path / "bad.svg").write_text("<svg")
    with pytest.raises(ValueError, match="not a readable SVG"):
        load_svg(tmp_path / "bad.svg")
    with pytest.raises(ValueError, match=r"points must have shape \(N, 4, 2\)"):
        svg_string(torch.zeros(2, 3, 4, 2), 1.0, height=4, width=4)


# -------------------------------------------------------------- independent renderer


def _resvg(svg_text: str) -> np.ndarray:
    resvg_py = pytest.importorskip("resvg_py")
    from PIL import Image

    png = bytes(resvg_py.svg_to_bytes(svg_string=svg_text, background="#ffffff"))
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64) / 255.0


def _iou_dark(a: np.ndarray, b: np.ndarray) -> float:
    da, db = a.mean(-1) < 0.5, b.mean(-1) < 0.5
    return (da & db).sum() / max((da | db).sum(), 1)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("short", [True, False])
def test_agrees_with_resvg(seed, short):
    """resvg (Rust, analytic area coverage) against our prefiltered renderer on random scenes.

    The two anti-aliasing filters differ (a 1-px box against our 2.15-px smooth kernel), so an
    edge pixel may differ by up to ~0.4; the strokes themselves must coincide. Measured on these
    scenes: mean absolute difference 0.003-0.011 for black strokes and 0.001-0.005 for coloured
    translucent ones; IoU of dark pixels 0.925-0.953. The bounds (0.02 and 0.9) leave room for the
    filter difference and still fail for real geometric error: moving every stroke by half a
    pixel drops the IoU to 0.66-0.76 (see the next test).
    """
    P, w, c = _scene(seed, short=short)
    black = render_strokes(P, w, height=96, width=96).permute(1, 2, 0).double().numpy()
    ref = _resvg(svg_string(P, w, height=96, width=96))
    assert np.abs(black - ref).mean() < 0.02
    assert _iou_dark(black, ref) > 0.9
    coloured = render_strokes(P, w, c, height=96, width=96).permute(1, 2, 0).double().numpy()
    assert np.abs(coloured - _resvg(svg_string(P, w, c, height=96, width=96))).mean() < 0.02


def test_resvg_comparison_detects_a_half_pixel_shift():
    """The IoU bound has teeth: the same strokes moved by half a pixel fail it."""
    for seed in range(3):
        P, w, _ = _scene(seed, short=False)
        ours = render_strokes(P + 0.5, w, height=96, width=96).permute(1, 2, 0).double().numpy()
        assert _iou_dark(ours, _resvg(svg_string(P, w, height=96, width=96))) < 0.85

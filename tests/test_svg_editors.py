"""load_svg on what vector editors write: transforms, every path command, styles, units.

The expected points are computed here by hand (the path commands written out as absolute
points, the transforms applied with a 2x3 matrix of our own), not with the parser under test.
"""

import math

import numpy as np
import pytest
import torch

from vecsketch import load_svg

MM = 96.0 / 25.4  # CSS px per mm


def _line(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return [a, a + (b - a) / 3, a + 2 * (b - a) / 3, b]


def _quad(a, q, b):
    """Degree elevation of a quadratic: the same curve as a cubic."""
    a, q, b = (np.asarray(v, float) for v in (a, q, b))
    return [a, a + 2 * (q - a) / 3, b + 2 * (q - b) / 3, b]


def _affine(m, cubics):
    """Apply the SVG matrix(a b c d e f) to every point."""
    a, b, c, d, e, f = m
    A = np.array([[a, c], [b, d]])
    return np.array([[A @ np.asarray(p, float) + (e, f) for p in cub] for cub in cubics])


def _compose(*ms):
    """matrix of ms[0] applied after ms[1] after ... (SVG nesting order: outer first)."""
    out = np.eye(3)
    for a, b, c, d, e, f in ms:
        out = out @ np.array([[a, c, e], [b, d, f], [0, 0, 1]])
    return (out[0, 0], out[1, 0], out[0, 1], out[1, 1], out[0, 2], out[1, 2])


def _translate(x, y):
    return (1, 0, 0, 1, x, y)


def _scale(s, t=None):
    return (s, 0, 0, s if t is None else t, 0, 0)


def _rotate(deg, cx=0.0, cy=0.0):
    r = math.radians(deg)
    rot = (math.cos(r), math.sin(r), -math.sin(r), math.cos(r), 0, 0)
    return _compose(_translate(cx, cy), rot, _translate(-cx, -cy))


def _write(tmp_path, text, name="e.svg"):
    f = tmp_path / name
    f.write_text(text)
    return f


def _svg(body, head='width="64" height="48"'):
    return f'<svg xmlns="http://www.w3.org/2000/svg" xmlns:xlink="http://www.w3.org/1999/xlink" {head}>{body}</svg>'


def _close(actual, expected, rtol=1e-12):
    torch.testing.assert_close(
        actual, torch.as_tensor(np.asarray(expected), dtype=actual.dtype), rtol=rtol, atol=rtol
    )


INKSCAPE = """<?xml version="1.0" encoding="UTF-8" standalone="no"?>
<!-- Created with Inkscape (http://www.inkscape.org/) -->

<svg
   width="64mm"
   height="48mm"
   viewBox="0 0 64 48"
   version="1.1"
   id="svg5"
   inkscape:version="1.2.2 (b0a8486541, 2022-12-01)"
   sodipodi:docname="sketch.svg"
   xmlns:inkscape="http://www.inkscape.org/namespaces/inkscape"
   xmlns:sodipodi="http://sodipodi.sourceforge.net/DTD/sodipodi-0.dtd"
   xmlns="http://www.w3.org/2000/svg"
   xmlns:svg="http://www.w3.org/2000/svg">
  <sodipodi:namedview
     id="namedview7"
     pagecolor="#ffffff"
     bordercolor="#666666"
     borderopacity="1.0"
     inkscape:showpageshadow="2"
     inkscape:pageopacity="0.0"
     inkscape:document-units="mm"
     showgrid="false" />
  <defs
     id="defs2" />
  <g
     inkscape:label="Layer 1"
     inkscape:groupmode="layer"
     id="layer1"
     transform="translate(-10,-20)">
    <path
       style="fill:none;stroke:#ff0000;stroke-width:0.5;stroke-linecap:round;stroke-linejoin:round;stroke-dasharray:none;stroke-opacity:0.8"
       d="m 20,30 c 2,-4 6,-4 8,0 l 4,2 h -3 v 3 z"
       id="path111"
       sodipodi:nodetypes="ccccc" />
    <g
       id="g200"
       transform="rotate(90,30,40)"
       style="stroke:#0000ff;stroke-width:0.25">
      <path
         style="fill:none"
         d="M 30,40 35,40"
         id="path222" />
    </g>
  </g>
</svg>
"""


def test_inkscape_file_in_mm_with_layer_transforms(tmp_path):
    r = load_svg(_write(tmp_path, INKSCAPE), dtype=torch.float64)
    # 64 mm x 48 mm at 96 px per inch = 241.9 x 181.4 px, rounded to whole pixels.
    assert (r.height, r.width) == (181, 242)
    layer = _compose(_scale(MM), _translate(-10, -20))
    p111 = [[(20, 30), (22, 26), (26, 26), (28, 30)], _line((28, 30), (32, 32)),
            _line((32, 32), (29, 32)), _line((29, 32), (29, 35)), _line((29, 35), (20, 30))]  # fmt: skip
    p222 = [_line((30, 40), (35, 40))]  # "M a b c d": the second pair is an implicit lineto
    expected = np.concatenate(
        [_affine(layer, p111), _affine(_compose(layer, _rotate(90, 30, 40)), p222)]
    )
    # svgelements converts mm with 0.0393701 in/mm (25.4 exactly would be 0.03937008): 5e-7.
    _close(r.points, expected, rtol=1e-6)
    _close(r.widths, [0.5 * MM] * 5 + [0.25 * MM], rtol=1e-6)
    _close(r.colors, [[1.0, 0, 0, 0.8]] * 5 + [[0, 0, 1.0, 1.0]])
    assert r.fills.abs().sum() == 0  # fill:none


ILLUSTRATOR = """<?xml version="1.0" encoding="utf-8"?>
<!-- Generator: Adobe Illustrator 27.5.0, SVG Export Plug-In . SVG Version: 6.00 Build 0)  -->
<!DOCTYPE svg PUBLIC "-//W3C//DTD SVG 1.1//EN" "http://www.w3.org/Graphics/SVG/1.1/DTD/svg11.dtd" [
\t<!ENTITY ns_svg "http://www.w3.org/2000/svg">
\t<!ENTITY ns_xlink "http://www.w3.org/1999/xlink">
]>
<svg version="1.1" id="Layer_1" xmlns="&ns_svg;" xmlns:xlink="&ns_xlink;" x="0px" y="0px"
\t width="72pt" height="54pt" viewBox="0 0 72 54" style="enable-background:new 0 0 72 54;"
\t xml:space="preserve">
<style type="text/css">
\t.st0{fill:none;stroke:#1A1A1A;stroke-width:2;stroke-miterlimit:10;}
\t.st1{fill:none;stroke:#E6332A;stroke-width:1.5;stroke-linecap:round;stroke-linejoin:round;}
</style>
<g>
\t<g transform="matrix(0.8 0 0 0.8 5 4)">
\t\t<path class="st0" d="M10,10c5-5,15-5,20,0s15,5,20,0"/>
\t\t<line class="st1" x1="5" y1="40" x2="60" y2="40"/>
\t\t<polyline class="st1" points="5,45 20,50 35,45 \t"/>
\t</g>
</g>
</svg>
"""


def test_illustrator_file_with_style_classes_matrix_and_pt(tmp_path):
    r = load_svg(_write(tmp_path, ILLUSTRATOR), dtype=torch.float64)
    assert (r.height, r.width) == (72, 96)  # 54 pt x 72 pt = 72 px x 96 px
    m = _compose(_scale(96 / 72), (0.8, 0, 0, 0.8, 5, 4))
    path = [
        [(10, 10), (15, 5), (25, 5), (30, 10)],  # c: relative to (10, 10)
        [(30, 10), (35, 15), (45, 15), (50, 10)],  # s: its first control mirrors (25, 5)
    ]
    lines = [_line((5, 40), (60, 40)), _line((5, 45), (20, 50)), _line((20, 50), (35, 45))]
    _close(r.points, _affine(m, path + lines), rtol=1e-9)
    k = 0.8 * 96 / 72
    _close(r.widths, [2 * k] * 2 + [1.5 * k] * 3, rtol=1e-9)
    dark, red = [26 / 255] * 3 + [1.0], [230 / 255, 51 / 255, 42 / 255, 1.0]
    _close(r.colors, [dark] * 2 + [red] * 3)


@pytest.mark.parametrize(
    "d, expected",
    [
        ("M 1 1 L 4 1", [_line((1, 1), (4, 1))]),
        # m with more pairs: implicit relative linetos
        ("m 1,1 3,0 0,3", [_line((1, 1), (4, 1)), _line((4, 1), (4, 4))]),
        (
            "M 0 0 H 3 V 3 h -3 v -3",
            [
                _line((0, 0), (3, 0)),
                _line((3, 0), (3, 3)),
                _line((3, 3), (0, 3)),
                _line((0, 3), (0, 0)),
            ],
        ),
        ("M 0 0 Q 3 3 6 0", [[(0, 0), (2, 2), (4, 2), (6, 0)]]),
        # T mirrors the previous control point: (3, 3) about (6, 0) is (9, -3)
        (
            "M 0 0 Q 3 3 6 0 T 12 0",
            [_quad((0, 0), (3, 3), (6, 0)), _quad((6, 0), (9, -3), (12, 0))],
        ),
        ("m 0 0 q 3 3 6 0 t 6 0", [_quad((0, 0), (3, 3), (6, 0)), _quad((6, 0), (9, -3), (12, 0))]),
        (
            "M 0 0 C 1 2 3 2 4 0 S 7 -2 8 0",
            [[(0, 0), (1, 2), (3, 2), (4, 0)], [(4, 0), (5, -2), (7, -2), (8, 0)]],
        ),
        (
            "M 0 0 C 1 2 3 2 4 0 5 -2 7 -2 8 0",
            [[(0, 0), (1, 2), (3, 2), (4, 0)], [(4, 0), (5, -2), (7, -2), (8, 0)]],
        ),
        (
            "M 0 0 c 1 2 3 2 4 0 s 3 -2 4 0",
            [[(0, 0), (1, 2), (3, 2), (4, 0)], [(4, 0), (5, -2), (7, -2), (8, 0)]],
        ),
        # Z draws the closing line, unless the subpath is closed already
        (
            "M 0 0 L 3 0 L 3 3 Z",
            [_line((0, 0), (3, 0)), _line((3, 0), (3, 3)), _line((3, 3), (0, 0))],
        ),
        ("M 0 0 L 3 0 L 0 0 Z", [_line((0, 0), (3, 0)), _line((3, 0), (0, 0))]),
        # after z the current point is the subpath's start, so m is relative to it
        (
            "M 0 0 L 3 0 z m 1 1 l 1 0",
            [_line((0, 0), (3, 0)), _line((3, 0), (0, 0)), _line((1, 1), (2, 1))],
        ),
        ("M0,0L3-3l.5.5", [_line((0, 0), (3, -3)), _line((3, -3), (3.5, -2.5))]),
        ("M 0 0 A 0 5 0 0 1 4 0", [_line((0, 0), (4, 0))]),  # a zero radius: a straight line
        ("M 0 0 A 5 5 0 0 1 0 0 L 1 0", [_line((0, 0), (1, 0))]),  # coinciding ends: not drawn
    ],
)
def test_path_commands(tmp_path, d, expected):
    r = load_svg(_write(tmp_path, _svg(f'<path d="{d}" stroke="black"/>')), dtype=torch.float64)
    _close(r.points, np.array(expected, dtype=float))
    assert r.widths.tolist() == [1.0] * len(expected)  # SVG's default stroke-width


@pytest.mark.parametrize("large, sweep", [(0, 1), (0, 0), (1, 1)])
def test_arcs_become_cubics_on_the_circle(tmp_path, large, sweep):
    """A r=10 arc from (10, 20) to (30, 20) (centre (20, 20)): every cubic starts and ends on
    the circle, its midpoint is within 1e-4 px of it, and the pieces join up."""
    d = f"M 10 20 A 10 10 0 {large} {sweep} 30 20"
    r = load_svg(_write(tmp_path, _svg(f'<path d="{d}" stroke="black"/>')), dtype=torch.float64)
    P = r.points.numpy()
    assert len(P) == 6  # half a circle in cubics of at most 30 degrees
    assert np.allclose(P[0, 0], (10, 20)) and np.allclose(P[-1, 3], (30, 20))
    assert np.allclose(P[1:, 0], P[:-1, 3])
    mid = (P[:, 0] + 3 * P[:, 1] + 3 * P[:, 2] + P[:, 3]) / 8
    for pts in (P[:, 0], P[:, 3], mid):
        assert np.abs(np.hypot(*(pts - (20, 20)).T) - 10).max() < 1e-4
    # sweep-flag 1 turns clockwise on screen (y down): over the top, through (20, 10)
    assert np.allclose(P[2, 3], (20, 10) if sweep else (20, 30))


@pytest.mark.parametrize(
    "head, size, m",
    [
        ('width="64px" height="48px"', (48, 64), _scale(1)),
        ('width="2in" height="1in"', (96, 192), _scale(1)),  # no viewBox: user units are px
        ('viewBox="0 0 64 48"', (48, 64), _scale(1)),
        ('width="100%" height="100%" viewBox="0 0 64 48"', (48, 64), _scale(1)),
        ('width="128" height="96" viewBox="0 0 64 48"', (96, 128), _scale(2)),
        ('width="48pt" height="36pt" viewBox="0 0 64 48"', (48, 64), _scale(1)),
        ('width="64" height="48" viewBox="10 20 64 48"', (48, 64), _translate(-10, -20)),
        ('width="2cm" height="1cm" viewBox="0 0 20 10"', (38, 76), _scale(10 * MM / 10)),
    ],
)
def test_units_and_viewbox_scale_to_pixels(tmp_path, head, size, m):
    body = '<path d="M 11 21 L 14 25" stroke="black" stroke-width="2"/>'
    r = load_svg(_write(tmp_path, _svg(body, head)), dtype=torch.float64)
    assert (r.height, r.width) == size
    _close(r.points, _affine(m, [_line((11, 21), (14, 25))]), rtol=1e-6)
    _close(r.widths, [2 * math.sqrt(abs(m[0] * m[3] - m[1] * m[2]))], rtol=1e-6)


@pytest.mark.parametrize(
    "width, px",
    [("3", 3.0), ("3px", 3.0), ("3pt", 4.0), ("1mm", MM), ("0.1in", 9.6),
     ("10%", 0.1 * math.sqrt((64**2 + 48**2) / 2))],  # SVG: % of the normalised diagonal
)  # fmt: skip
def test_stroke_width_units(tmp_path, width, px):
    body = f'<path d="M 1 1 L 5 5" style="stroke:black;stroke-width:{width}"/>'
    r = load_svg(_write(tmp_path, _svg(body, 'width="64" height="48" viewBox="0 0 64 48"')))
    assert r.widths.tolist() == pytest.approx([px], rel=1e-6)


def test_transforms_nest_and_apply_to_the_path(tmp_path):
    body = (
        '<g transform="translate(10,0)"><g transform="scale(2)">'
        '<path d="M 1 1 L 2 1" transform="translate(0,3)" stroke="black"/>'
        '<path d="M 1 1 L 2 1" transform="rotate(90) skewX(45)" stroke="black" stroke-width="3"/>'
        "</g></g>"
        '<g transform="matrix(1,0,0,1,5,-6)"><path d="M 0 0 L 1 1" stroke="black"/></g>'
    )
    r = load_svg(_write(tmp_path, _svg(body)), dtype=torch.float64)
    outer = _compose(_translate(10, 0), _scale(2))
    skew = (1, 0, math.tan(math.radians(45)), 1, 0, 0)
    expected = np.concatenate([
        _affine(_compose(outer, _translate(0, 3)), [_line((1, 1), (2, 1))]),
        _affine(_compose(outer, _rotate(90), skew), [_line((1, 1), (2, 1))]),
        _affine(_translate(5, -6), [_line((0, 0), (1, 1))]),
    ])  # fmt: skip
    _close(r.points, expected, rtol=1e-9)
    # width scales by sqrt|det| of the whole transform (skewX(45) and rotate keep area)
    _close(r.widths, [2.0, 6.0, 1.0], rtol=1e-9)


def test_opacity_colour_and_inheritance(tmp_path):
    body = (
        '<g opacity="0.5" stroke="#00ff00" stroke-width="2" fill="none">'
        '<g style="opacity:0.8">'
        '<path d="M 0 0 L 1 1" stroke="rgba(255,0,0,0.5)" stroke-opacity="50%" opacity="0.5"/>'
        '<path d="M 0 0 L 1 1"/>'  # inherits stroke and width; opacity 0.5 x 0.8
        "</g></g>"
        '<g color="navy"><path d="M 0 0 C 1 1 2 2 3 3" stroke="currentColor" '
        'fill="#ff000080" fill-opacity="0.5" fill-rule="evenodd"/></g>'
        '<path d="M 0 0 L 1 1" stroke="rgb(100%, 50%, 0%)" fill="none"/>'
    )
    r = load_svg(_write(tmp_path, _svg(body)), dtype=torch.float64)
    _close(r.colors, [[1, 0, 0, 0.5 * 0.5 * 0.5 * 0.8 * 0.5], [0, 1, 0, 0.5 * 0.8],
                      [0, 0, 128 / 255, 1], [1, 0.5, 0, 1]])  # fmt: skip
    assert r.widths.tolist() == [2.0, 2.0, 1.0, 1.0]
    _close(r.fills, [[0, 0, 0, 0], [0, 0, 0, 0], [1, 0, 0, 128 / 255 * 0.5], [0, 0, 0, 0]])
    assert r.fill_rule == "evenodd"


def test_shapes_use_and_what_is_not_drawn(tmp_path):
    body = (
        '<defs><path id="s" d="M 0 0 L 3 0" stroke="black"/></defs>'  # drawn only by <use>
        '<use xlink:href="#s" x="10" y="5"/>'
        '<rect x="1" y="2" width="3" height="4" stroke="black" fill="none"/>'
        '<path d="M 0 0 L 9 9" stroke="none"/><path d="M 0 0 L 9 9"/>'  # no stroke
        '<path d="M 0 0 L 9 9" stroke="black" style="display:none"/>'
        '<path d="M 0 0 L 9 9" stroke="black" visibility="hidden"/>'
        '<rect width="64" height="48" fill="white"/>'  # a background, as save_svg writes it
    )
    r = load_svg(_write(tmp_path, _svg(body)), dtype=torch.float64)
    rect = [
        _line((1, 2), (4, 2)),
        _line((4, 2), (4, 6)),
        _line((4, 6), (1, 6)),
        _line((1, 6), (1, 2)),
    ]
    _close(r.points, np.array([_line((10, 5), (13, 5)), *rect]), rtol=1e-12)


def test_circle_is_twelve_cubics_on_the_circle(tmp_path):
    body = '<circle cx="20" cy="20" r="10" stroke="black" fill="none"/>'
    P = load_svg(_write(tmp_path, _svg(body)), dtype=torch.float64).points.numpy()
    assert len(P) == 12  # 4 quarter arcs of 3 cubics; the closing Z is of zero length
    mid = (P[:, 0] + 3 * P[:, 1] + 3 * P[:, 2] + P[:, 3]) / 8
    assert np.abs(np.hypot(*(mid - 20).T) - 10).max() < 1e-4

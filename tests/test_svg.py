"""SVG out and back, and agreement with an independent SVG renderer (resvg)."""

import io

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from vecsketch import load_svg, render_strokes, save_svg
from vecsketch.svg import svg_string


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


@pytest.mark.parametrize(
    "body, match",
    [
        ('<path d="M 0 0 Q 1 1 2 2" stroke="black"/>', "not supported"),
        ('<g transform="scale(2)"><path d="M0 0C1 1 2 2 3 3" stroke="black"/></g>', "transforms"),
        ('<path d="M 0 0 C 1 1 2" stroke="black"/>', "malformed"),
        ('<path d="M0 0C1 1 2 2 3 3" stroke="hsl(0,0%,0%)"/>', "unsupported colour"),
    ],
)
def test_unsupported_svg_is_a_clear_error(tmp_path, body, match):
    f = tmp_path / "x.svg"
    f.write_text(f'<svg xmlns="http://www.w3.org/2000/svg" width="10" height="10">{body}</svg>')
    with pytest.raises(ValueError, match=match):
        load_svg(f)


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

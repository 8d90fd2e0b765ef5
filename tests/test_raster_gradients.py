"""Geometry gradients against the continuous truth: the tube formula.

On one stroke fully inside the canvas, total ink = width x arc length + (cap terms independent of
the control points), so d(ink)/d(points) must be parallel to width x d(length)/d(points). DiffVG's
default edge sampling scores a cosine of 0.73 on a gentle curve and 0.29 on a tight one; a
one-pixel linear coverage ramp sampled once per pixel about 0.9. The target here is >= 0.99.
"""

import math

import pytest
import torch

from vecsketch import render_strokes, render_strokes_reference
from vecsketch.bezier import arc_length

CURVES = {
    "gentle": [[20, 40], [40, 25], [60, 25], [80, 40]],
    "u_turn": [[30, 20], [90, 20], [90, 60], [30, 60]],
    "tight_u": [[40, 30], [70, 10], [70, 60], [40, 40]],
    "diagonal": [[15, 15], [40, 32], [60, 58], [85, 80]],  # nearly straight at 45 degrees
    "diagonal_arc": [[15, 25], [30, 60], [60, 80], [85, 80]],
    "slope_half": [[10, 20], [30, 30.2], [60, 45], [90, 60.1]],  # 1:2 slope, the next alias
}
# every test here runs on both backends (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("raster_backend")


def _cosine(render, name, width):
    P = torch.tensor(CURVES[name], dtype=torch.float64, requires_grad=True)
    img = render(P[None], torch.tensor([width], dtype=torch.float64), height=96, width=112)
    ink = (1 - img[0]).sum()
    (g,) = torch.autograd.grad(ink, P)
    length = arc_length(P, segments=64)
    (gl,) = torch.autograd.grad(width * length, P)
    tube = width * length.item() + math.pi * width**2 / 4
    return (g * gl).sum().item() / (g.norm() * gl.norm()).item(), ink.item() / tube


@pytest.mark.parametrize("name", list(CURVES))
@pytest.mark.parametrize("width", [1.5, 3.0])
def test_ink_gradient_follows_arc_length(name, width):
    cos, ratio = _cosine(render_strokes, name, width)
    assert cos >= 0.99, f"{name} w={width}: cosine {cos:.4f}"
    # and the ink itself is the tube formula's (the filter's curvature terms are ~1e-3)
    assert abs(ratio - 1) < 0.01


def test_thin_stroke_gradient():
    # below the filter width the stroke fades instead of aliasing; gradients stay faithful
    for name in ("gentle", "u_turn", "diagonal"):
        cos, _ = _cosine(render_strokes, name, 1.0)
        assert cos >= 0.985, (name, cos)


def test_reference_scores_the_same():
    """The cosine is a property of the model (shared with the reference), not of the fast path."""
    a, _ = _cosine(render_strokes, "gentle", 1.5)
    b, _ = _cosine(render_strokes_reference, "gentle", 1.5)
    assert abs(a - b) < 1e-9

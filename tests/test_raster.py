"""The fast rasterizer against its executable specification, finite differences and geometry."""

import math
import subprocess
import sys

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from oracles import far_curve_distance
from vecsketch import render_strokes, render_strokes_reference
from vecsketch.bezier import bounding_box, closest_point, subcurve
from vecsketch.raster import FILTER_RADIUS, coverage
from vecsketch.raster.profile import BOX_WIDTHS

F64 = torch.float64
F32 = torch.float32
# every test here runs on both backends (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("raster_backend")


def random_scene(seed, B=2, N=6, H=23, W=29, dtype=F64, spread=1.2, wmax=4.0):
    g = torch.Generator().manual_seed(seed)
    P = torch.rand(B, N, 4, 2, generator=g, dtype=F64) * torch.tensor([W, H], dtype=F64) * spread
    P -= (spread - 1) / 2 * torch.tensor([W, H], dtype=F64)
    w = torch.rand(B, N, generator=g, dtype=F64) * wmax + 0.3
    c = torch.rand(B, N, 4, generator=g, dtype=F64)
    bg = torch.rand(B, 3, H, W, generator=g, dtype=F64)
    return P.to(dtype), w.to(dtype), c.to(dtype), bg.to(dtype)


# ------------------------------------------------------------------- fast path == reference


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("bg_kind", ["image", "color", "float"])
def test_fast_matches_reference_float64(seed, bg_kind):
    P, w, c, bg = random_scene(seed)
    bg = {"image": bg, "color": bg[0, :, 0, 0].clone(), "float": 0.7}[bg_kind]
    inputs = [P, w, c] + ([bg] if torch.is_tensor(bg) else [])
    inputs = [x.clone().requires_grad_() for x in inputs]
    kw = dict(height=23, width=29)

    def run(fn):
        return fn(
            inputs[0], inputs[1], inputs[2], background=inputs[3] if len(inputs) > 3 else bg, **kw
        )

    fast, ref = run(render_strokes), run(render_strokes_reference)
    torch.testing.assert_close(fast, ref, atol=1e-10, rtol=0)
    g = torch.randn_like(ref)
    gf = torch.autograd.grad((fast * g).sum(), inputs)
    gr = torch.autograd.grad((ref * g).sum(), inputs)
    for name, a, b in zip(["points", "widths", "colors", "background"], gf, gr, strict=False):
        torch.testing.assert_close(a, b, atol=1e-7 * (1 + b.abs().max().item()), rtol=0, msg=name)


def test_fast_matches_reference_float32():
    P, w, c, bg = random_scene(11, dtype=torch.float32)
    P.requires_grad_()
    fast = render_strokes(P, w, c, height=23, width=29, background=bg)
    ref = render_strokes_reference(P.double(), w.double(), c.double(), height=23, width=29,
                                   background=bg.double())  # fmt: skip
    # float32 pixel coordinates (~1e1..1e2) carry ~1e-5 px of rounding in the distance, and
    # coverage changes by at most ~1 per px: values agree to ~1e-4.
    assert fast.dtype == torch.float32
    torch.testing.assert_close(fast.double(), ref, atol=2e-4, rtol=0)
    g = torch.randn_like(ref)
    (gf,) = torch.autograd.grad((fast * g.float()).sum(), P)
    P64 = P.detach().double().requires_grad_()
    ref = render_strokes_reference(P64, w.double(), c.double(), height=23, width=29,
                                   background=bg.double())  # fmt: skip
    (gr,) = torch.autograd.grad((ref * g).sum(), P64)
    # gradients are sums of many such terms: compare relative to their scale
    assert (gf.double() - gr).norm() / gr.norm() < 1e-3


@given(
    seed=st.integers(0, 10_000),
    n=st.integers(1, 5),
    spread=st.sampled_from([0.05, 0.2, 1.0]),
    wmax=st.sampled_from([0.5, 2.0, 6.0]),
)
def test_fast_matches_reference_property(seed, n, spread, wmax):
    """Random scenes from short tight strokes (cusps, loops, knots) to long ones."""
    g = torch.Generator().manual_seed(seed)
    start = torch.rand(1, n, 1, 2, generator=g, dtype=F64) * 20
    steps = (torch.rand(1, n, 3, 2, generator=g, dtype=F64) * 2 - 1) * spread * 20
    P = torch.cat([start, start + steps.cumsum(2)], 2).requires_grad_()
    w = torch.rand(1, n, generator=g, dtype=F64) * wmax
    fast = render_strokes(P, w, height=20, width=20)
    ref = render_strokes_reference(P, w, height=20, width=20)
    torch.testing.assert_close(fast, ref, atol=1e-8, rtol=0)
    (gf,) = torch.autograd.grad(fast.sum(), P)
    (gr,) = torch.autograd.grad(ref.sum(), P)
    torch.testing.assert_close(gf, gr, atol=1e-6 * (1 + gr.abs().max().item()), rtol=0)


# ------------------------------------------------------------------- finite differences


def _small_scene():
    P = torch.tensor([[[[2.3, 3.1], [9.7, 1.2], [4.4, 11.9], [12.6, 9.4]],
                       [[11.2, 2.7], [6.1, 6.3], [9.8, 10.2], [1.9, 12.1]]]], dtype=F64)  # fmt: skip
    w = torch.tensor([[2.2, 1.3]], dtype=F64)
    c = torch.tensor([[[0.9, 0.2, 0.1, 0.8], [0.1, 0.5, 0.9, 0.6]]], dtype=F64)
    bg = torch.rand(1, 3, 14, 15, dtype=F64, generator=torch.Generator().manual_seed(0))
    return P, w, c, bg


@pytest.mark.parametrize(
    "wrt", ["points", "widths", "colors", "background_image", "background_color"]
)
def test_gradcheck(wrt):
    P, w, c, bg = _small_scene()
    args = {"points": P, "widths": w, "colors": c, "background": bg}
    if wrt == "background_color":
        args["background"] = torch.tensor([0.2, 0.9, 0.4], dtype=F64)
        key = "background"
    else:
        key = "background" if wrt == "background_image" else wrt
    x = args[key].clone().requires_grad_()

    def f(x):
        a = dict(args)
        a[key] = x
        return render_strokes(a["points"], a["widths"], a["colors"], height=14, width=15,
                              background=a["background"])  # fmt: skip

    assert torch.autograd.gradcheck(f, (x,), eps=1e-6, atol=1e-6)


def test_gradcheck_unbatched_and_broadcast_colors():
    P, w, c, _ = _small_scene()
    P0 = P[0].clone().requires_grad_()
    c0 = c[0].clone().requires_grad_()
    w0 = w[0].clone().requires_grad_()
    assert torch.autograd.gradcheck(
        lambda p, ww, cc: render_strokes(p, ww, cc, height=14, width=15),
        (P0, w0, c0),
        eps=1e-6,
        atol=1e-6,
    )


# ------------------------------------------------------------------- geometry and properties


def test_straight_line_as_cubic_is_a_full_stroke():
    """DiffVG renders only the two caps of an evenly spaced collinear cubic; we render the line."""
    a, b = torch.tensor([5.0, 20.0], dtype=F64), torch.tensor([55.0, 30.0], dtype=F64)
    P = torch.stack([a + (b - a) * k / 3 for k in range(4)])[None]
    img = render_strokes(P, 3.0, height=48, width=64)
    ys, xs = torch.meshgrid(
        torch.arange(48, dtype=F64) + 0.5, torch.arange(64, dtype=F64) + 0.5, indexing="ij"
    )
    q = torch.stack([xs, ys], -1)
    e = b - a
    u = (((q - a) @ e) / (e @ e)).clamp(0, 1)
    dist = (q - a - u[..., None] * e).norm(dim=-1)
    want = 1.0 - coverage(dist, torch.tensor(3.0, dtype=F64))
    torch.testing.assert_close(img[0], want, atol=1e-12, rtol=0)
    # the middle of the line is dark, as a stroke must be
    assert img[0, 25, 30] < 0.05


def test_dot_renders_as_disc():
    p = torch.tensor([13.3, 11.7], dtype=F64)
    P = p.expand(1, 1, 4, 2).clone()
    img = render_strokes(P, 6.0, height=26, width=28)
    ys, xs = torch.meshgrid(
        torch.arange(26, dtype=F64) + 0.5, torch.arange(28, dtype=F64) + 0.5, indexing="ij"
    )
    r = ((xs - p[0]) ** 2 + (ys - p[1]) ** 2).sqrt()
    torch.testing.assert_close(
        img[0, 0], 1 - coverage(r, torch.tensor(6.0, dtype=F64)), atol=1e-12, rtol=0
    )
    # ink of a disc of radius 3 under a radial profile K(r - 3): pi (3^2 + var), var being the
    # kernel's variance (sum of the three boxes' w^2 / 12); sampled on the pixel grid
    var = sum(b * b for b in BOX_WIDTHS) / 12
    ink = (1 - img[0, 0]).sum().item()
    assert abs(ink - math.pi * (9 + var)) < 3e-3  # (grid sampling of a round blob: ~1e-4)


def test_batch_equals_stack_of_single_renders():
    P, w, c, bg = random_scene(5, B=3)
    batch = render_strokes(P, w, c, height=23, width=29, background=bg)
    singles = torch.stack([render_strokes(P[b], w[b], c[b], height=23, width=29, background=bg[b])
                           for b in range(3)])  # fmt: skip
    torch.testing.assert_close(batch, singles, atol=0, rtol=0)


@given(st.integers(0, 1000), st.integers(-5, 5), st.integers(-5, 5))
def test_integer_translation_moves_the_image(seed, dx, dy):
    g = torch.Generator().manual_seed(seed)
    P = torch.rand(1, 4, 4, 2, generator=g, dtype=F64) * 16 + 12  # well inside a 40x40 canvas
    w = torch.rand(1, 4, generator=g, dtype=F64) * 3 + 0.5
    c = torch.rand(1, 4, 4, generator=g, dtype=F64)
    a = render_strokes(P, w, c, height=40, width=40)
    b = render_strokes(P + torch.tensor([dx, dy], dtype=F64), w, c, height=40, width=40)
    shifted = torch.roll(a, shifts=(dy, dx), dims=(2, 3))
    torch.testing.assert_close(b, shifted, atol=1e-9, rtol=0)


@given(st.integers(0, 1000))
def test_reversing_control_points_changes_nothing(seed):
    P, w, c, bg = random_scene(seed, B=1, N=4)
    a = render_strokes(P, w, c, height=23, width=29, background=bg)
    b = render_strokes(P.flip(-2), w, c, height=23, width=29, background=bg)
    torch.testing.assert_close(a, b, atol=1e-9, rtol=0)


def test_zero_opacity_leaves_the_background():
    P, w, c, bg = random_scene(3)
    c[..., 3] = 0
    torch.testing.assert_close(
        render_strokes(P, w, c, height=23, width=29, background=bg), bg, atol=0, rtol=0
    )


def test_off_canvas_strokes_have_zero_gradient():
    P = torch.tensor([[[[-30.0, -30.0], [-20.0, -25.0], [-15.0, -28.0], [-5.0, -20.0]],
                       [[40.0, 40.0], [50.0, 45.0], [45.0, 60.0], [70.0, 70.0]]]], dtype=F64,
                     requires_grad=True)  # fmt: skip
    w = torch.tensor([[2.0, 3.0]], dtype=F64, requires_grad=True)
    img = render_strokes(P, w, height=20, width=20)
    torch.testing.assert_close(img, torch.ones_like(img))
    gP, gw = torch.autograd.grad(img.sum(), (P, w))
    assert (gP == 0).all() and (gw == 0).all()


def test_over_compositing_order():
    """A later stroke covers an earlier one: index order is painter's order."""
    line = torch.tensor([[4.0, 10.0], [8.0, 10.0], [12.0, 10.0], [16.0, 10.0]], dtype=F64)
    P = torch.stack([line, line])[None]
    c = torch.tensor([[[1.0, 0.0, 0.0, 1.0], [0.0, 0.0, 1.0, 1.0]]], dtype=F64)
    img = render_strokes(P, 6.0, c, height=20, width=20)
    torch.testing.assert_close(img[0, :, 10, 10], torch.tensor([0.0, 0.0, 1.0], dtype=F64))
    # semi-transparent: c = a * top + (1 - a) * bottom
    c[0, 1, 3] = 0.25
    img = render_strokes(P, 6.0, c, height=20, width=20)
    torch.testing.assert_close(img[0, :, 10, 10], torch.tensor([0.75, 0.0, 0.25], dtype=F64))


@given(
    st.sampled_from(["huge", "tiny_width", "coincident", "zero_width", "cusp", "far"]),
    st.integers(0, 100),
)
def test_never_nan(kind, seed):
    g = torch.Generator().manual_seed(seed)
    P = torch.rand(1, 3, 4, 2, generator=g, dtype=F64) * 30
    w = torch.rand(1, 3, generator=g, dtype=F64) * 3 + 0.1
    if kind == "huge":
        P = P * 1e6 - 5e5
        w = w * 1e3
    elif kind == "tiny_width":
        w = w * 1e-9
    elif kind == "coincident":
        P = P[:, :, :1].expand(-1, -1, 4, -1).clone()
    elif kind == "zero_width":
        w = torch.zeros_like(w)
    elif kind == "cusp":
        P[:, :, 1], P[:, :, 2] = P[:, :, 3] + 5, P[:, :, 0] - 5
    elif kind == "far":
        P = P + 1e7
    P.requires_grad_()
    w.requires_grad_()
    img = render_strokes(P, w, height=30, width=30)
    gP, gw = torch.autograd.grad(img.sum(), (P, w))
    assert torch.isfinite(img).all() and torch.isfinite(gP).all() and torch.isfinite(gw).all()
    assert (img >= -1e-12).all() and (img <= 1 + 1e-12).all()


@given(w=st.floats(0.0, 8.0), dtype=st.sampled_from([torch.float32, F64]))
def test_branch_free_coverage_matches_the_table(w, dtype):
    """The fast path's truncated-power profile against the table-based one the reference uses."""
    from vecsketch.raster.profile import coverage_fast, coverage_grads, coverage_grads_fast

    d = torch.linspace(0.0, w / 2 + 2 * FILTER_RADIUS, 4001, dtype=F64)
    wt = torch.full_like(d, w)
    want = coverage_grads(d, wt)
    got = coverage_grads_fast(d.to(dtype), wt.to(dtype))
    tol = 1e-13 if dtype == F64 else 2e-6  # float32: rounding of d +- w/2 and of the cubes
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a.double(), b, atol=tol, rtol=0)
    torch.testing.assert_close(coverage_fast(d.to(dtype), wt.to(dtype)), got[0], atol=0, rtol=0)
    # exactly zero beyond the support, exactly one well inside a wide stroke, never negative
    assert (got[0][d > w / 2 + FILTER_RADIUS] == 0).all()
    if w / 2 > FILTER_RADIUS:
        assert (got[0][d <= w / 2 - FILTER_RADIUS] == 1).all()
    assert (got[0] >= 0).all() and (got[0] <= 1).all()


def test_winner_keys_match_the_two_pass_selection():
    """The float32 packed-key selection of each pixel's nearest piece equals the float64-style
    two-pass one, ties (equal distances) going to the first candidate."""
    from vecsketch.raster.fast import _winners

    g = torch.Generator().manual_seed(3)
    C, size = 5000, 700
    flat = torch.randint(0, size, (C,), generator=g)
    d = torch.randint(0, 40, (C,), generator=g).float() / 8  # many exact ties
    reach = torch.full((C,), 3.0)
    packed = _winners(flat, d, reach, size)
    two_pass = _winners(flat, d.double(), reach.double(), size)
    assert packed.numel() > 100
    torch.testing.assert_close(packed, two_pass, atol=0, rtol=0)
    # every selected candidate is the first nearest one of its slot, within reach
    for i in packed[:50].tolist():
        same = (flat == flat[i]).nonzero().view(-1)
        best = same[d[same] == d[same].min()][0]
        assert i == best.item() and d[i] < 3.0


def test_fast_distance_search_is_exact_on_tight_tiny_strokes():
    """Internal check of the per-pixel closest-point search on knots smaller than their width."""
    from vecsketch.raster.binning import bin_pieces
    from vecsketch.raster.fast import _PIX, TILE, _all_candidates, _Geometry
    from vecsketch.raster.pieces import make_pieces

    g = torch.Generator().manual_seed(7)
    S = 120
    start = torch.rand(S, 1, 2, generator=g, dtype=F64) * 60
    spread = torch.tensor([1.0, 3.0, 8.0, 20.0], dtype=F64).repeat(S // 4)[:, None, None]
    P = torch.cat(
        [start, start + ((torch.rand(S, 3, 2, generator=g, dtype=F64) * 2 - 1) * spread).cumsum(1)],
        1,
    )
    w = torch.rand(S, generator=g, dtype=F64) * 4
    reach = 0.5 * w + FILTER_RADIUS
    pieces = make_pieces(P, reach)
    bins = bin_pieces(pieces, reach, S, 1, 64, 64)
    flat, piece, s, rx, ry, d = _all_candidates(_Geometry(pieces, reach), bins, 64, 64)
    dd = torch.full((bins.num_pairs * _PIX,), 1e30, dtype=F64).scatter_reduce_(0, flat, d, "amin")
    idx = torch.arange(bins.num_pairs * _PIX)
    pair, p = idx // _PIX, idx % _PIX
    tile = bins.pair_tile[pair]
    q = torch.stack(
        [bins.tile_x0[tile] + p % TILE + 0.5, bins.tile_y0[tile] + p // TILE + 0.5], -1
    ).to(F64)
    stroke = bins.pair_stroke[pair]
    ref = closest_point(P[stroke], q).distance
    inside = (ref < reach[stroke]) & (q[:, 0] < 64) & (q[:, 1] < 64)
    assert inside.sum() > 1000
    err = (dd - ref)[inside].abs().max().item()
    assert err < 1e-6, err


# ------------------------------------------------------------------- huge values

# float32 scenes are compared with the float64 reference of the same (float32) values
_TOL = {F64: 1e-9, F32: 2e-4}
_HB, _WB = 14, 18  # canvas of the huge-value tests (small: the reference is dense)


@given(
    seed=st.integers(0, 10_000),
    exponent=st.floats(3.0, 30.0),
    dtype=st.sampled_from([F32, F64]),
)
def test_huge_widths_match_the_reference(seed, exponent, dtype):
    """Widths of 1e3..1e30 px (the compiled path's tile bounds once overflowed int64 and drew
    nothing): the same image as the reference, and in float64 the same gradients."""
    P, w, c, bg = random_scene(seed, B=1, N=3, H=_HB, W=_WB)
    g = torch.Generator().manual_seed(seed)
    huge = torch.rand(1, 3, generator=g, dtype=F64) < 0.5
    huge[0, seed % 3] = True
    w = torch.where(huge, 10.0**exponent * (1 + torch.rand(1, 3, generator=g, dtype=F64)), w)
    c[..., 3] = 0.3 + 0.7 * c[..., 3]  # ink that shows through the layers above
    x = [t.to(dtype).requires_grad_() for t in (P, w, c)]
    out = render_strokes(*x, height=_HB, width=_WB, background=bg.to(dtype))
    r = [t.detach().double().requires_grad_() for t in x]
    ref = render_strokes_reference(*r, height=_HB, width=_WB, background=bg)
    torch.testing.assert_close(out.double(), ref, atol=_TOL[dtype], rtol=0)
    if dtype == F64:
        gout = torch.randn(ref.shape, generator=g, dtype=F64)
        got = torch.autograd.grad((out * gout).sum(), x)
        want = torch.autograd.grad((ref * gout).sum(), r)
        for name, a, b in zip(("points", "widths", "colors"), got, want, strict=True):
            torch.testing.assert_close(a, b, atol=1e-7 * (1 + b.abs().max().item()), rtol=0,
                                       msg=name)  # fmt: skip


def _ray(seed, exponent):
    """A stroke from a point on the canvas whose other control points lie 10^exponent px away,
    within 60 degrees of one direction n (the curve then never comes back)."""
    g = torch.Generator().manual_seed(seed)
    P0 = torch.rand(2, generator=g, dtype=F64) * torch.tensor([_WB, _HB], dtype=F64)
    angle = float(torch.rand((), generator=g)) * 2 * math.pi
    angles = angle + (torch.rand(3, generator=g, dtype=F64) * 2 - 1) * (math.pi / 3)
    far = 10.0 ** (exponent + torch.rand(3, generator=g, dtype=F64))
    ends = P0 + far[:, None] * torch.stack((angles.cos(), angles.sin()), -1)
    return torch.cat((P0[None], ends))[None], float(far.min())


@given(
    seed=st.integers(0, 10_000),
    exponent=st.floats(3.0, 30.0),
    width=st.floats(0.0, 5.0),
    dtype=st.sampled_from([F32, F64]),
)
def test_far_control_points_match_the_reference(seed, exponent, width, dtype):
    """Control points 1e3..1e30 px away (nothing drawn on the compiled path once; float32 off by
    up to 1 on the tensor path). Truth: the reference on the same curve cut to its part that
    can reach the canvas. Every control point but P0 lies within 60 degrees of a direction n,
    so (c(t) - P0) . n >= cos(60) * min_k |P_k - P0| * t, beyond the canvas' reach for t >= h:
    the cut [0, h] (the reference's own float64 sampling cannot resolve t ~ 1e-29 on the
    whole curve) loses nothing, and its control points are of the canvas' size."""
    P, nearest = _ray(seed, exponent)
    P = P.to(dtype).double()  # the values float32 holds
    h = min(1.0, (math.hypot(_HB, _WB) + width / 2 + FILTER_RADIUS + 1) / (0.5 * nearest))
    x = P.to(dtype).requires_grad_()
    out = render_strokes(x, width, height=_HB, width=_WB, background=0.3)
    p64 = P.clone().requires_grad_()
    ref = render_strokes_reference(subcurve(p64, 0.0, h), width, height=_HB, width=_WB,
                                   background=0.3)  # fmt: skip
    torch.testing.assert_close(out.double(), ref, atol=_TOL[dtype], rtol=0)
    gout = torch.randn(ref.shape, generator=torch.Generator().manual_seed(seed), dtype=F64)
    (got,) = torch.autograd.grad((out * gout.to(dtype)).sum(), x)
    (want,) = torch.autograd.grad((ref * gout).sum(), p64)
    if dtype == F64:  # each control point's gradient (~1e-29 for the far ones) to 1e-7 of itself
        err = (got - want).norm(dim=-1) / want.norm(dim=-1).clamp_min(1e-300)
        assert err.max() < 1e-7, (err, want)
    else:  # float32 cannot hold the far points' tiny gradients: compared to the largest
        torch.testing.assert_close(got.double(), want, atol=1e-5 * want.abs().max().item(), rtol=0)


def _axis_line_truth(P, width, vertical):
    """The segment a line of constant y (x if vertical) covers, cut to the canvas' reach."""
    Q = P[0].flip(-1) if vertical else P[0]
    box = bounding_box(Q)  # the x range c_x(t) covers (exact at a moderate end point)
    size = _HB if vertical else _WB
    margin = width / 2 + FILTER_RADIUS + 4
    xa, xb = max(float(box[0, 0]), -margin), min(float(box[1, 0]), size + margin)
    if xa > xb:  # the range misses the canvas: a segment beyond reach
        xa = xb = -2 * margin
    seg = torch.tensor([[xa + (xb - xa) * k / 3, float(Q[0, 1])] for k in range(4)], dtype=F64)
    return (seg.flip(-1) if vertical else seg)[None]


@given(
    seed=st.integers(0, 10_000),
    exponent=st.floats(3.0, 30.0),
    width=st.floats(0.0, 5.0),
    dtype=st.sampled_from([F32, F64]),
    vertical=st.booleans(),
    one_end_on_canvas=st.booleans(),
)
def test_far_axis_aligned_lines_match_the_reference(
    seed, exponent, width, dtype, vertical, one_end_on_canvas
):
    """Lines of constant y (or x) whose other coordinates are +-1e3..1e30, some crossing the
    canvas from far outside. float64 locates a point in the middle of such a curve only to
    ~1e14 px in x (so does the reference), but y stays exact: the truth is the reference on
    the segment of that y the curve covers."""
    g = torch.Generator().manual_seed(seed)
    size, across = (_HB, _WB) if vertical else (_WB, _HB)
    y0 = float(torch.rand((), generator=g)) * across
    sign = torch.where(torch.rand(4, generator=g) < 0.5, -1.0, 1.0).double()
    xs = sign * 10.0 ** (exponent + torch.rand(4, generator=g, dtype=F64))
    if one_end_on_canvas:
        xs[0] = float(torch.rand((), generator=g)) * size
    P = torch.stack((xs, torch.full((4,), y0, dtype=F64)), -1)[None]
    P = (P.flip(-1) if vertical else P).to(dtype)
    out = render_strokes(P, width, height=_HB, width=_WB, background=0.3)
    truth = _axis_line_truth(P.double(), width, vertical)
    ref = render_strokes_reference(truth, width, height=_HB, width=_WB, background=0.3)
    torch.testing.assert_close(out.double(), ref, atol=_TOL[dtype], rtol=0)


@given(
    seed=st.integers(0, 10_000),
    exponent=st.floats(3.0, 8.0),
    dtype=st.sampled_from([F32, F64]),
)
def test_far_slanted_lines_match_the_reference(seed, exponent, dtype):
    """Straight cubics at any angle through the canvas from 1e3..1e9 px away, compared with the
    reference on the same values. float64 places the middle of such a curve to ~2^-53 x its
    extent (so does the reference), hence the tolerance; float32 points this far are computed
    in float64 (in float32 they were off by up to 1.0 per pixel at 1e9)."""
    g = torch.Generator().manual_seed(seed)
    centre = torch.rand(2, generator=g, dtype=F64) * torch.tensor([_WB, _HB], dtype=F64)
    angle = float(torch.rand((), generator=g)) * math.pi
    extent = 10.0 ** (exponent + float(torch.rand((), generator=g)))
    t = (torch.rand(4, generator=g, dtype=F64) * 2 - 1).sort().values
    t[0], t[3] = -1.0, 1.0
    P = centre + extent * t[:, None] * torch.tensor([math.cos(angle), math.sin(angle)], dtype=F64)
    P = P[None].to(dtype)
    out = render_strokes(P, 2.0, height=_HB, width=_WB, background=0.3)
    ref = render_strokes_reference(P.double(), 2.0, height=_HB, width=_WB, background=0.3)
    torch.testing.assert_close(out.double(), ref, atol=_TOL[dtype] + 1e-14 * extent, rtol=0)


@pytest.mark.parametrize("dtype", [F32, F64])
@pytest.mark.parametrize("vertical", [False, True])
def test_line_from_far_outside_crosses_the_canvas(dtype, vertical):
    """x from -1e30 to 1e30 at y = mid: a full line across the canvas. Every column holds
    exactly the stroke's width in ink (the sampled prefiltered profile conserves it)."""
    H, W, width = 21, 26, 2.5
    mid = (W if vertical else H) / 2 + 0.3
    xs = torch.tensor([-1e30, -1e30 / 3, 1e30 / 3, 1e30], dtype=F64)
    P = torch.stack((xs, torch.full((4,), mid, dtype=F64)), -1)
    P = (P.flip(-1) if vertical else P)[None].to(dtype)
    out = render_strokes(P, width, height=H, width=W)
    ink = (1 - out[0].double()).sum(1 if vertical else 0)  # across the line
    torch.testing.assert_close(ink, torch.full_like(ink, width), atol=1e-6, rtol=0)
    seg = torch.tensor([[-10.0, mid], [10.0, mid], [W + 10.0, mid], [W + 30.0, mid]], dtype=F64)
    if vertical:
        seg = torch.tensor([[mid, -10.0], [mid, 10.0], [mid, H + 10.0], [mid, H + 30.0]], dtype=F64)
    ref = render_strokes_reference(seg[None], width, height=H, width=W)
    torch.testing.assert_close(out.double(), ref, atol=_TOL[dtype], rtol=0)


_FAR_SETS = {  # which control points lie far away (at least one end point stays near)
    "P1": (1,), "P2": (2,), "P1 P2": (1, 2), "P0": (0,), "P0 P1": (0, 1), "P0 P1 P2": (0, 1, 2),
}  # fmt: skip


def _far_stroke(seed, exponent, far, H, W):
    """(1, 4, 2) float64: control points in the middle half of the H x W canvas (a curve from
    there leaves a few pixels of ink), those of ``far`` 10^exponent..10^(exponent + 1) px away
    from there in random directions."""
    g = torch.Generator().manual_seed(seed)
    P = (0.25 + 0.5 * torch.rand(4, 2, generator=g, dtype=F64)) * torch.tensor([W, H], dtype=F64)
    angle = torch.rand(4, generator=g, dtype=F64) * 2 * math.pi
    size = 10.0 ** (exponent + torch.rand(4, generator=g, dtype=F64))
    direction = torch.stack((angle.cos(), angle.sin()), -1)
    for k in _FAR_SETS[far]:
        P[k] = P[k] + size[k] * direction[k]
    return P[None]


def _sampled_truth(P, width, H, W):
    """The image of one opaque black stroke over white, from the curve's distance by dense
    float64 sampling (tests/oracles.py), with the renderer's profile."""
    q = torch.stack(torch.meshgrid(torch.arange(W, dtype=F64) + 0.5, torch.arange(H, dtype=F64)
                                   + 0.5, indexing="xy"), -1).reshape(-1, 2)  # fmt: skip
    reach = width / 2 + FILTER_RADIUS
    d = far_curve_distance(P[0], q, reach, (0.5, 0.5, W - 0.5, H - 0.5))
    ink = coverage(d, torch.full_like(d, width)).reshape(H, W)
    return (1.0 - ink).expand(3, H, W)


@settings(max_examples=12)
@given(
    seed=st.integers(0, 10_000),
    exponent=st.floats(3.0, 300.0),
    far=st.sampled_from(sorted(_FAR_SETS)),
    width=st.floats(0.5, 4.0),
)
def test_far_control_points_match_dense_sampling(raster_backend, seed, exponent, far, width):
    """Control points 1e3..1e301 px away, any of them but one end point: the reference (it drew
    only the end caps for a control point at 1e30 once) and this backend both draw what dense
    float64 sampling of the curve says, to 1e-6 (the oracle's chords are within 1e-7 px)."""
    P = _far_stroke(seed, exponent, far, _HB, _WB)
    truth = _sampled_truth(P, width, _HB, _WB)
    assert float((1 - truth[0]).sum()) > width  # an end point on the canvas: ink to get right
    out = render_strokes(P, width, height=_HB, width=_WB)
    torch.testing.assert_close(out, truth, atol=1e-6, rtol=0)
    if raster_backend == "torch":  # the reference does not depend on the backend: once
        ref = render_strokes_reference(P, width, height=_HB, width=_WB)
        torch.testing.assert_close(ref, truth, atol=1e-6, rtol=0)


def _scaled_fd(fn, P, gout, rel=1e-6):
    """Finite differences of sum(fn(P) * gout) w.r.t. each coordinate, times max(1, |P|): the
    change per relative change (a control point at 1e30 moves by 1e24)."""
    out = torch.zeros_like(P)
    for k in range(4):
        for j in range(2):
            h = rel * max(1.0, abs(float(P[0, k, j])))
            up, down = P.clone(), P.clone()
            up[0, k, j] += h
            down[0, k, j] -= h
            diff = ((fn(up) - fn(down)) * gout).sum()
            out[0, k, j] = diff / (2 * rel) * (h / (rel * max(1.0, abs(float(P[0, k, j])))))
    return out


@pytest.mark.parametrize("seed, exponent, far", [(1, 30.0, "P1"), (2, 12.0, "P1 P2"),
                                                 (3, 200.0, "P0 P1"), (4, 6.0, "P2")])  # fmt: skip
def test_far_control_point_gradients_match_finite_differences(raster_backend, seed, exponent, far):
    """The reference's gradients w.r.t. far control points, scaled by their size (what moving
    one by a fraction of itself does), against finite differences of the same; this backend's
    gradients w.r.t. the control points on the canvas against the reference's. (Not the far
    ones: the backends take a pixel's Bernstein weights from its parameter t, which float64
    rounds to 1e-16 near t = 1, where such a curve's near part may lie within 1e-100 of it;
    those are exact only for a near part at t ~ 0, test_far_control_points_match_the_reference.)
    """
    P = _far_stroke(seed, exponent, far, _HB, _WB)
    gout = torch.randn(3, _HB, _WB, generator=torch.Generator().manual_seed(seed), dtype=F64)
    scale = P.abs().clamp_min(1.0)

    def grad(fn):
        x = P.clone().requires_grad_()
        return torch.autograd.grad((fn(x) * gout).sum(), x)[0] * scale

    def ref(x):
        return render_strokes_reference(x, 2.5, height=_HB, width=_WB)[0]

    want = grad(ref)
    top = want.abs().max().item()
    assert top > 1.0  # the stroke is on the canvas
    if raster_backend == "torch":
        fd = _scaled_fd(ref, P, gout)
        torch.testing.assert_close(want, fd, atol=1e-5 * top, rtol=1e-5)
    got = grad(lambda x: render_strokes(x, 2.5, height=_HB, width=_WB)[0])
    near = (P[0].abs() <= max(_HB, _WB)).all(-1)  # the control points on the canvas
    assert near.any()
    torch.testing.assert_close(got[0, near], want[0, near], atol=1e-6 * top, rtol=0)


@pytest.mark.parametrize("dtype", [F32, F64])
def test_one_control_point_at_1e30_draws_two_rays(dtype):
    """Issue 19's case: P1 at x = 1e30, the others on a 64 px canvas. Near the canvas the curve
    is two horizontal rays, from P0 and from P3 to the right edge (the reference drew only
    their end caps). Every column past both end points' caps holds exactly two widths of ink
    (the sampled profile conserves it), those between the caps one width."""
    H = W = 64
    width = 3.0
    P = torch.tensor([[[16.0, 20.5], [1e30, 30.0], [30.0, 36.0], [48.0, 44.5]]], dtype=dtype)
    reach = width / 2 + FILTER_RADIUS
    for img in (render_strokes(P, width, height=H, width=W),
                render_strokes_reference(P.double(), width, height=H, width=W)):  # fmt: skip
        column_ink = (1.0 - img[0].double()).sum(0)  # red channel, unbatched
        x = torch.arange(W, dtype=F64) + 0.5
        tol = 1e-9 if dtype == F64 else 1e-5
        torch.testing.assert_close(column_ink[x > 48 + reach], torch.full_like(x[x > 48 + reach],
                                   2 * width), atol=tol, rtol=0)  # fmt: skip
        between = (x > 16 + reach) & (x < 48 - reach)
        torch.testing.assert_close(column_ink[between], torch.full_like(x[between], width),
                                   atol=tol, rtol=0)  # fmt: skip
        assert float(column_ink[x < 16 - reach].abs().max()) <= tol
        # two rays of 48 and 16 px plus two round half caps: about 64 x 3 + 2.25 pi
        assert abs(float(column_ink.sum()) - (64 * width + math.pi * width**2 / 4)) < 0.5


def test_widths_beyond_float32_are_a_clear_error():
    P = torch.tensor([[[2.0, 2.0], [4.0, 3.0], [6.0, 5.0], [8.0, 8.0]]])
    for widths in (1e39, torch.tensor([1e39], dtype=F64)):
        with pytest.raises(
            ValueError, match=r"widths = 1e\+39 is beyond the largest torch.float32 .*float64"
        ):
            render_strokes(P, widths, height=10, width=10)
    out = render_strokes(P.double(), 1e39, height=10, width=10)  # float64 holds it: all ink
    assert (out == 0).all()


def test_canvas_too_large_is_refused_up_front():
    """10^6 x 10^6 pixels: refused with what it would need, not a MemoryError from torch."""
    P = torch.tensor([[[2.0, 2.0], [4.0, 3.0], [6.0, 5.0], [8.0, 8.0]]])
    # float32 output 12e12 bytes, tile tables 16 bytes per 4x4 tile: 1e12
    with pytest.raises(
        ValueError, match=r"needs at least 13,000 GB \(12,000 GB for the .*output.*limit"
    ):
        render_strokes(P, 1.0, height=10**6, width=10**6)
    with pytest.raises(ValueError, match=r"needs at least 50,000 GB"):
        render_strokes(P.double()[None].expand(2, 1, 4, 2), 1.0, height=10**6, width=10**6)
    with pytest.raises(ValueError, match=r"10000000 x 10"):
        render_strokes_reference(P, 1.0, height=10**7, width=10**7)


def test_canvas_limit_is_the_memory_there(monkeypatch):
    from vecsketch.raster import inputs

    monkeypatch.setattr(inputs, "memory_limit", lambda device: 4_000_000)
    P = torch.tensor([[[2.0, 2.0], [4.0, 3.0], [6.0, 5.0], [8.0, 8.0]]], dtype=F64)
    # 3 * 399 * 400 * 8 bytes of output + 100 * 100 tiles * 16 bytes = 3.99e6 bytes; one more
    # row: 3.85e6 + 101 * 100 * 16 = 4.01e6
    assert render_strokes(P, 1.0, height=399, width=400).shape == (3, 399, 400)
    with pytest.raises(
        ValueError, match=r"at least 0.00401 GB .* more than the 0.004 GB of memory on cpu"
    ):
        render_strokes(P, 1.0, height=401, width=400)


_THREADS_CHECK = """
import sys, torch
threads, backend = int(sys.argv[1]), sys.argv[2]
torch.set_num_threads(threads)
import vecsketch.raster as vr
vr.set_backend(backend)
seen = []
if backend == "numba":  # record the thread count each parallel kernel runs with
    import numba
    import vecsketch.raster.cpu_kernels as K
    for name in ("_forward", "_backward"):
        def spy(*args, _kernel=getattr(K, name)):
            seen.append(numba.get_num_threads())
            return _kernel(*args)
        setattr(K, name, spy)
    want = min(threads, numba.config.NUMBA_NUM_THREADS)
P = torch.tensor([[[2.0, 2.0], [9.0, 3.0], [4.0, 12.0], [14.0, 14.0]]], requires_grad=True)
vr.render_strokes(P, 2.0, height=16, width=16).sum().backward()
assert torch.get_num_threads() == threads, ("torch", torch.get_num_threads())
if backend == "numba":
    assert seen == [want, want], seen
    numba.set_num_threads(1)  # (numba's own start may move torch's count: set it again)
    torch.set_num_threads(threads)
    vr.render_strokes(P, 2.0, height=16, width=16).sum().backward()
    assert torch.get_num_threads() == threads, ("torch", torch.get_num_threads())
    assert numba.get_num_threads() == 1, ("numba", numba.get_num_threads())
    assert seen[2:] == [want, want], seen
print("ok")
"""


@pytest.mark.parametrize("threads", [1, 2])
def test_rendering_leaves_the_thread_counts_alone(raster_backend, threads):
    """In a fresh interpreter (numba's OpenMP layer starts at the first parallel kernel and used
    to set torch's thread count to its own), torch's and numba's counts stay as they were and
    the kernels run on torch's."""
    if raster_backend == "torch" and threads == 2:
        pytest.skip("one fresh interpreter is enough for the tensor path")
    proc = subprocess.run([sys.executable, "-c", _THREADS_CHECK, str(threads), raster_backend],
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-3000:]


# ------------------------------------------------------------------- API, shapes, errors


def test_shapes_dtypes_and_backgrounds():
    P, w, c, bg = random_scene(2, B=2, N=3)
    for dtype in (torch.float32, torch.float64):
        out = render_strokes(P.to(dtype), w, c, height=23, width=29)
        assert out.shape == (2, 3, 23, 29) and out.dtype == dtype and out.is_contiguous()
    out = render_strokes(P[0], w[0], c[0], height=23, width=29, background=bg[0])
    assert out.shape == (3, 23, 29)
    one = render_strokes(P, w, c, height=23, width=29, background=bg[:1])
    torch.testing.assert_close(
        one[1], render_strokes(P[1], w[1], c[1], height=23, width=29, background=bg[0])
    )
    grey = render_strokes(P, 2.0, height=23, width=29, background=0.5)
    rgb = render_strokes(
        P, 2.0, height=23, width=29, background=torch.tensor([0.5, 0.5, 0.5], dtype=F64)
    )
    torch.testing.assert_close(grey, rgb)


def test_no_strokes_returns_the_background():
    bg = torch.rand(2, 3, 5, 6, dtype=F64)
    out = render_strokes(torch.zeros(2, 0, 4, 2, dtype=F64), 1.0, height=5, width=6, background=bg)
    torch.testing.assert_close(out, bg)
    out = render_strokes(torch.zeros(0, 4, 2), 1.0, height=5, width=6)
    assert out.shape == (3, 5, 6) and (out == 1).all()


def test_one_pixel_canvas_and_odd_sizes():
    P = torch.tensor([[[0.5, 0.5], [0.5, 0.5], [0.5, 0.5], [0.5, 0.5]]], dtype=F64)
    torch.testing.assert_close(render_strokes(P, 2.0, height=1, width=1),
                               render_strokes_reference(P, 2.0, height=1, width=1))  # fmt: skip
    P = torch.tensor([[[1.0, 1.0], [30.0, 2.0], [2.0, 20.0], [33.0, 21.0]]], dtype=F64)
    torch.testing.assert_close(render_strokes(P, 2.0, height=21, width=35),
                               render_strokes_reference(P, 2.0, height=21, width=35), atol=1e-10, rtol=0)  # fmt: skip


def test_forward_saves_nothing_per_pixel_and_stroke(raster_backend):
    """What the forward keeps for backward scales with pieces and tile pairs, not pixels x strokes."""
    g = torch.Generator().manual_seed(0)
    N, H = 300, 128
    P = (torch.rand(1, N, 4, 2, generator=g) * H).requires_grad_()
    out = render_strokes(P, 1.5, height=H, width=H)
    ctx = out.grad_fn
    kept_tensors = list(ctx.saved_tensors)
    if raster_backend == "numba":
        # piece table, tile offsets, (tile, piece) entries: numpy arrays
        kept_tensors += [torch.from_numpy(a) for a in ctx.tables]
        slots = ctx.tables[3].shape[0] * 16  # the (entry, pixel) candidates the search visits
    else:
        for obj in (ctx.bins, ctx.geo, ctx.pix):
            for v in vars(obj).values():
                kept_tensors += [
                    x for x in (v if isinstance(v, tuple) else (v,)) if torch.is_tensor(x)
                ]
        slots = ctx.bins.num_pairs * 16  # the (pair, pixel) slots the search runs over
    # count each storage once (views of one tensor are one)
    kept = sum({t.data_ptr(): t.numel() * t.element_size() for t in kept_tensors}.values())
    dense = N * H * H * 4  # one float per pixel and stroke
    # ~7x less here (300 long strokes, 16 layers per tile on average); per pixel and stroke it
    # would be >= 1x. Per-piece and per-pair tables and O(image) pixel indices are all it keeps:
    # no tensor is as long as the candidate slots the search runs over.
    assert kept < dense / 5, (kept, dense)
    assert max(t.numel() for t in kept_tensors if t.dim()) < slots / 1.5, slots


def _err(call, exc, match):
    with pytest.raises(exc, match=match):
        call()


@pytest.mark.parametrize(
    "kwargs, exc, match",
    [
        (dict(points=torch.zeros(3, 4, 3)), ValueError, r"points must have shape"),
        (
            dict(points=torch.zeros(2, 3, 4, 2), widths=torch.ones(3, 2)),
            ValueError,
            r"widths must have shape",
        ),
        (
            dict(points=torch.zeros(2, 3, 4, 2), colors=torch.ones(2, 4, 4)),
            ValueError,
            r"colors must have shape",
        ),
        (dict(colors=torch.ones(3, 3)), ValueError, r"add an alpha column"),
        (dict(points=torch.full((3, 4, 2), math.nan)), ValueError, r"points must be finite"),
        (dict(points=torch.full((3, 4, 2), math.inf)), ValueError, r"points must be finite"),
        (dict(widths=-1.0), ValueError, r"widths must be >= 0"),
        (dict(widths=torch.tensor([1.0, math.nan, 1.0])), ValueError, r"widths must be finite"),
        (dict(colors=torch.full((3, 4), 1.5)), ValueError, r"colors must lie in \[0.0, 1.0\]"),
        (dict(height=0), ValueError, r"height must be >= 1"),
        (dict(width=2.5), TypeError, r"width must be an int"),
        (dict(points=torch.zeros(3, 4, 2, dtype=torch.float16)), TypeError, r"half precision"),
        (dict(points=torch.zeros(3, 4, 2, dtype=torch.int64)), TypeError, r"float32 or float64"),
        (dict(points=[[0.0, 0.0]] * 4), TypeError, r"points must be a torch.Tensor"),
        (dict(background=torch.ones(3, 5, 5)), ValueError, r"background must be"),
        (dict(background=torch.full((3,), math.nan)), ValueError, r"background must be finite"),
        (dict(background="white"), TypeError, r"background must be a torch.Tensor"),
        (dict(background=5.0), ValueError, r"background must be a grey level in \[0, 1\].*5\.0"),
        (dict(background=-0.25), ValueError, r"background must be a grey level in \[0, 1\]"),
        (dict(background=math.nan), ValueError, r"background must be a grey level .*nan"),
        (
            dict(background=torch.tensor([0.5, 1.2, 0.0])),
            ValueError,
            r"background must lie in \[0.0, 1.0\], got values in \[0, 1.2\]",
        ),
        (dict(background=torch.tensor(-1.0)), ValueError, r"background must lie in \[0.0, 1.0\]"),
        (
            dict(points=torch.zeros(3, 4, 2, device="meta")),
            ValueError,
            r"points are on the meta device, which holds shapes but no values",
        ),
    ],
)
def test_bad_input(kwargs, exc, match):
    args = dict(points=torch.rand(3, 4, 2) * 10, widths=1.0, colors=None, height=10, width=12)
    args.update(kwargs)
    _err(
        lambda: render_strokes(args.pop("points"), args.pop("widths"), args.pop("colors"), **args),
        exc,
        match,
    )


def test_background_range_is_checked_by_the_reference_and_its_ends_are_accepted():
    """[0, 1] is the range of a grey level or colour (the output of 5.0 reached 5): the reference
    shares the check, and the ends themselves render as black and white."""
    P = torch.tensor([[[2.0, 5.0], [4.0, 5.0], [6.0, 5.0], [8.0, 5.0]]], dtype=F64)
    with pytest.raises(ValueError, match=r"background must be a grey level in \[0, 1\]"):
        render_strokes_reference(P, 1.0, height=10, width=12, background=5.0)
    with pytest.raises(ValueError, match=r"points are on the meta device"):
        render_strokes_reference(P.to("meta"), 1.0, height=10, width=12)
    for level in (0.0, 1.0, torch.tensor([0.0, 1.0, 0.0], dtype=F64)):
        img = render_strokes(P, 1.0, height=10, width=12, background=level)
        want = torch.as_tensor(level, dtype=F64).expand(3).reshape(3, 1)
        torch.testing.assert_close(img[:, 0, :], want.expand(3, 12))  # the row far from the line


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")
def test_cuda_matches_cpu():
    P, w, c, bg = random_scene(9, dtype=torch.float32)
    cpu = render_strokes(P, w, c, height=23, width=29, background=bg)
    gpu = render_strokes(P.cuda(), w.cuda(), c.cuda(), height=23, width=29, background=bg.cuda())
    assert gpu.device.type == "cuda"
    torch.testing.assert_close(gpu.cpu(), cpu, atol=1e-4, rtol=0)

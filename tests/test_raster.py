"""The fast rasterizer against its executable specification, finite differences and geometry."""

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from vecsketch import render_strokes, render_strokes_reference
from vecsketch.bezier import closest_point
from vecsketch.raster import FILTER_RADIUS, coverage
from vecsketch.raster.profile import BOX_WIDTHS

F64 = torch.float64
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


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")
def test_cuda_matches_cpu():
    P, w, c, bg = random_scene(9, dtype=torch.float32)
    cpu = render_strokes(P, w, c, height=23, width=29, background=bg)
    gpu = render_strokes(P.cuda(), w.cuda(), c.cuda(), height=23, width=29, background=bg.cuda())
    assert gpu.device.type == "cuda"
    torch.testing.assert_close(gpu.cpu(), cpu, atol=1e-4, rtol=0)

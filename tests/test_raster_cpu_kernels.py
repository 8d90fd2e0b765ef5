"""The compiled CPU kernels (numba): their search, determinism, and the backend switch.

Values and gradients against the reference are covered by test_raster.py, which runs every test
on both backends; here are the properties only this path has.
"""

import math
import os
import subprocess
import sys

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import vecsketch.raster as vr
from vecsketch import render_strokes
from vecsketch.bezier import closest_point
from vecsketch.raster import FILTER_RADIUS

K = pytest.importorskip("vecsketch.raster.cpu_kernels", reason="numba is not installed")
np = pytest.importorskip("numpy")
F64 = torch.float64


def _knots(seed, S=120, size=60.0):
    """Strokes from tiny knots (curvier than their width) to long curves."""
    g = torch.Generator().manual_seed(seed)
    start = torch.rand(S, 1, 2, generator=g, dtype=F64) * size
    spread = torch.tensor([1.0, 3.0, 8.0, 20.0], dtype=F64).repeat(S // 4 + 1)[:S, None, None]
    steps = (torch.rand(S, 3, 2, generator=g, dtype=F64) * 2 - 1) * spread
    P = torch.cat([start, start + steps.cumsum(1)], 1)
    w = torch.rand(S, generator=g, dtype=F64) * 4
    return P, w


@pytest.mark.parametrize("seed", [7, 8])
def test_search_is_exact_per_stroke_and_pixel(seed):
    """Every (tile, stroke) pair's per-pixel distance, the minimum over the stroke's pieces,
    equals the robust closest point of the whole stroke wherever the stroke reaches."""
    P, w = _knots(seed)
    S, H = P.shape[0], 64
    reach = (0.5 * w + FILTER_RADIUS).numpy()
    geo, stroke = K._split_strokes(P.numpy(), reach, H, H)
    tile_start, entry = K._bin_pieces(geo, stroke, reach, S, 1, H, H)
    lanes, d2, ss = np.empty((K._LANES, 16)), np.empty(16), np.empty(16)
    qs, ks, ds = [], [], []
    for tile in range(tile_start.shape[0] - 1):
        _, y0, x0 = K._tile_origin(tile, H // 4, H // 4)
        best = {}
        for e in range(tile_start[tile], tile_start[tile + 1]):
            p = entry[e]
            K._entry_distances(geo, p, x0, y0, lanes, d2, ss)
            k = int(stroke[p])
            best[k] = np.minimum(best.get(k, np.full(16, np.inf)), d2)
        for k, b in best.items():
            i = np.arange(16)
            qs.append(np.stack([x0 + (i & 3) + 0.5, y0 + (i >> 2) + 0.5], -1))
            ks.append(np.full(16, k))
            ds.append(b)
    q = torch.from_numpy(np.concatenate(qs))
    k = torch.from_numpy(np.concatenate(ks))
    d = torch.from_numpy(np.concatenate(ds)).sqrt()
    ref = closest_point(P[k], q).distance
    inside = ref < torch.from_numpy(reach)[k]
    assert inside.sum() > 1000
    # inside reach no candidate may be culled (inf) or land on a worse local minimum
    err = (d - ref)[inside].abs().max().item()
    assert err < 1e-9, err


@given(
    pts=st.lists(st.floats(-5, 25, allow_nan=False), min_size=8, max_size=8),
    width=st.floats(0.0, 6.0),
)
def test_search_matches_closest_point_property(pts, width):
    """Hypothesis over single strokes (cusps, loops, dots, collinear) on a 20x20 canvas."""
    P = torch.tensor(pts, dtype=F64).view(1, 4, 2)
    reach = np.array([0.5 * width + FILTER_RADIUS])
    geo, stroke = K._split_strokes(P.numpy(), reach, 20, 20)
    tile_start, entry = K._bin_pieces(geo, stroke, reach, 1, 1, 20, 20)
    lanes, d2, ss = np.empty((K._LANES, 16)), np.empty(16), np.empty(16)
    for tile in range(tile_start.shape[0] - 1):
        _, y0, x0 = K._tile_origin(tile, 5, 5)
        best = np.full(16, np.inf)
        for e in range(tile_start[tile], tile_start[tile + 1]):
            K._entry_distances(geo, entry[e], x0, y0, lanes, d2, ss)
            best = np.minimum(best, d2)
        i = np.arange(16)
        q = torch.from_numpy(np.stack([x0 + (i & 3) + 0.5, y0 + (i >> 2) + 0.5], -1))
        ref = closest_point(P.expand(16, 4, 2), q).distance.numpy()
        inside = ref < reach[0]
        assert np.all(np.abs(np.sqrt(best[inside]) - ref[inside]) < 1e-7)


def _scene(seed=3, B=3, N=40, H=37, W=41):
    g = torch.Generator().manual_seed(seed)
    P = torch.rand(B, N, 4, 2, generator=g, dtype=F64) * torch.tensor([W, H], dtype=F64)
    w = torch.rand(B, N, generator=g, dtype=F64) * 3
    c = torch.rand(B, N, 4, generator=g, dtype=F64)
    return P, w, c, H, W


def _render_and_grads(P, w, c, H, W):
    P, w, c = (x.clone().requires_grad_() for x in (P, w, c))
    out = render_strokes(P, w, c, height=H, width=W, background=0.3)
    g = torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view_as(out)
    return (out, *torch.autograd.grad((out * g).sum(), (P, w, c)))


def test_results_do_not_depend_on_the_thread_count():
    """Tiles run in parallel; gradients are summed per stroke in a fixed order afterwards."""
    previous_backend = vr.set_backend("numba")
    previous = torch.get_num_threads()
    try:
        results = []
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            results.append(_render_and_grads(*_scene()))
    finally:
        torch.set_num_threads(previous)
        vr.set_backend(previous_backend)
    for other in results[1:]:
        for a, b in zip(results[0], other, strict=True):
            torch.testing.assert_close(a, b, atol=0, rtol=0)


def test_numba_and_torch_backends_agree():
    P, w, c, H, W = _scene(seed=5)
    previous = vr.set_backend("numba")
    try:
        compiled = _render_and_grads(P, w, c, H, W)
        vr.set_backend("torch")
        tensor = _render_and_grads(P, w, c, H, W)
    finally:
        vr.set_backend(previous)
    for name, a, b in zip(["image", "points", "widths", "colors"], compiled, tensor, strict=True):
        torch.testing.assert_close(a, b, atol=1e-9 * (1 + b.abs().max().item()), rtol=0, msg=name)


def test_backend_switch_and_errors():
    previous = vr.set_backend("torch")
    try:
        assert vr.get_backend() == "torch"
        with pytest.raises(ValueError, match="backend must be one of"):
            vr.set_backend("cuda")
        assert vr.get_backend() == "torch"  # a bad name changes nothing
        P = (torch.rand(1, 2, 4, 2, dtype=F64) * 10).requires_grad_()
        out = render_strokes(P, 1.0, height=10, width=10)
        assert type(out.grad_fn).__name__.startswith("RenderStrokesFunction")
        vr.set_backend("numba")
        out = render_strokes(P, 1.0, height=10, width=10)
        assert type(out.grad_fn).__name__.startswith("CompiledRenderStrokesFunction")
    finally:
        vr.set_backend(previous)


def test_missing_numba_falls_back_or_says_how_to_install():
    """Without numba, 'auto' uses the tensor path and 'numba' names the extra to install."""
    code = """
import sys
sys.modules["numba"] = None  # what an absent package looks like to import
import torch, vecsketch.raster as vr
from vecsketch import render_strokes
P = torch.rand(1, 2, 4, 2, dtype=torch.float64).requires_grad_()
vr.set_backend("auto")
out = render_strokes(P * 10, 1.0, height=10, width=10)
assert type(out.grad_fn).__name__.startswith("RenderStrokesFunction"), out.grad_fn
vr.set_backend("numba")
try:
    render_strokes(P * 10, 1.0, height=10, width=10)
except ImportError as err:
    assert "vecsketch[fast]" in str(err), err
    print("ok")
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


def test_numba_backend_rejects_other_devices():
    previous = vr.set_backend("numba")
    try:
        P = torch.rand(2, 4, 2, device="meta")
        with pytest.raises(ValueError, match="CPU tensors only"):
            vr.api._function(P.device)
    finally:
        vr.set_backend(previous)


def test_environment_variable_sets_the_backend():
    code = """
import torch, vecsketch.raster as vr
from vecsketch import render_strokes
print(vr.get_backend())
try:
    render_strokes(torch.rand(1, 4, 2), 1.0, height=4, width=4)
except ValueError as err:
    print(err)
"""
    for value, first in (("torch", "torch"), ("fastest", "fastest")):
        env = dict(os.environ, VECSKETCH_RASTER_BACKEND=value)
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
        lines = proc.stdout.strip().splitlines()
        assert lines[0] == first, proc.stderr
        # a bad value is reported, naming the variable, at the first render
        assert (len(lines) == 2 and "VECSKETCH_RASTER_BACKEND" in lines[1]) == (value == "fastest")


# ------------------------------------------------- the rules both backends share, compiled


def _edge_pieces(seed, n=400):
    """(M, 4, 2) pieces: random knots, dots, dots at the tolerance, repeated control points,
    closed chords, exact 45-degree tangents, straight lines, huge and tiny coordinates."""
    g = torch.Generator().manual_seed(seed)
    start = (torch.rand(n, 1, 2, generator=g, dtype=F64) * 2 - 1) * 10.0 ** torch.randint(
        -3, 31, (n, 1, 1), generator=g
    ).to(F64)
    scale = 10.0 ** torch.randint(-14, 6, (n, 1, 1), generator=g).to(F64)
    steps = (torch.rand(n, 3, 2, generator=g, dtype=F64) * 2 - 1) * scale
    P = torch.cat([start, start + steps.cumsum(1)], 1)
    size = P.abs().amax(dim=(1, 2))
    k = torch.arange(n) % 8
    P[k == 1] = P[k == 1][:, :1].expand(-1, 4, -1)  # a dot
    # a polygon of length exactly about DOT_TOLERANCE * (size + 1), either side of it
    tol = (K.pieces.DOT_TOLERANCE * (size + 1.0))[:, None]
    side = torch.tensor([1 - 1e-15, 1.0, 1 + 1e-15], dtype=F64).repeat(n)[:n, None]
    x = P[:, :1, 0] + torch.tensor([0.0, 1.0, 2.0, 3.0], dtype=F64) * (tol * side / 3)
    line = torch.stack([x, P[:, :1, 1].expand(-1, 4)], -1)
    P[k == 2] = line[k == 2]
    P[k == 3, 1] = P[k == 3, 0]  # a zero first step
    P[k == 4, 3] = P[k == 4, 0]  # a closed chord
    diag = torch.tensor([[0.0, 0.0], [1.0, 1.0], [2.0, 1.0], [3.0, 0.0]], dtype=F64)
    P[k == 5] = P[k == 5, :1] + diag * scale[k == 5]  # tangents at exactly 45 degrees
    P[k == 6] = (
        P[k == 6, :1] + torch.tensor([0.0, 1.0, 2.0, 3.0], dtype=F64)[:, None] * steps[k == 6, :1]
    )  # a straight line
    return P


def test_compiled_rules_decide_as_the_tensor_rules():
    """pieces.is_dot, box_meets_canvas and box_within are one definition each, compiled by
    numba for the kernels: the same decisions on random and edge-case inputs."""
    from vecsketch.raster import pieces as Pc

    g = torch.Generator().manual_seed(0)
    size = 10.0 ** (torch.rand(600, generator=g, dtype=F64) * 50 - 20)
    size[:5] = torch.tensor([0.0, 1e-300, 1.0, 1e30, 1e308], dtype=F64)
    at = Pc.DOT_TOLERANCE * (size + 1.0)
    poly = torch.cat([at, torch.nextafter(at, at + 1), torch.nextafter(at, at - 1), at * 0,
                      at * torch.rand(600, generator=g, dtype=F64) * 2])  # fmt: skip
    size = size.repeat(5)
    want = Pc.is_dot(poly, size)
    got = torch.tensor([K._is_dot(p, s) for p, s in zip(poly.tolist(), size.tolist(), strict=True)])
    assert torch.equal(got, want) and 0 < int(want.sum()) < want.numel()

    H, W = 13, 17
    edges = torch.tensor([0.5, -0.5, W - 0.5, H - 0.5, W + 0.5, 0.0, -1e30, 1e30], dtype=F64)
    lo = torch.cat([edges[torch.randint(0, 8, (2000, 2), generator=g)],
                    (torch.rand(2000, 2, generator=g, dtype=F64) * 2 - 0.5) * W])  # fmt: skip
    hi = lo + torch.cat([torch.zeros(2000, 2, dtype=F64), torch.rand(2000, 2, generator=g) * 9])
    margin = torch.tensor([0.0, 1.0, 7.5, 1e31], dtype=F64).repeat(1000)
    want = Pc.box_meets_canvas(lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1], H, W)
    got = [K._box_meets_canvas(*b, H, W) for b in torch.cat([lo, hi], 1).tolist()]
    assert torch.equal(torch.tensor(got), want) and 0 < int(want.sum()) < want.numel()
    want = Pc.box_within(lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1], margin, H, W)
    got = [K._box_within(*b, m, H, W) for b, m in zip(torch.cat([lo, hi], 1).tolist(),
                                                      margin.tolist(), strict=True)]  # fmt: skip
    assert torch.equal(torch.tensor(got), want) and 0 < int(want.sum()) < want.numel()


@pytest.mark.parametrize("seed", [0, 1])
def test_split_and_tight_decisions_agree_with_the_tensor_path(seed):
    """The simplicity test (cone, dots) and the tight flag exist twice (tensor and per-piece
    loops) on shared constants: the same decisions on random and edge-case pieces."""
    from vecsketch.bezier import power_coefficients
    from vecsketch.raster import pieces as Pc

    P = _edge_pieces(seed)
    for max_len in (2.0 * Pc.PIECE_LENGTH, math.inf):
        want = Pc._needs_split(P, max_len)
        got = torch.tensor([K._needs_split(C, max_len) for C in P.numpy()])
        assert torch.equal(got, want), (got != want).nonzero()
    assert 0 < int(want.sum()) < want.numel()
    g = torch.Generator().manual_seed(seed)
    reach = 10.0 ** (torch.rand(P.shape[0], generator=g, dtype=F64) * 6 - 2)
    non_simple = torch.rand(P.shape[0], generator=g) < 0.2
    want = Pc._tight(P, power_coefficients(P), reach, non_simple)
    geo = np.empty((1, K.NGEO))
    got = []
    for C, r, ns in zip(P.numpy(), reach.tolist(), non_simple.tolist(), strict=True):
        K._emit(geo, 0, C, 0.0, 1.0, r, ns)
        got.append(geo[0, K._TIGHT] > 0.5)
    assert torch.equal(torch.tensor(got), want), (torch.tensor(got) != want).nonzero()
    assert 0 < int(want.sum()) < want.numel()

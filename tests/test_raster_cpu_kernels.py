"""The compiled CPU kernels (numba): their search, determinism, and the backend switch.

Values and gradients against the reference are covered by test_raster.py, which runs every test
on both backends; here are the properties only this path has.
"""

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
    geo, stroke = K._split_strokes(P.numpy(), reach)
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
    geo, stroke = K._split_strokes(P.numpy(), reach)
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

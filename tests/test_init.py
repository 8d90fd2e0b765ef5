"""Tests of vecsketch.init against independent truth: scipy for the XDoG filter, analytic edge
positions, exact softmax probabilities and sampling frequencies, known zoom factors for the
width rule, and an analytic affine motion for the warm-up."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from torch import nn

from vecsketch.init import (
    clip_saliency,
    cross_frame_init,
    fallback_saliency,
    framewise_init,
    otsu_threshold,
    random_walk_strokes,
    sample_points,
    sampling_probabilities,
    stroke_probability,
    stroke_widths,
    warmup,
    width_scale,
    xdog,
)


# --------------------------------------------------------------------------- XDoG
def _step(size=64, edge=32):
    im = torch.zeros(3, size, size, dtype=torch.float64)
    im[..., edge:] = 1.0
    return im


def test_xdog_matches_the_formula_computed_with_scipy():
    ndimage = pytest.importorskip("scipy.ndimage")
    g = torch.Generator().manual_seed(0)
    im = torch.rand(3, 40, 48, generator=g, dtype=torch.float64)
    grey = (0.2125 * im[0] + 0.7154 * im[1] + 0.0721 * im[2]).numpy()
    d = ndimage.gaussian_filter(grey, 0.8, mode="nearest") - 0.98 * ndimage.gaussian_filter(
        grey, 8.0, mode="nearest"
    )
    ref = np.where(d >= -0.1, 1.0, 1.0 + np.tanh(200.0 * (d + 0.1)))
    assert np.allclose(xdog(im).numpy(), ref, atol=1e-10)


def test_xdog_step_edge_marks_the_dark_side_next_to_the_edge():
    out = xdog(_step())
    assert torch.allclose(out, out[:1].expand_as(out))  # a vertical edge: rows are equal
    row = out[0]
    ink = (row < 0.5).nonzero().flatten().tolist()
    # Ink is one contiguous band ending right at the edge (x = 32) on the dark side; its width is
    # where 0.98 * Phi(-d / 8) > 0.1 (d from the edge), about 10 pixels.
    assert ink == list(range(ink[0], 32)) and 20 <= ink[0] <= 24
    assert bool((row[32:] == 1).all()) and bool((row[:18] == 1).all())


def test_xdog_disc_ring_inside_a_dark_disc():
    size, r = 80, 20.0
    ys, xs = torch.meshgrid(torch.arange(size) + 0.5, torch.arange(size) + 0.5, indexing="ij")
    dist = ((xs - 40) ** 2 + (ys - 40) ** 2).sqrt()
    im = (dist > r).to(torch.float64)  # white page, black disc
    out = xdog(im)
    ink = out < 0.5
    assert bool((dist[ink] <= r + 0.5).all())  # never on the bright side
    assert bool((dist[ink] >= r - 13).all())  # a ring hugging the boundary
    ring = (dist > r - 2) & (dist < r - 0.5)
    assert bool(ink[ring].all())
    assert float(out[40, 40]) == 1.0  # the disc's centre is far enough from any edge


def test_xdog_polarity_shapes_and_dtypes():
    assert bool((xdog(torch.full((3, 16, 16), 0.7)) == 1).all())  # no edges: all paper
    x = torch.rand(2, 3, 16, 20)
    assert xdog(x).shape == (2, 16, 20) and xdog(x).dtype == torch.float32
    assert xdog(x[0]).shape == (16, 20)
    assert xdog(x[0, 0].double()).dtype == torch.float64
    ref = xdog(_step(), variant="clipasso")
    assert set(ref.unique().tolist()) <= {0.0, 1.0}
    with pytest.raises(TypeError, match="image"):
        xdog(torch.zeros(3, 8, 8, dtype=torch.uint8))
    with pytest.raises(ValueError, match="image"):
        xdog(torch.zeros(5, 8, 8))
    with pytest.raises(ValueError, match="variant"):
        xdog(x, variant="other")


# --------------------------------------------------------------------------- sampling
def _otsu_variances(v: np.ndarray, bins: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """skimage's definition, written out: for every bin centre t, the between-class variance
    w0 w1 (mu0 - mu1)^2 of the classes {bins <= t} and {bins > t} of a ``bins``-bin histogram
    over [min, max]. Returns (centres[:-1], variances)."""
    hist, edges = np.histogram(v, bins=bins, range=(v.min(), v.max()))
    centres = (edges[:-1] + edges[1:]) / 2
    var = np.zeros(bins - 1)
    for i in range(bins - 1):
        a, b = hist[: i + 1], hist[i + 1 :]
        if a.sum() and b.sum():
            mu0 = (a * centres[: i + 1]).sum() / a.sum()
            mu1 = (b * centres[i + 1 :]).sum() / b.sum()
            var[i] = a.sum() * b.sum() * (mu0 - mu1) ** 2
    return centres[:-1], var


@given(st.integers(0, 2**31 - 1), st.floats(0.05, 0.45), st.floats(0.55, 0.95))
def test_otsu_threshold_matches_the_definition(seed, low, high):
    g = np.random.default_rng(seed)
    v = np.concatenate([g.normal(low, 0.05, 300), g.normal(high, 0.05, 200)])
    got = float(otsu_threshold(torch.from_numpy(v)[None])[0])
    centres, var = _otsu_variances(v)
    i = int(np.argmin(np.abs(centres - got)))
    assert abs(centres[i] - got) < 1e-9  # a bin centre...
    # ...of the largest between-class variance (empty bins between the modes tie exactly)
    assert var[i] == pytest.approx(var.max(), rel=1e-9)
    row = torch.tensor([[0.1, 0.2, 0.8, 0.9, 0.85, 0.15]], dtype=torch.float64)
    t = float(otsu_threshold(row)[0])
    assert 0.2 <= t < 0.8  # the gap between the two groups (it gave 0.10)


def test_sampling_probabilities_are_the_tempered_softmax_of_positive_pixels():
    m = torch.zeros(6, 7, dtype=torch.float64)
    m[0, :4] = 1.0
    m[3, 2:5] = 0.5
    p = sampling_probabilities(m, temperature=0.3)
    z = 4 * math.exp(1 / 0.3) + 3 * math.exp(0.5 / 0.3)
    assert float(p[0, 0]) == pytest.approx(math.exp(1 / 0.3) / z)
    assert float(p[3, 3]) == pytest.approx(math.exp(0.5 / 0.3) / z)
    assert float(p[m == 0].sum()) == 0.0 and float(p.sum()) == pytest.approx(1.0)


def test_sampling_frequencies_follow_the_temperature():
    m = torch.zeros(8, 8)
    m[0, :4] = 1.0  # group A
    m[5, :4] = 0.5  # group B
    g = torch.Generator().manual_seed(0)
    for tau in (0.3, 1.0):
        trials = 3000
        hits = 0
        for _ in range(trials):
            pt = sample_points(m, 1, temperature=tau, generator=g)
            hits += int(pt[0, 1] < 1.0)
        expect = math.exp(1 / tau) / (math.exp(1 / tau) + math.exp(0.5 / tau))
        sd = math.sqrt(expect * (1 - expect) / trials)
        assert abs(hits / trials - expect) < 4 * sd, (tau, hits / trials, expect)


@given(st.integers(0, 2**31 - 1), st.integers(1, 30))
def test_samples_are_distinct_allowed_pixel_centres(seed, n):
    g = torch.Generator().manual_seed(seed)
    m = torch.rand(9, 11, generator=g)
    m[m < 0.5] = 0.0
    n = min(n, int((m > 0).sum()))
    if n == 0:
        return
    pts = sample_points(m, n, generator=g)
    assert pts.shape == (n, 2)
    j, i = pts[:, 0] - 0.5, pts[:, 1] - 0.5
    assert torch.equal(j, j.round()) and torch.equal(i, i.round())
    assert bool((m[i.long(), j.long()] > 0).all())
    assert len({(float(a), float(b)) for a, b in pts}) == n  # without replacement


def test_sampling_every_allowed_pixel_and_bad_input():
    m = torch.zeros(4, 4)
    m[1, 1] = m[2, 3] = m[0, 2] = 0.2
    pts = sample_points(m, 3)
    assert sorted(map(tuple, pts.tolist())) == [(1.5, 1.5), (2.5, 0.5), (3.5, 2.5)]
    with pytest.raises(ValueError, match="n=4"):
        sample_points(m, 4)
    with pytest.raises(ValueError, match="prob_map"):
        sample_points(-m, 1)
    with pytest.raises(ValueError, match="temperature"):
        sample_points(m, 1, temperature=0.0)
    with pytest.raises(ValueError, match="prob_map"):
        sample_points(m[None], 1)
    with pytest.raises(TypeError, match="n"):
        sample_points(m, 1.5)


# --------------------------------------------------------------------------- saliency
class TinyViT(nn.Module):
    """Stand-in ViT tower: CLS attention is a softmax of each 8x8 patch's brightness."""

    layer_names = tuple(f"block{i}" for i in range(3)) + ("embedding",)
    input_resolution = 32

    def __init__(self):
        super().__init__()
        self.w = nn.Parameter(torch.ones(()))

    def cls_attention(self, images):
        patches = torch.nn.functional.avg_pool2d(images.mean(1, keepdim=True), 8).flatten(1)
        att = torch.softmax(20.0 * self.w * patches, dim=-1)  # (B, 16)
        return att[:, None, None].expand(-1, 3, 2, -1)


def test_clip_saliency_peaks_where_the_attention_is():
    im = torch.zeros(3, 64, 64)
    im[:, 16:32, 48:64] = 1.0  # patch (row 1, col 3) of the 4x4 grid at 32 px
    sal = clip_saliency(im, TinyViT())
    assert sal.shape == (64, 64) and float(sal.min()) == 0.0 and float(sal.max()) == 1.0
    iy, ix = divmod(int(sal.argmax()), 64)
    assert 16 <= iy < 32 and 48 <= ix < 64
    batch = clip_saliency(im.expand(2, 3, 64, 64), TinyViT(), mask=torch.ones(64, 64))
    assert batch.shape == (2, 64, 64) and torch.allclose(batch[0], sal, atol=1e-6)
    with pytest.raises(TypeError, match="cls_attention"):
        clip_saliency(im, nn.Linear(2, 2))


def test_fallback_saliency_prefers_structure_and_respects_the_mask():
    g = torch.Generator().manual_seed(0)
    im = torch.full((3, 64, 64), 0.5)
    im[:, 8:24, 8:24] = torch.rand(16, 16, generator=g)  # textured square, flat elsewhere
    sal = fallback_saliency(im)
    assert sal.shape == (64, 64) and float(sal.max()) == 1.0
    assert float(sal[16, 16]) > 0.8 and float(sal[50, 50]) < 0.05
    mask = torch.zeros(64, 64)
    mask[:, 32:] = 1.0
    im2 = im.clone()
    im2[:, 40:56, 40:56] = torch.rand(16, 16, generator=g)
    masked = fallback_saliency(im2, mask)
    assert float(masked[16, 16]) < 1e-3 and float(masked[48, 48]) > 0.5
    with pytest.raises(ValueError, match="mask"):
        fallback_saliency(im, torch.ones(3, 3))


# --------------------------------------------------------------------------- strokes
def test_random_walk_strokes():
    starts = torch.tensor([[10.5, 20.5], [3.5, 4.5]])
    s = random_walk_strokes(
        starts, height=100, width=200, generator=torch.Generator().manual_seed(0)
    )
    assert s.shape == (2, 4, 2) and torch.equal(s[:, 0], starts)
    step = (s[:, 1:] - s[:, :-1]).abs()
    assert bool((step[..., 0] <= 0.025 * 200).all()) and bool((step[..., 1] <= 0.025 * 100).all())
    s2 = random_walk_strokes(
        starts, height=100, width=200, generator=torch.Generator().manual_seed(0)
    )
    assert torch.equal(s, s2)
    with pytest.raises(ValueError, match="starts"):
        random_walk_strokes(torch.zeros(2, 3), height=4, width=4)


def _clip(t=3, size=48):
    g = torch.Generator().manual_seed(0)
    frames = torch.full((t, 3, size, size), 0.9)
    masks = torch.zeros(t, size, size)
    for i in range(t):
        x0 = 8 + 4 * i
        frames[i, :, 12:36, x0 : x0 + 20] = 0.2 * torch.rand(3, 24, 20, generator=g)
        masks[i, 10:38, x0 - 2 : x0 + 22] = 1.0
    return frames, masks


def test_cross_frame_init_shapes_sources_and_propagation():
    frames, masks = _clip()
    g = torch.Generator().manual_seed(1)
    src, src_frames, points = cross_frame_init(frames, 12, masks=masks, generator=g)
    assert src.shape == (12, 4, 2) and src_frames.shape == (12,) and points.shape == (3, 12, 4, 2)
    assert src_frames.dtype == torch.int64 and bool(((src_frames >= 0) & (src_frames < 3)).all())
    assert torch.equal(points, src[None].expand(3, 12, 4, 2))
    assert points.data_ptr() != src.data_ptr()
    prob = stroke_probability(frames, masks=masks)
    j, i = (src[:, 0, 0] - 0.5).long(), (src[:, 0, 1] - 0.5).long()
    assert bool((prob[src_frames, i, j] > 0).all())  # each source on an allowed pixel
    again = cross_frame_init(frames, 12, masks=masks, generator=torch.Generator().manual_seed(1))
    assert all(torch.equal(a, b) for a, b in zip(again, (src, src_frames, points), strict=True))


def test_cross_frame_init_saliency_options_and_framewise():
    frames, masks = _clip()
    sal = torch.zeros(3, 48, 48)
    sal[:, 20, 20] = 1.0
    sal[:, 30, 25] = 1.0
    src, fr, _ = cross_frame_init(frames, 2, saliency=sal, use_xdog=False)
    # every frame offers the same two pixels; two frames may both give the same one
    assert set(map(tuple, src[:, 0].tolist())) <= {(20.5, 20.5), (25.5, 30.5)}
    src1, fr1, _ = cross_frame_init(frames[:1], 2, saliency=sal[:1], use_xdog=False)
    assert sorted(map(tuple, src1[:, 0].tolist())) == [(20.5, 20.5), (25.5, 30.5)]
    called = []
    cross_frame_init(frames, 2, saliency=lambda im, m: called.append(m) or sal[0])
    assert len(called) == 3 and called[0] is None
    cross_frame_init(frames, 2, saliency=TinyViT())
    fw = framewise_init(frames, 5, masks=masks, generator=torch.Generator().manual_seed(0))
    assert fw.shape == (3, 5, 4, 2)
    assert not torch.equal(fw[0], fw[1])
    with pytest.raises(ValueError, match="frame 0"):
        cross_frame_init(frames, 3, saliency=sal, use_xdog=False)
    with pytest.raises(ValueError, match="masks"):
        cross_frame_init(frames, 2, masks=torch.ones(2, 48, 48))
    with pytest.raises(ValueError, match="frames"):
        cross_frame_init(frames * 2, 2)


# --------------------------------------------------------------------------- warm-up
def _affine_motion(t_count=5):
    ang = torch.tensor([0.05 * t for t in range(t_count)], dtype=torch.float64)
    sc = torch.tensor([1 + 0.04 * t for t in range(t_count)], dtype=torch.float64)
    c, s = sc * torch.cos(ang), sc * torch.sin(ang)
    a = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)  # (T, 2, 2)
    b = torch.stack([3.0 * torch.arange(t_count), -2.0 * torch.arange(t_count)], -1).double()
    a_inv = torch.linalg.inv(a)

    def mapping(xy, t):  # frame t pixel -> canonical (atlas) position
        ti = t.long()
        return torch.einsum("...ij,...j->...i", a_inv[ti].to(xy.dtype), xy - b[ti].to(xy.dtype))

    def inverse(uv, t):
        return torch.einsum("ij,...j->...i", a[t].to(uv.dtype), uv) + b[t].to(uv.dtype)

    return mapping, inverse


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_warmup_recovers_affine_correspondences(dtype):
    mapping, inverse = _affine_motion()
    g = torch.Generator().manual_seed(0)
    src = (torch.rand(6, 4, 2, generator=g, dtype=torch.float64) * 40 + 20).to(dtype)
    fr = torch.randint(0, 5, (6,), generator=g)
    points = src[None].expand(5, 6, 4, 2).clone()
    out = warmup(points, mapping, src, fr, steps=300, progress=False)
    uv = mapping(src.double(), fr.view(-1, 1).expand(6, 4))
    truth = torch.stack([inverse(uv, t) for t in range(5)])
    assert float((points.double() - truth).abs().max()) > 5  # there was something to fix
    assert float((out.double() - truth).abs().max()) < 0.05
    assert out.dtype == dtype and not out.requires_grad
    assert torch.equal(out[fr, torch.arange(6)], src)  # only the propagated copies move


def test_warmup_bad_input():
    mapping, _ = _affine_motion()
    with pytest.raises(ValueError, match="points"):
        warmup(torch.zeros(2, 3, 2), mapping, torch.zeros(3, 4, 2), torch.zeros(3).long())
    with pytest.raises(ValueError, match="lr"):
        warmup(
            torch.zeros(2, 3, 4, 2), mapping, torch.zeros(3, 4, 2), torch.zeros(3).long(), lr=0.0
        )


# --------------------------------------------------------------------------- width rule
@pytest.mark.parametrize("num_pairs", [None, 7])
@pytest.mark.parametrize("gamma", [3.0, 2.0])
def test_width_scale_paper_follows_the_zoom(num_pairs, gamma):
    g = torch.Generator().manual_seed(0)
    base = torch.rand(9, 2, generator=g, dtype=torch.float64) * 50
    zoom = torch.tensor([1.0, 1.5, 0.5, 2.0], dtype=torch.float64)
    centre = torch.tensor([25.0, 30.0], dtype=torch.float64)
    shift = torch.tensor([[0.0, 0.0], [5.0, -3.0], [-7.0, 2.0], [1.0, 1.0]], dtype=torch.float64)
    pts = centre + zoom.view(-1, 1, 1) * (base - centre) + shift[:, None]
    sc = width_scale(pts, gamma=gamma, num_pairs=num_pairs, generator=g)
    assert torch.allclose(sc, (zoom / zoom.max()) ** (1 / gamma), atol=1e-12)


def test_width_scale_paper_is_rotation_invariant_and_reference_is_an_area():
    base = torch.tensor([[0.0, 0.0], [3.0, 4.0]], dtype=torch.float64)
    rot = torch.tensor([[0.6, -0.8], [0.8, 0.6]], dtype=torch.float64)
    pts = torch.stack([base, base @ rot.T])
    assert torch.allclose(width_scale(pts), torch.ones(2, dtype=torch.float64))
    zoomed = torch.stack([base, 2 * base])
    g = torch.Generator().manual_seed(3)
    ref = width_scale(zoomed, method="reference", generator=g)
    assert torch.allclose(ref, torch.tensor([0.25 ** (1 / 3), 1.0], dtype=torch.float64))
    # With M = 2 every drawn pair is (0, 0) or (3, 4) apart, so D = c^2 * 12 / k^2 (c distinct
    # pairs) and the ratio between frames is the area ratio: zoom^2.
    ref_pts = torch.rand(1, 6, 2, dtype=torch.float64, generator=g) * 10
    z = torch.tensor([1.0, 3.0, 2.0], dtype=torch.float64).view(3, 1, 1)
    out = width_scale(
        ref_pts * z, method="reference", gamma=3.0, generator=torch.Generator().manual_seed(1)
    )
    assert torch.allclose(out, (z.flatten() / 3.0) ** (2 / 3), atol=1e-12)


def test_stroke_widths_and_bad_input():
    base = torch.rand(5, 4, 2, dtype=torch.float64) * 30
    pts = torch.stack([base, 2 * base])  # (T=2, N=5, 4, 2)
    w = stroke_widths(pts, 2.0)
    assert w.shape == (2, 5)
    assert torch.allclose(w[0], torch.full((5,), 2.0 * 0.5 ** (1 / 3), dtype=torch.float64))
    assert torch.allclose(w[1], torch.full((5,), 2.0, dtype=torch.float64))
    per = stroke_widths(pts, torch.arange(1.0, 6.0, dtype=torch.float64), control_point=None)
    assert torch.allclose(per[1], torch.arange(1.0, 6.0, dtype=torch.float64))
    with pytest.raises(ValueError, match="M >= 2"):
        width_scale(torch.zeros(3, 1, 2))
    with pytest.raises(ValueError, match="zero extent"):
        width_scale(torch.ones(3, 4, 2))
    with pytest.raises(ValueError, match="method"):
        width_scale(base[None, :, 0], method="area")
    with pytest.raises(ValueError, match="control_point"):
        stroke_widths(pts, 1.0, control_point=4)
    with pytest.raises(ValueError, match="width"):
        stroke_widths(pts, -1.0)


@given(st.lists(st.floats(0.2, 5.0), min_size=2, max_size=6), st.floats(1.0, 5.0))
def test_width_scale_zoom_property(zooms, gamma):
    base = torch.tensor([[0.0, 0.0], [10.0, 1.0], [3.0, 7.0], [-4.0, 2.0]], dtype=torch.float64)
    z = torch.tensor(zooms, dtype=torch.float64)
    sc = width_scale(z.view(-1, 1, 1) * base, gamma=gamma)
    assert torch.allclose(sc, (z / z.max()) ** (1 / gamma), atol=1e-10)
    assert float(sc.max()) == pytest.approx(1.0)


def test_clip_saliency_with_a_real_vit_tower():
    clip = pytest.importorskip("vecsketch.clip")
    try:
        tower = clip.create_visual("ViT-B/32")
    except Exception as exc:  # pragma: no cover - depends on the colleague's module state
        pytest.skip(f"vecsketch.clip.create_visual failed: {exc}")
    g = torch.Generator().manual_seed(0)
    im = torch.rand(3, 100, 120, generator=g)
    sal = clip_saliency(im, tower)
    assert sal.shape == (100, 120) and float(sal.min()) == 0.0 and float(sal.max()) == 1.0
    # Independent recomputation of CLIPasso's recipe from the raw attention.
    x = torch.nn.functional.interpolate(
        im[None], size=(224, 224), mode="bilinear", align_corners=False
    )
    att = tower.cls_attention(clip.normalize(x))  # (1, 12, 12, 49)
    grid = att.mean(dim=(1, 2)).view(1, 1, 7, 7)
    up = torch.nn.functional.interpolate(
        grid, size=(100, 120), mode="bicubic", align_corners=False
    )[0, 0]
    ref = (up - up.min()) / (up.max() - up.min())
    assert torch.allclose(sal, ref, atol=1e-5)

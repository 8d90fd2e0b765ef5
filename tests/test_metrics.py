"""Sketch-video metrics against independent truth on the synthetic clip and analytic scenes.

The synthetic clip's object moves by known affines A_t, so a "perfect" sketch is built by
placing strokes in the object's own coordinates u and drawing them at A_t u in frame t; its
flicker and jitter must vanish up to rasterisation, and perturbations with a known size must
show up with that size.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from vecsketch.clip import VisionTransformer
from vecsketch.data import synthetic_clip
from vecsketch.flow import compute_flow
from vecsketch.metrics import (
    METRICS,
    FlickerResult,
    JitterResult,
    Motion,
    canny_edges,
    canny_sketch,
    chamfer_fidelity,
    chamfer_from_masks,
    clip_similarity,
    dilate_masks,
    evaluate,
    flicker,
    format_table,
    motion_from_affine,
    motion_from_callable,
    motion_from_flow,
    stroke_jitter,
    warp,
)
from vecsketch.sketch_video import SketchVideo
from vecsketch.video import Clip

T, SIZE, N = 12, 96, 16
BLACK = torch.tensor([[0.0, 0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def clip() -> Clip:
    return synthetic_clip(frames=T, size=SIZE, seed=0)


@pytest.fixture(scope="module")
def strokes(clip):
    """Object coordinates u (N, 4, 2) of N strokes, all well inside the object.

    The outline's radius is at least ~0.59 (harmonics up to 0.26 over a 1/1.26 scale); centres
    within 0.25 and offsets within 0.14 per axis keep |u| <= 0.45, more than 2 px from the edge
    of a 29 px object even with the jitter added below.
    """
    g = torch.Generator().manual_seed(3)
    ang = torch.rand(N, generator=g, dtype=torch.float64) * 2 * math.pi
    rad = 0.25 * torch.rand(N, generator=g, dtype=torch.float64).sqrt()
    centre = torch.stack((rad * ang.cos(), rad * ang.sin()), -1)[:, None]
    return centre + (torch.rand(N, 4, 2, generator=g, dtype=torch.float64) * 2 - 1) * 0.14


def place(clip: Clip, u: torch.Tensor) -> torch.Tensor:
    """Control points (T, N, 4, 2) at A_t u, computed with numpy (independent of the module)."""
    a = clip.foreground_affine.numpy()
    out = np.einsum("tij,nkj->tnki", a[:, :, :2], u.numpy()) + a[:, None, None, :, 2]
    return torch.from_numpy(out)


def widths_for(clip: Clip, base: float = 2.0) -> torch.Tensor:
    """Widths that scale with the object (sqrt |det A_t|), so the perfect sketch is a true warp."""
    s = torch.linalg.det(clip.foreground_affine[:, :, :2]).abs().sqrt()
    return (base * s / s[0])[:, None].expand(-1, N).contiguous()


def render(clip: Clip, points: torch.Tensor, widths: torch.Tensor | None = None) -> torch.Tensor:
    w = widths_for(clip) if widths is None else widths
    video = SketchVideo(points.float(), w.float(), BLACK.expand(points.shape[1], 4),
                        clip.height, clip.width)  # fmt: skip
    return video.render()


@pytest.fixture(scope="module")
def perfect(clip, strokes):
    pts = place(clip, strokes)
    return pts, render(clip, pts)


@pytest.fixture(scope="module")
def noise(clip):
    g = torch.Generator().manual_seed(7)
    return torch.randn(T, N, 4, 2, generator=g, dtype=torch.float64)


@pytest.fixture(scope="module")
def affine_motion(clip) -> Motion:
    return motion_from_affine(clip)


# ----------------------------------------------------------------------------- building blocks


def test_warp_identity_and_integer_shift():
    img = torch.rand(2, 3, 10, 12, dtype=torch.float64)
    assert torch.allclose(warp(img, torch.zeros(2, 2, 10, 12, dtype=torch.float64)), img,
                          atol=1e-12)  # fmt: skip
    flow = torch.zeros(2, 10, 12, dtype=torch.float64)
    flow[0] = 3.0  # read 3 px to the right: out[:, j] = img[:, j + 3]
    out = warp(img, flow)
    assert torch.allclose(out[..., :-3], img[..., 3:], atol=1e-12)
    assert torch.all(out[..., -3:].abs() < 1e-12)  # zeros padding: no ink beyond the frame


def test_dilate_masks_is_a_disc():
    m = torch.zeros(1, 1, 21, 21, dtype=torch.bool)
    m[0, 0, 10, 10] = True
    d = dilate_masks(m, 4)[0, 0]
    i, j = np.mgrid[:21, :21]
    assert np.array_equal(d.numpy(), (i - 10) ** 2 + (j - 10) ** 2 <= 16)
    assert dilate_masks(m, 0) is m


def test_affine_fields_match_the_ground_truth(clip, affine_motion):
    a = clip.foreground_affine.numpy()
    a3 = np.concatenate([a, np.tile([[[0.0, 0.0, 1.0]]], (T, 1, 1))], axis=1)
    t, (i, j) = 4, (37, 51)
    y = np.array([j + 0.5, i + 0.5, 1.0])
    back = (a3[t] @ np.linalg.inv(a3[t + 1]) @ y)[:2] - y[:2]
    fwd = (a3[t + 1] @ np.linalg.inv(a3[t]) @ y)[:2] - y[:2]
    assert np.allclose(affine_motion.backward[t, :, i, j].double().numpy(), back, atol=1e-4)
    assert np.allclose(affine_motion.forward[t, :, i, j].double().numpy(), fwd, atol=1e-4)
    assert affine_motion.backward.shape == (T - 1, 2, SIZE, SIZE)
    assert affine_motion.backward.dtype == clip.frames.dtype


def test_composite_layer_uses_the_camera_off_the_object():
    c = synthetic_clip(frames=3, size=48, seed=1, camera_motion=True)
    m = motion_from_affine(c, layer="composite")
    bg = c.background_affine[:, :, 2].numpy()  # pure translation: world -> pixels
    off = ~c.masks[1, 0]
    expected = bg[0] - bg[1]  # pixel y of frame 1 was at y + (b_0 - b_1) in frame 0
    got = m.backward[0].permute(1, 2, 0)[off].double().numpy()
    assert np.allclose(got, expected, atol=1e-5)


# ----------------------------------------------------------------------------- flicker


def test_flicker_analytic_block():
    """A 4 x 4 block jumping 8 px: flicker = 32 changed pixels / 1024 without the motion, 0 with."""
    frames = torch.ones(2, 3, 32, 32, dtype=torch.float64)
    frames[0, :, 10:14, 4:8] = 0.0
    frames[1, :, 10:14, 12:16] = 0.0
    static = motion_from_callable(lambda s, d, xy: xy, 2, 32, 32, dtype=torch.float64)
    r = flicker(frames, motion=static, blur=0.0)
    assert isinstance(r, FlickerResult)
    assert r.mean == pytest.approx(32 / 1024, abs=1e-12)
    assert r.relative == pytest.approx(1.0, abs=1e-12)
    assert int(r.pixels[0]) == 1024
    right = motion_from_callable(lambda s, d, xy: xy + torch.tensor([8.0 * (d - s), 0.0],
                                 dtype=xy.dtype), 2, 32, 32, dtype=torch.float64)  # fmt: skip
    r = flicker(frames, motion=right, blur=0.0)
    assert r.mean == pytest.approx(0.0, abs=1e-12) and r.relative == pytest.approx(0.0, abs=1e-12)
    # the 8 columns whose source lies left of the frame are not counted
    assert int(r.pixels[0]) == 32 * 24


@given(
    seed=st.integers(0, 2**16),
    dx=st.floats(-3, 3),
    dy=st.floats(-3, 3),
    blur=st.sampled_from([0.0, 1.0]),
)
def test_flicker_bounds(seed, dx, dy, blur):
    """0 <= flicker <= 1 and 0 <= relative <= 1 for any frames and motion."""
    g = torch.Generator().manual_seed(seed)
    frames = (torch.rand(3, 1, 12, 14, generator=g, dtype=torch.float64) > 0.7).double()
    shift = torch.tensor([dx, dy], dtype=torch.float64)
    m = motion_from_callable(lambda s, d, xy: xy + (d - s) * shift, 3, 12, 14,
                             dtype=torch.float64)  # fmt: skip
    r = flicker(frames, motion=m, blur=blur)
    ok = torch.isfinite(r.per_pair)
    assert bool(((r.per_pair[ok] >= 0) & (r.per_pair[ok] <= 1)).all())
    assert bool(((r.per_pair_relative[ok] >= 0) & (r.per_pair_relative[ok] <= 1 + 1e-12)).all())


def test_a_warped_sketch_has_zero_flicker(clip, perfect, affine_motion):
    """Frames made by warping frame 0 along the motion are perfectly consistent by definition."""
    s0 = perfect[1][:1]
    frames = [s0]
    for t in range(T - 1):
        frames.append(warp(frames[-1], affine_motion.backward[t : t + 1], padding="border"))
    r = flicker(torch.cat(frames).clamp(0, 1), motion=affine_motion, blur=0.0)
    assert r.mean < 1e-6


def _half_pixel_floor(width: float = 2.0) -> float:
    """Relative flicker of one straight stroke translated by (0.5, 0.5) px: the worst case of
    bilinear resampling (an offset between pixel centres), with nothing else wrong."""
    from vecsketch import render_strokes

    p0 = torch.tensor([[20.0, 40.0], [33.0, 30.0], [46.0, 26.0], [60.0, 22.0]])
    shift = torch.tensor([0.5, 0.5])
    pts = torch.stack([p0, p0 + shift])[:, None]
    frames = render_strokes(pts, width, height=64, width=80)
    m = motion_from_callable(lambda s, d, xy: xy + (d - s) * shift.to(xy.dtype), 2, 64, 80)
    return flicker(frames, motion=m).relative


def test_perfect_sketch_has_flicker_at_the_resampling_floor(perfect, affine_motion, noise, clip):
    """Tolerance: anti-aliased ink warped bilinearly differs from the re-rendered ink by at most
    the half-pixel floor (sub-pixel offsets of the real motion are spread over [0, 1), so the
    average residue is below the worst case); 0.25 px of jitter must clear it clearly."""
    pts, frames = perfect
    r = flicker(frames, motion=affine_motion)
    floor = _half_pixel_floor()
    jittered = flicker(render(clip, pts + 0.25 * noise), motion=affine_motion)
    print(f"perfect {r.mean:.5f} rel {r.relative:.4f}; half-px floor rel {floor:.4f}; "
          f"0.25 px jitter rel {jittered.relative:.4f}")  # fmt: skip
    assert r.relative <= floor
    assert r.mean < 0.005
    assert jittered.relative > 3 * r.relative
    assert r.per_pair.shape == (T - 1,) and torch.isfinite(r.per_pair).all()


def test_flicker_grows_monotonically_with_jitter(clip, perfect, noise, affine_motion):
    pts, _ = perfect
    ks = [0.0, 0.25, 0.5, 1.0, 2.0]
    res = [flicker(render(clip, pts + k * noise), motion=affine_motion) for k in ks]
    print("flicker", [round(r.mean, 4) for r in res], "rel", [round(r.relative, 3) for r in res])
    assert all(a.mean < b.mean for a, b in zip(res, res[1:], strict=False))
    assert all(a.relative < b.relative for a, b in zip(res, res[1:], strict=False))
    assert all(0 <= r.relative <= 1 for r in res)


def test_callable_motion_matches_affine(clip, perfect, noise, affine_motion):
    a = clip.foreground_affine.numpy()
    a3 = np.concatenate([a, np.tile([[[0.0, 0.0, 1.0]]], (T, 1, 1))], axis=1)

    def fn(src: int, dst: int, xy: torch.Tensor) -> torch.Tensor:
        m = torch.from_numpy(a3[dst] @ np.linalg.inv(a3[src]))
        return (xy.double() @ m[:2, :2].T + m[:2, 2]).to(xy.dtype)

    frames = render(clip, perfect[0] + 0.5 * noise)
    r1 = flicker(frames, motion=affine_motion)
    r2 = flicker(frames, motion=fn, masks=clip.masks)
    assert r2.mean == pytest.approx(r1.mean, rel=1e-5)


def test_flow_motion_agrees_with_affine(clip, perfect, noise, affine_motion, tmp_path):
    """DIS flow on this clip errs by ~0.5 px inside the object, so its "perfect" floor is higher,
    but every sketch with real flicker scores within 10 % of the exact value and rankings hold."""
    flow = compute_flow(clip, cache_dir=tmp_path)
    fm = motion_from_flow(flow, clip.masks)
    cases = {"perfect": perfect[1]}
    for k in (0.5, 1.0):
        cases[f"jitter {k}"] = render(clip, perfect[0] + k * noise)
    cases["canny"] = canny_sketch(clip)
    exact = {k: flicker(v, motion=affine_motion).mean for k, v in cases.items()}
    est = {k: flicker(v, motion=fm).mean for k, v in cases.items()}
    print({k: (round(exact[k], 4), round(est[k], 4)) for k in cases})
    for k in ("jitter 0.5", "jitter 1.0", "canny"):
        assert est[k] == pytest.approx(exact[k], rel=0.1)
    assert est["perfect"] < exact["jitter 0.5"]
    assert est["perfect"] < est["jitter 0.5"] < est["jitter 1.0"]
    # without masks nothing is extended: only forward-backward consistent pixels count
    unmasked = motion_from_flow(flow)
    assert torch.equal(unmasked.backward_valid, flow.backward_mask)


# ----------------------------------------------------------------------------- jitter


def test_perfect_sketch_has_zero_jitter(perfect, affine_motion):
    r = stroke_jitter(perfect[0], motion=affine_motion)
    assert isinstance(r, JitterResult)
    assert r.mean < 1e-9 and r.median < 1e-9
    assert r.count.tolist() == [N * 4] * (T - 1)  # every control point counted


def test_jitter_equals_the_added_noise(clip, perfect, noise, affine_motion):
    """With noise n_t added, pair t's error is exactly |L_t n_t - n_{t+1}|, L_t the linear part of
    A_{t+1} A_t^-1; for iid N(0, k^2) coordinates its mean is ~ k sqrt(pi) (|difference of two
    2-D Gaussians|, L_t being close to a rotation)."""
    a = clip.foreground_affine.numpy()
    for k in (0.5, 1.0, 2.0):
        r = stroke_jitter(perfect[0] + k * noise, motion=affine_motion)
        n = (k * noise).numpy()
        errs = []
        for t in range(T - 1):
            lin = a[t + 1, :, :2] @ np.linalg.inv(a[t, :, :2])
            errs.append(np.linalg.norm(n[t] @ lin.T - n[t + 1], axis=-1).ravel())
        truth = np.concatenate(errs)
        assert r.count.sum() == truth.size
        assert r.mean == pytest.approx(truth.mean(), rel=1e-9)
        assert r.median == pytest.approx(np.median(truth), rel=1e-9)
        assert r.mean == pytest.approx(k * math.sqrt(math.pi), rel=0.1)


def test_static_sketch_jitter_is_the_object_motion(clip, perfect, affine_motion):
    """Frame 0's points held still: each one's error is how far the object under it moves."""
    pts = perfect[0][:1].expand(T, -1, -1, -1).clone()
    r = stroke_jitter(pts, motion=affine_motion)
    a = clip.foreground_affine.numpy()
    p = pts[0].reshape(-1, 2).numpy()
    per = []
    for t in range(T - 1):
        # object coordinates of the points in frame t, then where the object puts them at t+1
        u = (p - a[t, :, 2]) @ np.linalg.inv(a[t, :, :2]).T
        per.append(np.linalg.norm(u @ a[t + 1, :, :2].T + a[t + 1, :, 2] - p, axis=-1).mean())
    # The object drifts away from the still points, so late pairs count only the points it
    # still covers; compare the pairs where it covers all of them.
    full = (r.count == N * 4).numpy()
    print("static jitter per pair", np.round(per, 3), "full pairs", int(full.sum()))
    assert full[:4].all() and (r.count[1:] <= r.count[:-1]).all()
    assert np.allclose(r.per_pair.numpy()[full], np.array(per)[full], rtol=1e-9)
    assert r.mean > 1.0


def test_jitter_with_translation_callable():
    pts = torch.zeros(3, 2, 4, 2, dtype=torch.float64) + 10.0
    shift = torch.tensor([3.0, 4.0], dtype=torch.float64)
    r = stroke_jitter(pts, motion=lambda s, d, xy: xy + (d - s) * shift, size=(32, 32))
    assert r.mean == pytest.approx(5.0) and r.count.tolist() == [8, 8]


def test_points_outside_the_mask_are_not_counted(clip, affine_motion):
    pts = torch.full((T, 1, 4, 2), 1.5, dtype=torch.float64)  # the corner: background
    r = stroke_jitter(pts, motion=affine_motion)
    assert r.count.sum() == 0 and math.isnan(r.mean)


# ----------------------------------------------------------------------------- fidelity


def test_chamfer_is_zero_on_the_canny_image(clip):
    sk = canny_sketch(clip)
    r = chamfer_fidelity(sk, clip)
    assert r.mean == 0.0 and r.per_frame.shape == (T,)


def test_chamfer_of_a_shift_is_the_shift():
    """Vertical bars: Canny gives vertical edge lines 12 px apart, so a sketch of those lines
    shifted sideways by d < 6 px is exactly d px from them, both ways."""
    h, w = 48, 72
    img = torch.ones(2, 3, h, w)
    for x0 in range(12, w - 12, 24):
        img[:, :, :, x0 : x0 + 12] = 0.0
    bars = Clip(frames=img)
    sk = canny_sketch(bars, masked=False)
    assert chamfer_fidelity(sk, bars).mean == 0.0
    for d in (1, 2, 3, 5):
        shifted = torch.ones_like(sk)
        shifted[..., d:] = sk[..., :-d]
        r = chamfer_fidelity(shifted, bars)
        assert r.mean == pytest.approx(d, abs=1e-9), d


def test_chamfer_grows_with_shift_on_the_clip(clip):
    sk = canny_sketch(clip)
    vals = []
    for d in (1, 2, 4):
        s = torch.ones_like(sk)
        s[..., d:, d:] = sk[..., :-d, :-d]
        vals.append(chamfer_fidelity(s, clip).mean)
    print("chamfer vs diagonal shift", np.round(vals, 3))
    assert vals[0] < vals[1] < vals[2]
    assert all(v <= d * math.sqrt(2) + 1e-9 for v, d in zip(vals, (1, 2, 4), strict=True))


def test_chamfer_from_masks_analytic_and_empty_sets():
    s = torch.zeros(3, 1, 10, 10, dtype=torch.bool)
    e = torch.zeros(3, 1, 10, 10, dtype=torch.bool)
    s[0, 0, 2, 2] = True
    e[0, 0, 5, 6] = True  # 3 rows, 4 cols away: 5 px
    s[1, 0, 1, 1] = True  # frame 1: no edges at all
    s2e, e2s = chamfer_from_masks(s, e)
    assert s2e[0] == pytest.approx(5.0) and e2s[0] == pytest.approx(5.0)
    assert s2e[1] == pytest.approx(math.hypot(10, 10))  # worst score, not NaN
    assert s2e[2] == 0.0 and e2s[2] == 0.0


def test_canny_baseline_shapes(clip):
    sk = canny_sketch(clip)
    assert sk.shape == clip.frames.shape and sk.dtype == clip.frames.dtype
    assert set(torch.unique(sk).tolist()) <= {0.0, 1.0}
    edges = sk[:, :1] == 0
    assert not (edges & ~dilate_masks(clip.masks, 4)).any()
    everywhere = canny_sketch(clip, masked=False)
    assert (everywhere[:, :1] == 0).sum() > edges.sum()
    assert torch.equal(canny_edges(clip), edges)
    # blur is a sigma, refused as a bool (as flicker's): True is not "sigma 1"
    for bad in (True, -1.0, "2"):
        with pytest.raises(ValueError, match="blur must be a Gaussian sigma"):
            canny_edges(clip, blur=bad)


def test_clip_similarity_on_a_tiny_random_tower(clip, perfect):
    tower = VisionTransformer(input_resolution=64, patch_size=16, width=64, layers=1, heads=2,
                              output_dim=16).eval().requires_grad_(False)  # fmt: skip
    sims = clip_similarity(perfect[1][:4], clip.frames[:4], tower)  # 96 px, resized to 64
    assert sims.shape == (4,) and bool(((sims >= -1) & (sims <= 1)).all())
    same = clip_similarity(clip.frames[:3], clip.frames[:3], tower)
    assert torch.allclose(same, torch.ones(3), atol=1e-5)


# ----------------------------------------------------------------------------- evaluate / table


def test_evaluate_and_table(clip, perfect):
    pts, _ = perfect
    video = SketchVideo(pts.float(), widths_for(clip).float(), BLACK.expand(N, 4), SIZE, SIZE)
    ours = evaluate(video, clip)
    canny = evaluate(canny_sketch(clip), clip)
    # issue 16 added jitter_visible (a SketchVideo has widths) and edge_recall_worst
    assert set(ours) == {"flicker", "flicker_rel", "jitter", "jitter_median", "jitter_visible",
                         "chamfer", "chamfer_s2e", "chamfer_e2s", "edge_recall",
                         "edge_recall_worst", "on_object", "on_object_worst"}  # fmt: skip
    assert "jitter" not in canny and canny["chamfer"] == 0.0
    assert all(isinstance(v, float) for v in ours.values())
    # float32 control points of ~50 px round to ~4e-6 px
    assert ours["jitter"] < 1e-4 and ours["flicker"] < canny["flicker"]
    table = format_table([{"method": "ours", **ours}, {"method": "Canny", **canny}])
    print("\n" + table)
    lines = table.splitlines()
    assert lines[0].split()[0] == "method" and METRICS["chamfer"][0] in lines[0]
    assert lines[2].startswith("ours") and lines[3].startswith("Canny")
    assert " - " in lines[3] + " "  # no jitter for the baseline
    assert "lower for the other metrics" in lines[-1] and "edge recall" in lines[-1]
    rows = [{"name": "a", "clip": 0.5, "extra": 3}, {"name": "b", "flicker": math.nan}]
    table = format_table(rows, legend=True)
    assert table.splitlines()[0].split()[:2] == ["method", "flicker"]  # known metrics first
    assert "nan" in table and "higher is better: CLIP cos" in table


def test_real_clip_smoke(tmp_path):
    from vecsketch.data import shared_data_path
    from vecsketch.video import load_clip

    try:
        root = shared_data_path("blackswan")
    except FileNotFoundError:
        pytest.skip("shared blackswan clip not available")
    real = load_clip(root / "frames", root / "masks", max_frames=4, crop="mask", size=64)
    from vecsketch.metrics import default_motion

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("VECSKETCH_CACHE", str(tmp_path))
        motion = default_motion(real)
    assert motion.source == "flow"
    res = evaluate(canny_sketch(real), real, motion=motion)
    assert all(math.isfinite(v) for v in res.values())
    assert res["chamfer"] == 0.0 and 0 < res["flicker_rel"] <= 1


def test_float64_and_float32_agree(clip, perfect, affine_motion):
    f32 = flicker(perfect[1], motion=affine_motion).mean
    f64 = flicker(perfect[1].double(), motion=motion_from_affine(
        Clip(frames=clip.frames.double(), masks=clip.masks,
             foreground_affine=clip.foreground_affine))).mean  # fmt: skip
    assert f64 == pytest.approx(f32, rel=1e-3)


# ----------------------------------------------------------------------------- bad input


def test_bad_input_names_the_argument(clip, perfect, affine_motion):
    frames = perfect[1]
    with pytest.raises(ValueError, match="sketch_frames"):
        flicker(frames[0], motion=affine_motion)
    with pytest.raises(ValueError, match="sketch_frames"):
        flicker(frames * 255, motion=affine_motion)
    with pytest.raises(TypeError, match="sketch_frames"):
        flicker(frames.half(), motion=affine_motion)
    with pytest.raises(TypeError, match="motion"):
        flicker(frames, motion="affine")
    with pytest.raises(ValueError, match="motion"):
        flicker(frames[:5], motion=affine_motion)
    with pytest.raises(ValueError, match="compute_flow"):
        flicker(frames, motion=Clip(frames=clip.frames))
    with pytest.raises(ValueError, match="dilate"):
        flicker(frames, motion=affine_motion, dilate=-1)
    with pytest.raises(ValueError, match="blur"):
        flicker(frames, motion=affine_motion, blur=-1.0)
    with pytest.raises(ValueError, match="masks"):
        flicker(frames, motion=affine_motion, masks=clip.masks[:3])
    with pytest.raises(ValueError, match="points"):
        stroke_jitter(perfect[0][0], motion=affine_motion)
    with pytest.raises(ValueError, match="points"):
        stroke_jitter(perfect[0] * math.nan, motion=affine_motion)
    with pytest.raises(ValueError, match="size"):
        stroke_jitter(perfect[0], motion=lambda s, d, xy: xy)
    with pytest.raises(ValueError, match="ink_threshold"):
        chamfer_fidelity(frames, clip, ink_threshold=1.5)
    with pytest.raises(TypeError, match="canny"):
        chamfer_fidelity(frames, clip, canny=100)
    with pytest.raises(ValueError, match="canny"):
        chamfer_fidelity(frames, clip, canny=(200, 100))
    with pytest.raises(ValueError, match="same number of frames"):
        chamfer_fidelity(frames[:3], clip)
    with pytest.raises(TypeError, match="tower"):
        clip_similarity(frames, clip, torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="masks"):
        canny_sketch(Clip(frames=clip.frames))
    with pytest.raises(ValueError, match="layer"):
        motion_from_affine(clip, layer="sky")
    with pytest.raises(ValueError, match="flow"):
        warp(frames, torch.zeros(2, 5, 5))
    with pytest.raises(TypeError, match="rows"):
        format_table({"method": "x"})
    with pytest.raises(ValueError, match="sketch_frames"):
        evaluate(frames[:, :, :50], clip)

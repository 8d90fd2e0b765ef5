"""Tests of vecsketch.losses against independent truth (naive loops, analytic motions, finite
differences, exact crops and linear ramps) and of the semantic loss's cheap paths (counted tower
calls)."""

from __future__ import annotations

import math
import warnings

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from torch import nn

from vecsketch.imaging import gaussian_blur
from vecsketch.losses import (
    AugmentParams,
    CombinedLoss,
    ConsistencyLoss,
    EdgeStructureLoss,
    LossContext,
    SemanticLoss,
    SketchLoss,
    WarmupLoss,
    apply_augment,
    draw_augment_params,
    edge_map,
    homography_from_points,
    semantic_loss,
)


# --------------------------------------------------------------------------- stand-in towers
class TinyResNetTower(nn.Module):
    """Same interface as a vecsketch.clip ResNet tower, tiny, and it records every call."""

    layer_names = ("stem", "layer1", "layer2", "layer3", "layer4", "embedding")
    input_resolution = 32
    embed_dim = 8

    def __init__(self) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(1)

        def conv(i, o, s):
            c = nn.Conv2d(i, o, 3, stride=s, padding=1)
            with torch.no_grad():
                c.weight.copy_(torch.randn(c.weight.shape, generator=g) * 0.3)
                c.bias.copy_(torch.randn(c.bias.shape, generator=g) * 0.1)
            return c

        self.blocks = nn.ModuleList(
            [
                nn.Sequential(conv(3, 4, 2), nn.Tanh()),
                nn.Sequential(conv(4, 4, 1), nn.Tanh()),
                nn.Sequential(conv(4, 6, 2), nn.Tanh()),
                nn.Sequential(conv(6, 6, 2), nn.Tanh()),
                nn.Sequential(conv(6, 8, 2), nn.Tanh()),
                nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(8, 8)),
            ]
        )
        with torch.no_grad():  # every instance gets the same weights
            self.blocks[5][2].weight.copy_(torch.randn(8, 8, generator=g) * 0.3)
            self.blocks[5][2].bias.zero_()
        self.calls: list[dict] = []

    def forward_features(self, images, layers):
        deepest = max(self.layer_names.index(n) for n in layers)
        out, computed, h = {}, [], images
        for i, name in enumerate(self.layer_names[: deepest + 1]):
            h = self.blocks[i](h)
            computed.append(name)
            if name in layers:
                out[name] = h
        self.calls.append(
            {
                "batch": images.shape[0],
                "layers": tuple(layers),
                "computed": tuple(computed),
                "grad": torch.is_grad_enabled(),
            }
        )
        return out


def _frames(b=3, size=32, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, size, size, generator=g, dtype=dtype)


# --------------------------------------------------------------------------- base / combined
class _Count(SketchLoss):
    requires = ("points",)

    def __init__(self, scale):
        super().__init__()
        self.scale, self.calls = scale, 0

    def compute(self, ctx):
        self.calls += 1
        return self.scale * ctx.points.sum()


def test_context_and_keywords_are_the_same_call():
    p = torch.ones(2, 1, 4, 2)
    loss = _Count(2.0)
    assert float(loss(points=p)) == float(loss(LossContext(points=p))) == 32.0


def test_missing_and_unknown_fields_raise():
    with pytest.raises(ValueError, match="points"):
        _Count(1.0)(rendered=torch.ones(1, 3, 4, 4))
    with pytest.raises(TypeError, match="rendred"):
        _Count(1.0)(points=torch.ones(1, 1, 4, 2), rendred=1)
    with pytest.raises(TypeError, match="LossContext"):
        _Count(1.0)({"points": torch.ones(1)})
    # issue 4's call form: a point loss takes the points as its one positional argument ...
    p = torch.ones(2, 1, 4, 2)
    assert float(_Count(2.0)(p)) == float(_Count(2.0)(points=p))
    with pytest.raises(TypeError, match="twice"):
        _Count(2.0)(p, points=p)
    # ... a loss of rendered images does not (what would the tensor be?)
    with pytest.raises(TypeError, match="LossContext"):
        EdgeStructureLoss()(torch.ones(1, 3, 8, 8))


def test_combined_loss_weights_breakdown_and_skips_zero_weights():
    a, b, c = _Count(1.0), _Count(3.0), _Count(5.0)
    total = CombinedLoss({"a": a, "b": b, "c": c}, weights={"b": 0.5, "c": 0.0})
    p = torch.ones(1, 1, 4, 2)
    assert float(total(points=p)) == pytest.approx(8 + 0.5 * 24)
    assert total.breakdown == {"a": 8.0, "b": 24.0}
    assert c.calls == 0 and total.requires == ("points",)
    with pytest.raises(ValueError, match="weights"):
        CombinedLoss({"a": a}, weights={"z": 1.0})
    with pytest.raises(TypeError, match="losses"):
        CombinedLoss({"a": lambda **k: 0})


# --------------------------------------------------------------------------- augmentation
def test_augment_identity_without_distortion_or_crop():
    x = torch.rand(3, 2, 9, 11, dtype=torch.float64)
    p = draw_augment_params(3, size=(9, 11), distortion=0.0, scale=1.0, ratio=11 / 9)
    assert torch.allclose(p.matrices, torch.eye(3, dtype=torch.float64).expand(3, 3, 3), atol=1e-12)
    assert torch.allclose(apply_augment(x, p), x, atol=1e-12)
    x32 = x.float()
    assert torch.allclose(apply_augment(x32, p), x32, atol=1e-5)


def test_augment_integer_crop_equals_slicing():
    x = torch.rand(1, 3, 10, 12, dtype=torch.float64)
    m = torch.tensor([[[1.0, 0.0, 3.0], [0.0, 1.0, 2.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    p = AugmentParams(m, (10, 12), (5, 6))
    assert torch.allclose(apply_augment(x, p), x[:, :, 2:7, 3:9], atol=1e-12)


def test_augment_perspective_on_a_linear_ramp_is_exact():
    # Bilinear interpolation reproduces a linear function exactly, so every output pixel that
    # lands inside the pixel-centre hull must equal the ramp at the projectively mapped point.
    h, w = 24, 20
    ys, xs = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    ramp = (0.3 * xs - 0.7 * ys + 2.0).to(torch.float64)[None, None]
    p = draw_augment_params(
        1,
        size=(h, w),
        out_size=(16, 16),
        distortion=0.5,
        scale=0.8,
        generator=torch.Generator().manual_seed(3),
    )
    out = apply_augment(ramp, p, fill=-99.0)[0, 0]
    m = p.matrices[0]
    u, v = torch.meshgrid(torch.arange(16) + 0.5, torch.arange(16) + 0.5, indexing="xy")
    q = torch.stack([u, v, torch.ones_like(u)], -1).double() @ m.T
    x, y = q[..., 0] / q[..., 2], q[..., 1] / q[..., 2]
    inside = (x > 0.5) & (x < w - 0.5) & (y > 0.5) & (y < h - 0.5)
    assert inside.sum() > 150
    assert torch.allclose(out[inside], (0.3 * x - 0.7 * y + 2.0)[inside], atol=1e-10)


def test_perspective_moves_corners_inwards_and_fills_outside():
    p = draw_augment_params(
        4, size=(16, 16), distortion=1.0, scale=1.0, generator=torch.Generator().manual_seed(0)
    )
    out = apply_augment(torch.ones(4, 1, 16, 16), p, fill=0.0)
    assert float(out.min()) < 0.5  # some corner region is outside the warped image
    assert torch.allclose(out[:, :, 8, 8], torch.ones(4, 1))  # the centre never leaves it


@given(st.integers(0, 2**31 - 1))
def test_homography_recovers_a_known_map(seed):
    g = torch.Generator().manual_seed(seed)
    h = torch.eye(3, dtype=torch.float64) + 0.1 * torch.randn(
        3, 3, generator=g, dtype=torch.float64
    )
    h = h / h[2, 2]
    src = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], dtype=torch.float64)
    q = torch.cat([src, torch.ones(4, 1, dtype=torch.float64)], 1) @ h.T
    dst = q[:, :2] / q[:, 2:]
    assert torch.allclose(homography_from_points(src, dst), h, atol=1e-8)


def test_augment_is_differentiable_and_reproducible():
    x = torch.rand(2, 1, 6, 6, dtype=torch.float64, requires_grad=True)
    p = draw_augment_params(2, size=(6, 6), generator=torch.Generator().manual_seed(5))
    p2 = draw_augment_params(2, size=(6, 6), generator=torch.Generator().manual_seed(5))
    assert torch.equal(p.matrices, p2.matrices)
    assert torch.autograd.gradcheck(lambda t: apply_augment(t, p, fill=0.3), (x,))


def test_augment_bad_input():
    p = draw_augment_params(2, size=(6, 6))
    with pytest.raises(ValueError, match="images"):
        apply_augment(torch.rand(3, 1, 6, 6), p)
    with pytest.raises(ValueError, match="drawn for"):
        apply_augment(torch.rand(2, 1, 7, 6), p)
    with pytest.raises(ValueError, match="distortion"):
        draw_augment_params(1, size=(6, 6), distortion=1.5)
    with pytest.raises(ValueError, match="scale"):
        draw_augment_params(1, size=(6, 6), scale=(0.9, 0.5))
    with pytest.raises(TypeError, match="size"):
        draw_augment_params(1, size=6)


# --------------------------------------------------------------------------- semantic loss
def test_semantic_zero_for_identical_positive_otherwise_and_differentiable():
    tower = TinyResNetTower()
    loss = SemanticLoss(tower, num_augs=2, generator=torch.Generator().manual_seed(0))
    x = _frames()
    assert float(loss(rendered=x, targets=x.clone())) < 1e-6  # same draw for sketch and target
    r = x.flip(-1).clone().requires_grad_(True)
    value = loss(rendered=r, targets=x)
    assert float(value.detach()) > 1e-4
    value.backward()
    assert r.grad is not None and float(r.grad.abs().sum()) > 0
    assert all(p.grad is None for p in tower.parameters())  # frozen tower: no weight grads


def test_semantic_applies_the_same_draw_to_sketch_and_target():
    # With fill 0.5, augmenting 1 - x gives exactly 1 - augment(x) (the resampling is linear),
    # so the tower must see sketch views that are the targets' views inverted, view by view.
    tower = TinyResNetTower()
    seen = []
    inner = tower.forward_features

    def record(images, layers):
        seen.append(images.detach().clone())
        return inner(images, layers)

    tower.forward_features = record
    loss = SemanticLoss(
        tower,
        num_augs=3,
        fill=0.5,
        frames_per_step=None,
        cache_targets=False,
        generator=torch.Generator().manual_seed(2),
    )
    x = _frames(2, seed=7)
    loss(rendered=1.0 - x, targets=x)
    from vecsketch.losses.semantic import _CLIP_MEAN, _CLIP_STD

    mean = torch.tensor(_CLIP_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(_CLIP_STD).view(1, 3, 1, 1)
    target_views, sketch_views = (v * std + mean for v in seen)
    assert target_views.shape == sketch_views.shape == (2 * 4, 3, 32, 32)
    assert torch.allclose(sketch_views, 1.0 - target_views, atol=1e-5)
    assert not torch.allclose(target_views[2], target_views[3], atol=1e-2)  # draws differ


def test_semantic_value_matches_a_direct_computation():
    tower = TinyResNetTower()
    loss = SemanticLoss(
        tower,
        num_augs=0,
        layer_weights={"layer1": 0.5, "layer3": 2.0},
        distance="l1",
        embedding_weight=0.3,
    )
    r, t = _frames(2, seed=1), _frames(2, seed=2)
    from vecsketch.losses import clip_normalize

    fr = tower.forward_features(clip_normalize(r), ["layer1", "layer3", "embedding"])
    ft = tower.forward_features(clip_normalize(t), ["layer1", "layer3", "embedding"])
    expect = (
        0.5 * (fr["layer1"] - ft["layer1"]).abs().mean()
        + 2.0 * (fr["layer3"] - ft["layer3"]).abs().mean()
        + 0.3 * (1 - torch.cosine_similarity(fr["embedding"], ft["embedding"], dim=1)).mean()
    )
    assert float(loss(rendered=r, targets=t)) == pytest.approx(float(expect), rel=1e-5)


def test_semantic_stops_at_the_deepest_layer():
    tower = TinyResNetTower()
    loss = SemanticLoss(tower, embedding_weight=0.0, num_augs=1)
    loss(rendered=_frames(2), targets=_frames(2, seed=3))
    assert tower.calls and all(c["computed"][-1] == "layer3" for c in tower.calls)
    assert all("layer4" not in c["layers"] for c in tower.calls)
    tower.calls.clear()
    SemanticLoss(tower, layer_weights=[0, 1, 0, 0, 0], embedding_weight=0.0)(
        rendered=_frames(1), targets=_frames(1, seed=4)
    )
    assert all(c["computed"] == ("stem", "layer1") for c in tower.calls)


def test_semantic_caches_plain_target_features():
    tower = TinyResNetTower()
    loss = SemanticLoss(tower, num_augs=0, frames_per_step=None)
    r, t = _frames(3, seed=1).requires_grad_(True), _frames(3, seed=2)
    first = loss(rendered=r, targets=t)
    assert [c["grad"] for c in tower.calls] == [False, True]  # targets without autograd
    tower.calls.clear()
    again = loss(rendered=r, targets=t.clone())  # equal content, new tensor: still cached
    assert len(tower.calls) == 1 and tower.calls[0]["grad"]
    assert float(again.detach()) == float(first.detach())
    assert loss.stats == {"target_images_computed": 3, "target_images_cached": 3}
    tower.calls.clear()
    loss(rendered=r.detach(), targets=t)  # nothing to differentiate: no graph at all
    assert [c["grad"] for c in tower.calls] == [False]


def test_semantic_cache_never_goes_stale():
    tower = TinyResNetTower()
    cached = SemanticLoss(tower, num_augs=0, frames_per_step=None)
    r, t = _frames(2, seed=1), _frames(2, seed=2)
    cached(rendered=r, targets=t)
    t2 = t.clone()
    t2[1] = 1.0 - t2[1]  # frame 1 changed: it must be recomputed, frame 0 not
    tower.calls.clear()
    v = cached(rendered=r, targets=t2)
    assert [c["batch"] for c in tower.calls] == [1, 2]
    fresh = SemanticLoss(TinyResNetTower(), num_augs=0, frames_per_step=None)
    assert float(v) == pytest.approx(float(fresh(rendered=r, targets=t2)), rel=1e-6)
    with torch.no_grad():  # weights changed in place: everything is recomputed
        tower.blocks[0][0].weight.mul_(1.5)
    tower.calls.clear()
    cached(rendered=r, targets=t2)
    assert [c["batch"] for c in tower.calls] == [2, 2]


def test_semantic_fresh_draws_are_not_cached_but_pooled_draws_are():
    tower = TinyResNetTower()
    fresh = SemanticLoss(
        tower, num_augs=2, frames_per_step=None, generator=torch.Generator().manual_seed(0)
    )
    r, t = _frames(2, seed=1), _frames(2, seed=2)
    for _ in range(3):
        fresh(rendered=r, targets=t)
    # plain views cached after the first step, the 2 x 2 fresh augmented views never
    assert fresh.stats == {"target_images_computed": 2 + 3 * 4, "target_images_cached": 4}

    pooled = SemanticLoss(
        tower,
        num_augs=2,
        augment_pool=2,
        frames_per_step=None,
        generator=torch.Generator().manual_seed(0),
    )
    uncached = SemanticLoss(
        tower,
        num_augs=2,
        augment_pool=2,
        frames_per_step=None,
        cache_targets=False,
        generator=torch.Generator().manual_seed(0),
    )
    for _ in range(3):
        a = pooled(rendered=r, targets=t)
        b = uncached(rendered=r, targets=t)
        assert float(a) == pytest.approx(float(b), rel=1e-6)
    # every (frame, draw) of the 2-draw pool was computed exactly once
    assert pooled.stats["target_images_computed"] == 2 * (1 + 2)
    assert uncached.stats["target_images_cached"] == 0


def test_semantic_frame_subset_and_reference_setting():
    tower = TinyResNetTower()
    loss = SemanticLoss(
        tower, num_augs=1, frames_per_step=2, generator=torch.Generator().manual_seed(0)
    )
    loss(rendered=_frames(5), targets=_frames(5, seed=1), frames=torch.arange(5) + 10)
    assert tower.calls[-1]["batch"] == 2 * 2  # 2 frames x (plain + 1 augmented)
    assert all(k[0] >= 10 for k in loss._cache)  # keyed by the given frame indices
    idx = loss.sample_frames(49)
    assert idx.shape == (2,) and bool((idx[1:] > idx[:-1]).all())
    ref = SemanticLoss.reference(tower)
    assert (ref.layer_weights, ref.num_augs, ref.frames_per_step, ref.embedding_weight) == (
        {"layer2": 1.0, "layer3": 1.0},
        4,
        22,
        0.1,
    )
    assert ref.include_plain and ref.augment_pool is None and ref.distance == "l2"
    assert SemanticLoss.reference(tower, frames_per_step=3).frames_per_step == 3


def test_semantic_accepts_float64_and_bad_input_raises():
    tower = TinyResNetTower()
    loss = SemanticLoss(tower, num_augs=0)
    v = loss(
        rendered=_frames(1, dtype=torch.float64), targets=_frames(1, seed=5, dtype=torch.float64)
    )
    assert v.dtype == torch.float64 and v.dim() == 0
    with pytest.raises(ValueError, match="rendered"):
        loss(rendered=torch.rand(1, 4, 8, 8), targets=torch.rand(1, 4, 8, 8))
    with pytest.raises(ValueError, match="targets"):
        loss(rendered=torch.rand(1, 3, 8, 8), targets=torch.rand(2, 3, 8, 8))
    with pytest.raises(ValueError, match="targets"):
        loss(rendered=torch.rand(1, 3, 8, 8))
    with pytest.raises(ValueError, match="frames"):
        loss(
            rendered=torch.rand(2, 3, 8, 8),
            targets=torch.rand(2, 3, 8, 8),
            frames=torch.tensor([0.0, 1.0]),
        )
    with pytest.raises(TypeError, match="tower"):
        SemanticLoss(nn.Linear(2, 2))
    with pytest.raises(ValueError, match="layer_weights"):
        SemanticLoss(tower, layer_weights={"block3": 1.0})
    with pytest.raises(ValueError, match="distance"):
        SemanticLoss(tower, distance="l3")
    with pytest.raises(ValueError, match="augment_pool"):
        SemanticLoss(tower, num_augs=4, augment_pool=2)


def test_semantic_loss_factory_falls_back_with_a_warning(monkeypatch, tmp_path):
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.cache/clip to discover
    monkeypatch.delenv("VECSKETCH_CLIP_WEIGHTS", raising=False)
    with pytest.warns(UserWarning, match="clip_weights") as record:
        loss = semantic_loss()
    assert isinstance(loss, EdgeStructureLoss) and len(record) == 1
    assert "\n" not in str(record[0].message)  # one line
    with pytest.warns(UserWarning, match="VECSKETCH_CLIP_WEIGHTS"):
        assert isinstance(
            semantic_loss(discover=False, fallback_options={"levels": 3}), EdgeStructureLoss
        )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert isinstance(
            semantic_loss(TinyResNetTower(), semantic_options={"num_augs": 0}), SemanticLoss
        )
    with pytest.raises(TypeError, match="clip_weights"):
        semantic_loss(3)


def test_semantic_with_a_real_clip_tower():
    clip = pytest.importorskip("vecsketch.clip")
    try:
        tower = clip.create_visual("RN50")
    except Exception as exc:  # pragma: no cover - depends on the colleague's module state
        pytest.skip(f"vecsketch.clip.create_visual failed: {exc}")
    from vecsketch.losses.semantic import _CLIP_MEAN, _CLIP_STD, clip_normalize

    assert torch.allclose(
        torch.tensor(clip.CLIP_MEAN, dtype=torch.float64).flatten(),
        torch.tensor(_CLIP_MEAN, dtype=torch.float64),
        atol=1e-6,
    )
    assert torch.allclose(
        torch.tensor(clip.CLIP_STD, dtype=torch.float64).flatten(),
        torch.tensor(_CLIP_STD, dtype=torch.float64),
        atol=1e-6,
    )
    x = torch.rand(1, 3, 64, 64)
    assert torch.allclose(clip_normalize(x), clip.normalize(x))
    loss = SemanticLoss(tower, num_augs=0, embedding_weight=0.0)
    r = torch.rand(1, 3, 64, 64, requires_grad=True)
    v = loss(rendered=r, targets=torch.rand(1, 3, 64, 64))
    v.backward()
    assert float(v.detach()) > 0 and float(r.grad.abs().sum()) > 0


# --------------------------------------------------------------------------- fallback loss
def _blob(cx, cy, size=64, s=1.5):
    ys, xs = torch.meshgrid(torch.arange(size) + 0.5, torch.arange(size) + 0.5, indexing="ij")
    ink = torch.exp(-((xs.double() - cx) ** 2 + (ys.double() - cy) ** 2) / (2 * s * s))
    return (1.0 - ink).expand(1, 3, size, size)


def test_edge_structure_is_zero_when_ink_equals_the_edge_map():
    t = _frames(2, size=40, dtype=torch.float64)
    e = edge_map(t)
    sketch = (1.0 - e).expand(2, 3, 40, 40)
    loss = EdgeStructureLoss(target="gradient")
    assert float(loss(rendered=sketch, targets=t)) < 1e-12
    assert float(loss(rendered=torch.ones_like(t), targets=t)) > 0.1


def test_edge_structure_pulls_a_distant_blob_onto_the_edge():
    target = torch.ones(1, 3, 64, 64, dtype=torch.float64)
    target[..., 44:] = 0.0  # a vertical step edge at x = 44
    loss = EdgeStructureLoss()
    c = torch.tensor([22.0, 32.0], dtype=torch.float64, requires_grad=True)  # 22 px away
    g = torch.autograd.grad(loss(rendered=_blob(c[0], c[1]), targets=target), c)[0]
    assert float(g[0]) < 0  # descending moves the blob right, towards the edge
    opt = torch.optim.Adam([c], lr=1.0)
    for _ in range(60):
        opt.zero_grad()
        loss(rendered=_blob(c[0], c[1]), targets=target).backward()
        opt.step()
    x_final = float(c[0].detach())
    assert abs(x_final - 44.0) < 2.5, x_final


def test_gaussian_blur_matches_scipy():
    ndimage = pytest.importorskip("scipy.ndimage")
    x = torch.rand(2, 3, 17, 23, dtype=torch.float64)
    ref = ndimage.gaussian_filter(x.numpy(), (0, 0, 1.7, 1.7), mode="nearest", truncate=4.0)
    assert torch.allclose(gaussian_blur(x, 1.7), torch.from_numpy(ref), atol=1e-12)


# --------------------------------------------------------------------------- atlas losses
def _translation(v=(0.5, -0.25)):
    vel = torch.tensor(v, dtype=torch.float64)

    def mapping(xy, t):
        return xy - t[..., None].to(xy.dtype) * vel.to(xy.dtype)

    return mapping, vel


def _wavy(xy, t):
    tt = t[..., None].to(xy.dtype)
    return xy * (1.0 + 0.05 * tt) + 0.3 * torch.sin(0.2 * xy.flip(-1) + tt)


def test_consistency_zero_exactly_when_uvs_agree():
    mapping, vel = _translation()
    base = torch.tensor(
        [[[1.0, 2.0], [3.5, 4.0], [6.0, 1.25], [8.0, 8.0]]] * 3, dtype=torch.float64
    )  # (N=3, 4, 2), dyadic: exact arithmetic
    t = torch.arange(5, dtype=torch.float64).view(5, 1, 1, 1)
    points = base[None] + t * vel  # (T, N, 4, 2): the same atlas point in every frame
    loss = ConsistencyLoss(mapping)
    assert float(loss(points=points)) == 0.0
    moved = points.clone()
    moved[2, 1, 3, 0] += 0.5
    assert float(loss(points=moved)) == pytest.approx(2 * 2 * 0.5)  # 2 pairs x 2 directions


def test_consistency_matches_a_naive_loop_and_reductions():
    points = torch.rand(4, 3, 4, 2, dtype=torch.float64) * 20
    uv = [_wavy(points[t], torch.full((3, 4), t)) for t in range(4)]
    naive = 0.0
    for t in range(4):
        for s in (t - 1, t + 1):
            if 0 <= s < 4:
                naive += float((uv[t] - uv[s]).abs().sum())
    assert float(ConsistencyLoss(_wavy)(points=points)) == pytest.approx(naive, rel=1e-12)
    one_way = ConsistencyLoss(_wavy, both_directions=False)(points=points)
    assert float(one_way) == pytest.approx(naive / 2, rel=1e-12)
    mean = ConsistencyLoss(_wavy, reduction="mean")(points=points)
    assert float(mean) == pytest.approx(naive / 2 / (3 * 3 * 4), rel=1e-12)
    assert float(ConsistencyLoss(_wavy)(points=points[:1])) == 0.0


def test_consistency_gradcheck():
    points = (torch.rand(3, 2, 4, 2, dtype=torch.float64) * 10).requires_grad_(True)
    loss = ConsistencyLoss(_wavy)
    assert torch.autograd.gradcheck(lambda p: loss(points=p), (points,))


def test_warmup_loss_zero_exactly_at_correspondence_and_gradcheck():
    mapping, vel = _translation()
    src = torch.tensor(
        [
            [[1.0, 2.0], [3.5, 4.0], [6.0, 1.25], [8.0, 8.0]],
            [[0.5, 0.5], [1.0, 1.0], [2.0, 3.0], [4.0, 4.0]],
        ],
        dtype=torch.float64,
    )
    frames = torch.tensor([2, 0])
    t = torch.arange(4, dtype=torch.float64).view(4, 1, 1, 1)
    truth = src[None] + (t - frames.view(1, 2, 1, 1).double()) * vel
    loss = WarmupLoss(mapping, src, frames)
    assert float(loss(points=truth)) == 0.0
    off = truth.clone()
    off[1, 0, 2, 1] -= 0.25
    assert float(loss(points=off)) == pytest.approx(0.25)
    assert not loss.target_uv.requires_grad
    p = (torch.rand(3, 2, 4, 2, dtype=torch.float64) * 10).requires_grad_(True)
    wl = WarmupLoss(_wavy, src.requires_grad_(True), frames)
    assert not wl.target_uv.requires_grad
    assert torch.autograd.gradcheck(lambda q: wl(points=q), (p,))
    q = p.detach()
    assert float(WarmupLoss(_wavy, src, frames, reduction="mean")(points=q)) == pytest.approx(
        float(wl(points=q)) / (3 * 2 * 4), rel=1e-12
    )


def test_atlas_losses_bad_input():
    mapping, _ = _translation()
    with pytest.raises(ValueError, match="points"):
        ConsistencyLoss(mapping)(points=torch.rand(3, 2, 3, 2))
    with pytest.raises(TypeError, match="mapping"):
        ConsistencyLoss(3)
    with pytest.raises(ValueError, match="reduction"):
        ConsistencyLoss(mapping, reduction="max")
    with pytest.raises(ValueError, match="source_frames"):
        WarmupLoss(mapping, torch.rand(2, 4, 2), torch.tensor([0, 1, 2]))
    with pytest.raises(ValueError, match="source_points"):
        WarmupLoss(mapping, torch.rand(2, 3, 2), torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="N = 2"):
        WarmupLoss(mapping, torch.rand(2, 4, 2), torch.tensor([0, 1]))(
            points=torch.rand(1, 3, 4, 2)
        )
    with pytest.raises(ValueError, match="mapping"):
        ConsistencyLoss(lambda xy, t: xy[..., 0])(points=torch.rand(2, 1, 4, 2))


@given(st.integers(2, 5), st.integers(1, 4), st.floats(-3, 3), st.floats(-3, 3))
def test_consistency_is_invariant_to_the_motion_it_follows(t_count, n, vx, vy):
    # Points that follow the mapping's own motion cost nothing, whatever the motion.
    vel = torch.tensor([vx, vy], dtype=torch.float64)

    def mapping(xy, t):
        return xy - t[..., None].to(xy.dtype) * vel

    base = torch.rand(n, 4, 2, dtype=torch.float64) * 50
    pts = base[None] + torch.arange(t_count, dtype=torch.float64).view(-1, 1, 1, 1) * vel
    assert float(ConsistencyLoss(mapping)(points=pts)) < 1e-9 * t_count * n
    assert math.isfinite(float(ConsistencyLoss(mapping, reduction="mean")(points=pts)))


def test_atlas_losses_with_a_layered_atlas():
    atlas_mod = pytest.importorskip("vecsketch.atlas")
    try:
        atlas = atlas_mod.LayeredAtlas(atlas_mod.AtlasConfig(), 48, 64, 5).requires_grad_(False)
    except Exception as exc:  # pragma: no cover - depends on the colleague's module state
        pytest.skip(f"LayeredAtlas could not be built: {exc}")
    from vecsketch.init import warmup

    g = torch.Generator().manual_seed(0)
    src = torch.rand(3, 4, 2, generator=g) * 40 + 4
    frames = torch.tensor([0, 2, 4])
    # A fresh atlas maps a pixel to the same place in every frame: jitter the copies.
    points = src[None] + 3.0 * torch.randn(5, 3, 4, 2, generator=g)
    cons = ConsistencyLoss(atlas.map_foreground)
    p = points.clone().requires_grad_(True)
    cons(points=p).backward()
    assert p.grad is not None and float(p.grad.abs().sum()) > 0
    loss = WarmupLoss(atlas.map_foreground, src, frames)
    before = float(loss(points=points))
    after = float(
        loss(points=warmup(points, atlas.map_foreground, src, frames, steps=60, progress=False))
    )
    assert after < 0.5 * before


def test_semantic_non_square_frames_follow_clip_preprocessing():
    """CLIP resizes the short side and centre-crops; "squash" distorts to a square instead."""
    tower = TinyResNetTower()  # input resolution 32
    g = torch.Generator().manual_seed(5)
    wide = torch.rand(1, 3, 40, 80, generator=g)  # 1:2 frames
    sk = torch.rand(1, 3, 40, 80, generator=g)
    seen = {}
    for mode in ("clip", "squash"):
        loss = SemanticLoss(tower, num_augs=0, embedding_weight=0.0, resize=mode)
        seen[mode] = float(loss(rendered=sk, targets=wide))
    import torch.nn.functional as F

    from vecsketch.losses import clip_normalize

    def direct(a, b):
        fa = tower.forward_features(clip_normalize(a), ["layer2", "layer3"])
        fb = tower.forward_features(clip_normalize(b), ["layer2", "layer3"])
        return float(sum((fa[k] - fb[k]).square().mean() for k in ("layer2", "layer3")))

    def clip_way(x):  # short side 40 -> 32: 32 x 64, then the centre 32 x 32
        y = F.interpolate(x, size=(32, 64), mode="bilinear", align_corners=False, antialias=True)
        return y[..., :, 16:48]

    def squash(x):
        return F.interpolate(x, size=(32, 32), mode="bilinear", align_corners=False, antialias=True)

    assert seen["clip"] == pytest.approx(direct(clip_way(sk), clip_way(wide)), rel=1e-5)
    assert seen["squash"] == pytest.approx(direct(squash(sk), squash(wide)), rel=1e-5)
    assert seen["clip"] != pytest.approx(seen["squash"], rel=1e-3)
    # square frames are the same either way
    sq, sq2 = torch.rand(1, 3, 48, 48, generator=g), torch.rand(1, 3, 48, 48, generator=g)
    a = SemanticLoss(tower, num_augs=0, resize="clip")(rendered=sq, targets=sq2)
    b = SemanticLoss(tower, num_augs=0, resize="squash")(rendered=sq, targets=sq2)
    assert float(a) == pytest.approx(float(b), rel=1e-6)
    with pytest.raises(ValueError, match="resize"):
        SemanticLoss(tower, resize="stretch")

"""The terms that keep strokes on moving objects: flow-chain consistency, the object region, the
stroke-shape prior and flow tracking, against analytic motions, hand-computed values, naive loops
and finite differences."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from vecsketch.data import synthetic_clip
from vecsketch.flow import FlowField
from vecsketch.init import track_strokes
from vecsketch.losses import (
    LossContext,
    MotionConsistencyLoss,
    ObjectRegionLoss,
    StrokeShapeLoss,
    distance_to_region,
)
from vecsketch.metrics import affine_point_map, motion_from_affine, motion_from_callable


@pytest.fixture(scope="module")
def clip():
    return synthetic_clip(frames=5, size=40, seed=3, dtype=torch.float64)


def _moved_by(clip, src_points, src_frame):
    """Ground truth: the strokes of frame src_frame carried to every frame by the affines."""
    fn = affine_point_map(clip.foreground_affine)
    return torch.stack([fn(src_frame, t, src_points) for t in range(len(clip))])


# ----------------------------------------------------------------------------- motion term
def test_motion_loss_is_zero_on_the_true_motion_and_counts_the_motion_otherwise(clip):
    motion = motion_from_affine(clip)
    src = torch.tensor([[[14.0, 15.0], [17.0, 13.0], [20.0, 18.0], [22.0, 21.0]]], dtype=torch.float64)
    follow = _moved_by(clip, src, 2)  # (T, 1, 4, 2)
    loss = MotionConsistencyLoss(motion, epsilon=0.0)  # L1: values by hand
    # An affine displacement field is linear, so its bilinear reading is exact.
    assert float(loss(points=follow)) == pytest.approx(0.0, abs=1e-9)
    # Static strokes: each pair costs |A_{t+1} A_t^-1 p - p|_1 forwards and the same backwards.
    still = src.expand(len(clip), 1, 4, 2).clone()
    fn = affine_point_map(clip.foreground_affine)
    want = sum(
        float((fn(t, t + 1, src[0]) - src[0]).abs().sum() + (fn(t + 1, t, src[0]) - src[0]).abs().sum())
        for t in range(len(clip) - 1)
    )
    assert float(loss(still)) == pytest.approx(want, rel=1e-9)  # positional points, as named
    one_way = MotionConsistencyLoss(motion, both_directions=False, epsilon=0.0)
    fwd = sum(float((fn(t, t + 1, src[0]) - src[0]).abs().sum()) for t in range(len(clip) - 1))
    assert float(one_way(points=still)) == pytest.approx(fwd, rel=1e-9)
    mean = MotionConsistencyLoss(motion, reduction="mean", epsilon=0.0)
    assert float(mean(points=still)) == pytest.approx(want / (2 * 4 * (len(clip) - 1)), rel=1e-9)


def test_motion_loss_ignores_points_where_the_motion_is_unknown():
    t, h, w = 3, 16, 16
    shift = lambda s, d, xy: xy + torch.tensor([1.0, 0.0], dtype=xy.dtype) * (d - s)  # noqa: E731
    m = motion_from_callable(shift, t, h, w, dtype=torch.float64)
    m.forward_valid[:, :, :, :8] = False  # left half unknown forwards
    m.backward_valid[:] = False
    pts = torch.zeros(t, 2, 4, 2, dtype=torch.float64)
    pts[:, 0] = torch.tensor([3.0, 8.0], dtype=torch.float64)  # in the unknown half: ignored
    pts[:, 1] = torch.tensor([12.0, 8.0], dtype=torch.float64)  # known: 1 px off per pair
    value = MotionConsistencyLoss(m, epsilon=0.0)(points=pts)
    assert float(value) == pytest.approx(1.0 * 4 * (t - 1))
    # the gradient of an unknown point is zero, a known one is pulled along the motion
    p = pts.clone().requires_grad_(True)
    MotionConsistencyLoss(m, epsilon=0.0)(points=p).backward()
    assert torch.all(p.grad[:, 0] == 0)
    assert float(p.grad[1:, 1, :, 0].sum()) < 0  # frame t+1 is pulled to +x


def test_motion_loss_matches_a_naive_loop_and_gradcheck(clip):
    motion = motion_from_affine(clip)
    g = torch.Generator().manual_seed(0)
    pts = 8 + 24 * torch.rand(len(clip), 3, 4, 2, generator=g, dtype=torch.float64)
    loss = MotionConsistencyLoss(motion, epsilon=0.0)
    fn = affine_point_map(clip.foreground_affine)
    naive = 0.0
    for t in range(len(clip) - 1):
        for n in range(3):
            for k in range(4):
                p, q = pts[t, n, k], pts[t + 1, n, k]
                naive += float((q - fn(t, t + 1, p[None])[0]).abs().sum())
                naive += float((p - fn(t + 1, t, q[None])[0]).abs().sum())
    assert float(loss(points=pts)) == pytest.approx(naive, rel=1e-9)
    # The gradient is the one of the terms with their targets held fixed (a stop-gradient on
    # where the motion carries the neighbour): a per-point loop with detached targets.
    x = pts.clone().requires_grad_(True)
    loss(points=x).backward()
    y = pts.clone().requires_grad_(True)
    ref = 0.0
    for t in range(len(clip) - 1):
        fwd_target = fn(t, t + 1, y[t].reshape(-1, 2)).detach()
        bwd_target = fn(t + 1, t, y[t + 1].reshape(-1, 2)).detach()
        ref = ref + (y[t + 1].reshape(-1, 2) - fwd_target).abs().sum()
        ref = ref + (y[t].reshape(-1, 2) - bwd_target).abs().sum()
    ref.backward()
    assert torch.allclose(x.grad, y.grad, atol=1e-12)


def test_motion_loss_charbonnier_is_quadratic_near_consistency_and_l1_far(clip):
    motion = motion_from_affine(clip)
    src = torch.tensor([[[14.0, 15.0], [17.0, 13.0], [20.0, 18.0], [22.0, 21.0]]], dtype=torch.float64)
    follow = _moved_by(clip, src, 0)
    eps = 0.5
    loss = MotionConsistencyLoss(motion, both_directions=False, epsilon=eps)
    for shift in (0.01, 0.1, 3.0, 30.0):
        p = follow.clone()
        p[-1, :, :, 0] += shift  # the last frame moved right: its 4 points off by (shift, 0)
        want = 4 * (((shift**2 + eps**2) ** 0.5) - eps)
        assert float(loss(points=p)) == pytest.approx(want, rel=1e-7, abs=1e-12)
        x = p.clone().requires_grad_(True)
        loss(points=x).backward()
        g = float(x.grad[-1, 0, 0, 0])
        assert g == pytest.approx(shift / (shift**2 + eps**2) ** 0.5, rel=1e-7)
    with pytest.raises(ValueError, match="epsilon"):
        MotionConsistencyLoss(motion, epsilon=-1)


def test_motion_loss_accepts_a_flow_field_and_checks_its_input(clip):
    t, h, w = len(clip), clip.height, clip.width
    z = torch.zeros(t - 1, 2, h, w)
    ok = torch.ones(t - 1, 1, h, w, dtype=torch.bool)
    loss = MotionConsistencyLoss(FlowField(z, z, ok, ok), masks=clip.masks)
    still = torch.full((t, 2, 4, 2), 10.0, dtype=torch.float64)
    assert float(loss(points=still)) == 0.0
    with pytest.raises(TypeError, match="Motion"):
        MotionConsistencyLoss("flow")
    with pytest.raises(ValueError, match="frames"):
        loss(points=still[:2])
    with pytest.raises(ValueError, match=r"\(T, N, 4, 2\)"):
        loss(points=still[..., 0])


# ----------------------------------------------------------------------------- region term
def test_region_distance_is_euclidean_and_the_loss_is_the_excess():
    h = w = 20
    mask = torch.zeros(2, 1, h, w, dtype=torch.bool)
    mask[:, :, :, :10] = True  # the left half: the region ends at x = 10
    d = distance_to_region(mask)
    assert float(d[0, 0, 5, 14]) == pytest.approx(4.5) and float(d[0, 0, 5, 3]) == 0.0
    loss = ObjectRegionLoss(mask, margin=1.0, samples=4)
    # a vertical stroke at x = 15.5: 5.5 px from the region, 4.5 px past the margin
    stroke = torch.tensor([[[15.5, 4.0], [15.5, 8.0], [15.5, 12.0], [15.5, 16.0]]])
    pts = stroke.expand(2, 1, 4, 2).double()
    assert float(loss(points=pts)) == pytest.approx(2 * 4 * 4.5, rel=1e-6)
    inside = pts.clone()
    inside[..., 0] = 4.0
    assert float(loss(points=inside)) == 0.0
    # past the frame's edge (x = 20) the distance keeps growing: the field's border value (the
    # last pixel centre, 9.5 px) plus how far past the edge the point is
    out = pts.clone()
    out[..., 0] = 25.5
    assert float(loss(points=out)) == pytest.approx(2 * 4 * (9.5 + 5.5 - 1.0), rel=1e-6)
    p = pts.clone().requires_grad_(True)
    loss(points=p).backward()
    assert torch.all(p.grad[..., 0] > 0)  # descending moves the stroke left, onto the object


def test_region_loss_bad_input():
    m = torch.ones(2, 1, 8, 8, dtype=torch.bool)
    with pytest.raises(ValueError, match="margin"):
        ObjectRegionLoss(m, margin=-1)
    with pytest.raises(ValueError, match="samples"):
        ObjectRegionLoss(m, samples=1)
    with pytest.raises(ValueError, match="masks"):
        ObjectRegionLoss(torch.ones(8, 8, dtype=torch.bool))
    with pytest.raises(ValueError, match="frames"):
        ObjectRegionLoss(m)(points=torch.zeros(3, 1, 4, 2))


# ----------------------------------------------------------------------------- shape prior
def test_shape_prior_values():
    loss = StrokeShapeLoss(bend_weight=1.0, min_length=0.0)
    line = torch.tensor([[[[0.0, 0.0], [3.0, 4.0], [6.0, 8.0], [9.0, 12.0]]]])
    assert float(loss(points=line)) == pytest.approx(0.0, abs=1e-12)
    hook = torch.tensor([[[[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]]]])
    # d = (4,0), (0,3), (-4,0); dd = (-4,3), (-4,-3); |dd|^2 = 50; l = 11
    assert float(loss(points=hook)) == pytest.approx(50.0 / (121.0 + 1.0), rel=1e-6)
    short = StrokeShapeLoss(bend_weight=0.0, min_length=20.0)
    assert float(short(points=line)) == pytest.approx(5.0, rel=1e-6)
    assert float(short(points=line, rendered=None)) == pytest.approx(5.0, rel=1e-6)
    with pytest.raises(ValueError, match="min_length"):
        StrokeShapeLoss(min_length=-1)


@settings(max_examples=40, deadline=None)
@given(st.floats(0.01, 100.0), st.floats(-50, 50), st.floats(-50, 50), st.floats(0, 2 * math.pi))
def test_shape_prior_bend_is_invariant_to_moves_and_rotations(scale, dx, dy, angle):
    g = torch.Generator().manual_seed(1)
    p = torch.randn(1, 3, 4, 2, generator=g, dtype=torch.float64) * 10
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    q = p @ rot.T + torch.tensor([dx, dy], dtype=torch.float64)
    loss = StrokeShapeLoss()
    assert float(loss(points=q)) == pytest.approx(float(loss(points=p)), rel=1e-9, abs=1e-12)
    # finite for coincident points, and gradcheck away from them
    assert torch.isfinite(loss(points=torch.zeros(1, 1, 4, 2)))
    x = p.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: loss(points=t), (x,), eps=1e-6, atol=1e-6)


# ----------------------------------------------------------------------------- tracking
def test_tracking_along_the_true_motion_reproduces_it(clip):
    motion = motion_from_affine(clip)
    src = torch.tensor(
        [[[14.0, 15.0], [17.0, 13.0], [20.0, 18.0], [22.0, 21.0]],
         [[18.0, 20.0], [19.0, 22.0], [21.0, 24.0], [23.0, 23.0]]], dtype=torch.float64,
    )  # fmt: skip
    frames = torch.tensor([0, 3])
    pts, known = track_strokes(src, frames, motion)
    assert pts.shape == (len(clip), 2, 4, 2) and known.shape == (len(clip), 2, 4)
    for n, f in enumerate(frames.tolist()):
        truth = _moved_by(clip, src[n], f)
        assert torch.allclose(pts[:, n], truth, atol=1e-9)
        assert torch.equal(pts[f, n], src[n])  # the source copy is exact
    assert bool(known.all())


def test_tracking_marks_broken_chains_and_checks_input():
    t, h, w = 4, 12, 12
    still = lambda s, d, xy: xy.clone()  # noqa: E731
    m = motion_from_callable(still, t, h, w, dtype=torch.float64)
    m.forward_valid[1] = False  # frame 1 -> 2 fails its check everywhere
    src = torch.full((1, 4, 2), 5.0, dtype=torch.float64)
    pts, known = track_strokes(src, torch.tensor([0]), m)
    assert known[:2].all() and not known[2:].any()
    assert torch.allclose(pts, src.expand(t, 1, 4, 2))
    with pytest.raises(ValueError, match="source_frames"):
        track_strokes(src, torch.tensor([4]), m)
    with pytest.raises(ValueError, match="source_frames"):
        track_strokes(src, torch.tensor([0.0]), m)
    with pytest.raises(TypeError, match="Motion"):
        track_strokes(src, torch.tensor([0]), None)


def test_point_losses_take_a_context_keywords_or_the_points():
    pts = torch.rand(2, 3, 4, 2) * 10
    loss = StrokeShapeLoss()
    a = loss(pts)
    assert torch.equal(a, loss(points=pts)) and torch.equal(a, loss(LossContext(points=pts)))
    with pytest.raises(TypeError, match="twice"):
        loss(pts, points=pts)

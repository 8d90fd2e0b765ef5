"""Issue 16's measures against independent truth: analytic scenes whose flicker, jitter and flow
floor are known by hand (a disc translating by an integer shift with its exact flow, a stroke
that hides for a frame, a column of edge pixels under two flows that disagree by one pixel)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from vecsketch.data import synthetic_clip
from vecsketch.flow import FlowField, compute_flow
from vecsketch.metrics import (
    DEFAULT_VISIBLE_RATIO,
    RATIO_BLUR,
    RATIO_DILATE,
    FlickerRatioResult,
    FlowFloorResult,
    canny_edges,
    canny_sketch,
    chamfer_fidelity,
    dilate_masks,
    edge_sketch,
    evaluate,
    flicker,
    flicker_ratio,
    flow_floor,
    motion_from_callable,
    motion_from_flow,
    stroke_jitter,
    visible_strokes,
    warp,
)
from vecsketch.sketch_video import SketchVideo
from vecsketch.video import Clip

H = W = 48


def disc_ink(cx: float, cy: float, r: float) -> np.ndarray:
    """(H, W) binary ink of a disc: pixel centres within r of (cx, cy)."""
    y, x = np.mgrid[0:H, 0:W] + 0.5
    return ((x - cx) ** 2 + (y - cy) ** 2 <= r * r).astype(np.float64)


def translating_disc(shift: tuple[int, int], frames: int = 4, r: float = 6.0):
    """Sketch frames (T, 1, H, W) of a disc moving by ``shift`` px per frame, its masks, and the
    exact forward flow (T-1, 2, H, W) = ``shift`` everywhere."""
    dx, dy = shift
    # Centred on the canvas over the clip, so that the blur never reaches the border.
    c = (frames - 1) / 2
    ink = np.stack([disc_ink(W / 2 + (k - c) * dx, H / 2 + (k - c) * dy, r) for k in range(frames)])
    sketch = torch.from_numpy(1.0 - ink)[:, None]
    masks = torch.from_numpy(ink > 0)[:, None]
    flow = torch.zeros(frames - 1, 2, H, W, dtype=torch.float64)
    flow[:, 0], flow[:, 1] = float(dx), float(dy)
    return sketch, masks, flow


# ----------------------------------------------------------------------------- flicker


@given(dx=st.integers(-3, 3), dy=st.integers(-3, 3), r=st.floats(3.0, 7.0))
def test_flicker_ratio_of_a_disc_moving_with_its_exact_flow_is_zero(dx, dy, r):
    sketch, masks, flow = translating_disc((dx, dy), r=r)
    res = flicker_ratio(sketch, None, flow=flow, masks=masks)
    assert isinstance(res, FlickerRatioResult) and res.per_pair.shape == (3,)
    # An integer shift samples pixel centres exactly, and the blur (away from the border)
    # commutes with the shift: only float rounding is left.
    assert res.mean < 1e-12
    if (dx, dy) != (0, 0):  # the wrong (zero) flow sees the motion
        assert flicker_ratio(sketch, None, flow=torch.zeros_like(flow), masks=masks).mean > 0.05


@given(dx=st.integers(-3, 3), dy=st.integers(-3, 3))
def test_flicker_ratio_without_blur_counts_changed_pixels_over_the_ink_of_frame_t(dx, dy):
    """Zero flow, no blur, binary ink: per pair |S_t xor S_{t+1}| in R_t over |S_t in R_t|."""
    sketch, masks, flow = translating_disc((dx, dy))
    res = flicker_ratio(sketch, None, flow=torch.zeros_like(flow), masks=masks, blur=0, dilate=3)
    ink = (1.0 - sketch[:, 0].numpy()) > 0.5
    for t in range(3):
        # R_t by hand: pixels within 3 px (centre to centre) of a mask pixel of frame t.
        iy, ix = np.nonzero(masks[t, 0].numpy())
        yy, xx = np.mgrid[0:H, 0:W]
        d2 = (yy[..., None] - iy) ** 2 + (xx[..., None] - ix) ** 2
        region = (d2 <= 9).any(-1)
        want = (ink[t] ^ ink[t + 1])[region].sum() / ink[t][region].sum()
        assert res.per_pair[t].item() == pytest.approx(want, abs=1e-12)


def test_flicker_ratio_defaults_and_regions():
    assert (RATIO_BLUR, RATIO_DILATE) == (1.5, 8)  # the issue's G and R_t
    sketch, masks, flow = translating_disc((2, 1))
    blank = torch.ones_like(sketch)
    # No ink in frame t: the pair is undefined (NaN), not a perfect 0.
    res = flicker_ratio(blank, None, flow=flow, masks=masks)
    assert torch.isnan(res.per_pair).all() and math.isnan(res.mean)
    maps = flicker_ratio(sketch, None, flow=torch.zeros_like(flow), masks=masks,
                         return_maps=True).maps  # fmt: skip
    outside = ~dilate_masks(masks, RATIO_DILATE)[:-1]
    assert maps.shape == (3, 1, H, W) and maps[outside].abs().max() == 0 and maps.max() > 0


def test_flicker_ratio_input_errors():
    sketch, masks, flow = translating_disc((1, 0))
    with pytest.raises(ValueError, match="flow must have shape"):
        flicker_ratio(sketch, None, flow=flow[:2], masks=masks)
    with pytest.raises(ValueError, match="needs the input clip"):
        flicker_ratio(sketch, None, flow="dis")
    with pytest.raises(ValueError, match="flow must be one of"):
        flicker_ratio(sketch, None, flow="lucas-kanade")
    with pytest.raises(TypeError, match="flow must be one of"):
        flicker_ratio(sketch, None, flow=3)
    with pytest.raises(TypeError, match="clip must be"):
        flicker_ratio(sketch, masks, flow=flow)


def test_flicker_ratio_reads_the_named_flow_of_the_clip():
    clip = synthetic_clip(frames=5, size=32, seed=0)
    frames = canny_sketch(clip)
    for name in ("dis", "farneback"):
        field = compute_flow(clip, method=name)
        want = flicker_ratio(frames, clip, flow=field.forward)
        got = flicker_ratio(frames, clip, flow=name)
        assert got.mean == want.mean
    assert flicker_ratio(frames, clip, flow="dis").mean != flicker_ratio(
        frames, clip, flow="farneback").mean  # fmt: skip


def test_legacy_flicker_with_the_exact_flow_of_a_translating_disc_is_zero():
    sketch, masks, flow = translating_disc((2, -1))
    ok = torch.ones(3, 1, H, W, dtype=torch.bool)
    back = -flow
    motion = motion_from_flow(FlowField(flow.float(), back.float(), ok, ok), masks)
    assert flicker(sketch.float(), motion=motion).relative < 1e-6


def test_flicker_flow_argument_is_that_flow_of_the_clip():
    clip = synthetic_clip(frames=5, size=32, seed=0)
    frames = canny_sketch(clip)
    exact = flicker(frames, motion=clip)  # flow=None: the motion as given (affines)
    for name in ("dis", "farneback"):
        want = flicker(frames, motion=motion_from_flow(compute_flow(clip, method=name), clip.masks))
        got = flicker(frames, motion=clip, flow=name)
        assert got.relative == want.relative and got.mean == want.mean
        assert got.relative != exact.relative
    with pytest.raises(TypeError, match="motion must be the input"):
        flicker(frames, motion=motion_from_flow(compute_flow(clip), clip.masks), flow="dis")
    with pytest.raises(ValueError, match="flow must be None or one of"):
        flicker(frames, motion=clip, flow="raft")


# ----------------------------------------------------------------------------- jitter


def test_visible_strokes_is_width_above_a_share_of_the_frames_widest():
    widths = torch.tensor([[1.0, 0.3, 0.31, 0.0], [0.0, 0.0, 0.0, 0.0], [4.0, 2.0, 1.0, 1.3]])
    want = [[True, False, True, False], [False] * 4, [True, True, False, True]]
    assert visible_strokes(widths).tolist() == want and DEFAULT_VISIBLE_RATIO == 0.3
    assert visible_strokes(widths, ratio=0.0).tolist() == (widths > 0).tolist()
    with pytest.raises(ValueError, match="ratio must be"):
        visible_strokes(widths, ratio=1.0)
    with pytest.raises(ValueError, match="widths must have shape"):
        visible_strokes(widths[0])


@given(st.lists(st.lists(st.floats(0.0, 5.0), min_size=3, max_size=3), min_size=1, max_size=4),
       st.floats(0.0, 0.9))  # fmt: skip
def test_visible_strokes_matches_its_definition(rows, ratio):
    widths = torch.tensor(rows, dtype=torch.float64)
    got = visible_strokes(widths, ratio=ratio).tolist()
    assert got == [[w > ratio * max(row) for w in row] for row in rows]


def _pan(src, dst, xy):  # everything moves (2, 1) px per frame
    return xy + torch.tensor([2.0, 1.0], dtype=xy.dtype) * (dst - src)


def _attached_points(t: int = 5, n: int = 6) -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    base = 10.0 + 20.0 * torch.rand(n, 4, 2, generator=g, dtype=torch.float64)
    steps = torch.arange(t, dtype=torch.float64)[:, None, None, None]
    return base + steps * torch.tensor([2.0, 1.0], dtype=torch.float64)


def test_a_stroke_reborn_while_hidden_is_not_jitter():
    t, n = 5, 6
    points = _attached_points(t, n)
    motion = motion_from_callable(_pan, t, 64, 64)
    widths = torch.full((t, n), 2.0, dtype=torch.float64)
    # Stroke 3 retires in frame 2 (hidden) and is reborn elsewhere from frame 3 on.
    widths[2, 3] = 0.0
    points[3:, 3] += torch.tensor([25.0, -7.0], dtype=torch.float64)
    # Stroke 1 is drawn in every frame but sits 5 px off its path in frame 1: real jitter.
    points[1, 1] += torch.tensor([3.0, 4.0], dtype=torch.float64)

    old = stroke_jitter(points, motion=motion, size=(64, 64))  # no widths: every stroke
    every = stroke_jitter(points, motion=motion, size=(64, 64), widths=widths, visible=False)
    assert torch.equal(old.errors, every.errors) and old.strokes is None is every.strokes
    vis = stroke_jitter(points, motion=motion, size=(64, 64), widths=widths)  # the default
    assert vis.strokes.shape == (t - 1, n)
    assert vis.strokes[:, 3].tolist() == [True, False, False, True]
    # By hand: every pair counts 6 strokes x 4 points, but stroke 3 is out of pairs 1 and 2;
    # stroke 1's 4 points err by 5 px in pairs 0 and 1, every other point by 0.
    assert vis.count.tolist() == [24, 20, 20, 24]
    assert vis.mean == pytest.approx(5.0 * 8 / 88, abs=1e-12)
    assert vis.per_pair.tolist() == pytest.approx([20 / 24, 20 / 20, 0.0, 0.0], abs=1e-12)
    # Every stroke counted: the rebirth's 26 px jump dominates.
    assert old.mean > 3 * vis.mean and old.count.tolist() == [24] * 4

    explicit = stroke_jitter(points, motion=motion, size=(64, 64), visible=visible_strokes(widths))
    assert explicit.mean == vis.mean


def test_visible_jitter_input_errors():
    points = _attached_points()
    motion = motion_from_callable(_pan, 5, 64, 64)
    with pytest.raises(ValueError, match="visible=True needs widths"):
        stroke_jitter(points, motion=motion, size=(64, 64), visible=True)
    with pytest.raises(ValueError, match="widths must have shape"):
        stroke_jitter(points, motion=motion, size=(64, 64), widths=torch.ones(5, 2))
    with pytest.raises(ValueError, match="visible must be"):
        stroke_jitter(points, motion=motion, size=(64, 64), visible=torch.ones(5, 6))
    with pytest.raises(TypeError, match="visible must be"):
        stroke_jitter(points, motion=motion, size=(64, 64), visible="yes")


# ----------------------------------------------------------------------------- flow floor


def _column_edges(frames: int = 3, col: int = 20) -> torch.Tensor:
    e = torch.zeros(frames, 1, H, W, dtype=torch.bool)
    e[..., col] = True
    return e


def test_flow_floor_of_identical_flows_is_zero():
    frames = torch.rand(3, 3, H, W, generator=torch.Generator().manual_seed(0))
    f = torch.randn(2, 2, H, W, generator=torch.Generator().manual_seed(1))
    res = flow_floor(frames, flows=(f, f.clone()), edges=_column_edges())
    assert isinstance(res, FlowFloorResult) and res.per_pair.tolist() == [0.0, 0.0]
    assert res.mean == 0.0


def test_flow_floor_of_a_one_pixel_disagreement_is_known_by_hand():
    """A full-height column of edge pixels, reference flow 0, other flow 1 px right.

    Unblurred: the other warp lights the column to the left instead, so |a - b| has two columns
    for a's one: 2. Blurred by G (sigma 1.5): each row of a is the sampled Gaussian kernel k
    (the blur along the column leaves a full-height column unchanged) and b is k shifted by one;
    for a unimodal profile sum |k_i - k_{i+1}| = 2 max k and sum k = 1: the floor is 2 k_0."""
    frames = torch.rand(3, 3, H, W, generator=torch.Generator().manual_seed(0),
                        dtype=torch.float64)  # fmt: skip
    ref = torch.zeros(2, 2, H, W, dtype=torch.float64)
    other = ref.clone()
    other[:, 0] = 1.0
    edges = _column_edges()
    raw = flow_floor(frames, flows=(ref, other), edges=edges, blur=0)
    assert raw.per_pair.tolist() == pytest.approx([2.0, 2.0], abs=1e-12)
    r = int(4 * 1.5 + 0.5)
    k0 = 1.0 / sum(math.exp(-(i * i) / (2 * 1.5**2)) for i in range(-r, r + 1))
    blurred = flow_floor(frames, flows=(ref, other), edges=edges)
    assert blurred.mean == pytest.approx(2 * k0, abs=1e-9)
    # Inside a region that holds only the column and its left neighbour, b's column is still
    # counted but a's right tail is cut: by hand, with blur 0 and masks dilated 0 px.
    masks = torch.zeros(3, 1, H, W, dtype=torch.bool)
    masks[..., 19:21] = True
    assert flow_floor(frames, masks, flows=(ref, other), edges=edges, blur=0,
                      dilate=0).mean == pytest.approx(2.0)  # fmt: skip
    masks[..., 19] = False  # only the column: |a - b| = 1 there, a = 1
    assert flow_floor(frames, masks, flows=(ref, other), edges=edges, blur=0,
                      dilate=0).mean == pytest.approx(1.0)  # fmt: skip


@given(seed=st.integers(0, 2**16), scale=st.floats(0.0, 3.0))
def test_flow_floor_is_the_other_flows_flicker_of_ink_moving_with_the_reference(seed, scale):
    """The issue's reading of the floor, checked through flicker_ratio (unblurred, so that
    'blur then warp' and 'warp then blur' agree): S_1 = E_1, S_0 = warp(E_1, reference)."""
    g = torch.Generator().manual_seed(seed)
    edges = torch.rand(2, 1, H, W, generator=g, dtype=torch.float64) > 0.9
    ref = scale * torch.randn(1, 2, H, W, generator=g, dtype=torch.float64)
    other = scale * torch.randn(1, 2, H, W, generator=g, dtype=torch.float64)
    masks = torch.zeros(2, 1, H, W, dtype=torch.bool)
    masks[..., 10:30, 8:40] = True
    frames = torch.rand(2, 3, H, W, generator=g, dtype=torch.float64)
    floor = flow_floor(frames, masks, flows=(ref, other), edges=edges, blur=0)
    e1 = edges[1:].double()
    ink = torch.cat([warp(e1, ref), e1])
    moving_with_ref = flicker_ratio(1.0 - ink, None, flow=other, masks=masks, blur=0)
    assert flicker_ratio(1.0 - ink, None, flow=ref, masks=masks, blur=0).mean < 1e-12
    if math.isnan(floor.mean):
        assert math.isnan(moving_with_ref.mean)
    else:
        assert moving_with_ref.mean == pytest.approx(floor.mean, rel=1e-9, abs=1e-12)


def test_flow_floor_of_a_clip_uses_its_canny_edges_and_named_flows():
    clip = synthetic_clip(frames=4, size=32, seed=0)
    dis, fb = compute_flow(clip, method="dis"), compute_flow(clip, method="farneback")
    got = flow_floor(clip)
    want = flow_floor(clip, flows=(dis.forward, fb), edges=canny_edges(clip.frames))
    assert got.mean == want.mean and got.per_pair.shape == (3,) and got.mean > 0
    with pytest.raises(TypeError, match="flows must be a pair"):
        flow_floor(clip, flows="dis")
    with pytest.raises(ValueError, match="edges must have shape"):
        flow_floor(clip, edges=canny_edges(clip.frames)[:2])
    with pytest.raises(TypeError, match="clip must be"):
        flow_floor([clip])


# ----------------------------------------------------------------------------- fidelity, baselines


def test_worst_frame_recall_is_the_minimum_over_frames():
    clip = synthetic_clip(frames=5, size=48, seed=0)
    sketch = canny_sketch(clip)  # the edge set itself: recall 1 in every frame
    assert chamfer_fidelity(sketch, clip).worst_edge_recall == 1.0
    sketch[2] = 1.0  # a blank frame recalls none of its edges
    res = chamfer_fidelity(sketch, clip)
    assert res.worst_edge_recall == 0.0 and res.mean_edge_recall == pytest.approx(4 / 5)
    assert res.worst_edge_recall == float(res.edge_recall.min())


def test_edge_sketch_is_the_canny_baseline_for_canny_edges_and_draws_soft_maps():
    clip = synthetic_clip(frames=3, size=32, seed=0)
    assert torch.equal(edge_sketch(canny_edges(clip.frames), masks=clip.masks), canny_sketch(clip))
    soft = torch.zeros(3, 1, 32, 32, dtype=torch.float64)
    soft[..., 5, 5] = 0.25
    drawn = edge_sketch(soft)
    assert drawn.shape == (3, 3, 32, 32) and drawn.dtype == torch.float64
    assert drawn[0, :, 5, 5].tolist() == [0.75] * 3 and drawn.min() == 0.75
    with pytest.raises(ValueError, match="values in"):
        edge_sketch(soft * 8)
    with pytest.raises(TypeError, match="bool or float"):
        edge_sketch(soft.long())
    with pytest.raises(ValueError, match="masks must be"):
        edge_sketch(soft, masks=clip.masks[:2])


def test_evaluate_reports_the_issue_16_keys():
    clip = synthetic_clip(frames=5, size=32, seed=0)
    from vecsketch.export.demo import demo_sketch

    video = demo_sketch(clip)
    widths = video.widths.clone()
    widths[2, 0] = 0.0  # stroke 0 hidden in frame 2
    video = SketchVideo(video.points, widths, video.colors, 32, 32)
    out = evaluate(video, clip, flows=("dis", "farneback"))
    frames = video.render()
    assert out["flicker_dis"] == flicker_ratio(frames, clip, flow="dis").mean
    assert out["flicker_farneback"] == flicker_ratio(frames, clip, flow="farneback").mean
    assert out["jitter"] == stroke_jitter(video.points, motion=clip).mean  # unchanged
    assert out["jitter_visible"] == stroke_jitter(video.points, motion=clip, widths=widths).mean
    assert out["edge_recall_worst"] == chamfer_fidelity(frames, clip).worst_edge_recall
    assert "flicker_dis" not in evaluate(frames, clip)
    with pytest.raises(TypeError, match="flows must be"):
        evaluate(frames, clip, flows="dis")


def test_clip_argument_shape_is_checked():
    clip = Clip(torch.rand(3, 3, 16, 16))
    with pytest.raises(ValueError, match="must match the clip"):
        flicker_ratio(torch.ones(4, 3, 16, 16), clip)

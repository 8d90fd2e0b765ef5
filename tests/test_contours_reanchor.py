"""Contour targets, strokes along contours, re-anchoring and per-stroke visibility, against
hand-built scenes with known contours; and the sketcher's resume through re-anchoring."""

from __future__ import annotations

import math

import pytest
import torch

from affine_atlas import AffineAtlas
from vecsketch import SketchConfig, VideoSketcher
from vecsketch.data import synthetic_clip
from vecsketch.init import (
    contour_tangents,
    cross_frame_init,
    reanchor_strokes,
    stroke_usefulness,
    tangent_strokes,
    uncovered_contours,
)
from vecsketch.losses import EdgeStructureLoss, distance_to_region
from vecsketch.losses.structure import contour_map, silhouette
from vecsketch.metrics import motion_from_callable
from vecsketch.visibility import contour_distance, stroke_visibility

pytestmark = pytest.mark.filterwarnings("ignore:no CLIP weights")


def _square_scene(t=2, h=48, w=48, lo=12, hi=36, value=0.8):
    """White frames with a faint grey square (the kind of object that fixed thresholds miss)."""
    frames = torch.ones(t, 3, h, w, dtype=torch.float64)
    frames[:, :, lo:hi, lo:hi] = value
    masks = torch.zeros(t, 1, h, w, dtype=torch.bool)
    masks[:, :, lo:hi, lo:hi] = True
    return frames, masks


def test_silhouette_is_the_inner_outline():
    _, masks = _square_scene()
    s = silhouette(masks)
    assert int(s[0].sum()) == 4 * (24 - 1)  # the ring of a 24 x 24 square
    assert bool(s[0, 0, 12, 20]) and not bool(s[0, 0, 20, 20]) and not bool(s[0, 0, 11, 20])
    full = torch.ones(1, 1, 8, 8, dtype=torch.bool)
    assert not silhouette(full).any()  # the frame's border is not an outline


def test_contour_map_finds_a_faint_square_and_its_silhouette():
    frames, masks = _square_scene(value=0.95)  # 13 grey levels of contrast
    c = contour_map(frames)
    assert c.shape == (2, 1, 48, 48) and set(c.unique().tolist()) <= {0.0, 1.0}
    # every contour pixel lies within 1.5 px of the square's edge, and the edge is found
    ys, xs = torch.nonzero(c[0, 0] > 0, as_tuple=True)
    d_edge = torch.minimum(torch.minimum((ys - 11.5).abs(), (ys - 35.5).abs()),
                           torch.minimum((xs - 11.5).abs(), (xs - 35.5).abs()))  # fmt: skip
    assert ys.numel() > 60 and float(d_edge.max()) <= 1.5
    # with masks, the silhouette is part of it even where the image has no contrast at all
    blank = torch.ones_like(frames)
    cm = contour_map(blank, masks)
    assert torch.equal(cm.bool(), silhouette(masks))
    with pytest.raises(ValueError, match="quantile"):
        contour_map(frames, quantile=1.5)
    with pytest.raises(ValueError, match="masks"):
        contour_map(frames, masks[:1])


def test_edge_loss_contour_target_uses_the_masks():
    frames, masks = _square_scene()
    loss = EdgeStructureLoss()
    assert loss.target == "contours"
    target = loss.target_map(torch.ones_like(frames), masks)
    assert torch.equal(target.bool(), silhouette(masks))
    ink_on = 1.0 - target.expand(-1, 3, -1, -1)  # a sketch that draws exactly the target
    assert float(loss(rendered=ink_on, targets=torch.ones_like(frames), masks=masks)) < 1e-6
    blank = torch.ones_like(frames)
    assert float(loss(rendered=blank, targets=torch.ones_like(frames), masks=masks)) > 0.5
    with pytest.raises(ValueError, match="masks"):
        loss(rendered=blank, targets=blank, masks=masks[:, :, :10])
    with pytest.raises(ValueError, match="target"):
        EdgeStructureLoss(target="canny")


def test_tangent_strokes_and_contour_tangents():
    start = torch.tensor([[10.0, 20.0]], dtype=torch.float64)
    s = tangent_strokes(start, torch.tensor([[0.6, 0.8]], dtype=torch.float64), 9.0)
    assert torch.allclose(s[0, 0], torch.tensor([10 - 2.7, 20 - 3.6], dtype=torch.float64))
    assert torch.allclose(s[0, 3], torch.tensor([10 + 2.7, 20 + 3.6], dtype=torch.float64))
    assert torch.allclose(s[0].mean(0), start[0])  # centred, evenly spaced
    # the contour of a square's top side runs along x, its left side along y
    frames, masks = _square_scene()
    c = contour_map(frames, masks)
    xy = torch.tensor([[24.5, 12.5], [12.5, 24.5]], dtype=torch.float64)
    t = contour_tangents(c, torch.tensor([0, 1]), xy)
    assert abs(float(t[0, 0].abs())) == pytest.approx(1.0, abs=1e-3)
    assert abs(float(t[1, 1].abs())) == pytest.approx(1.0, abs=1e-3)


def test_contour_init_puts_strokes_on_contours_along_them():
    frames, masks = _square_scene(t=3)
    g = torch.Generator().manual_seed(0)
    src, src_frames, pts = cross_frame_init(frames, 8, masks=masks[:, 0].double(), generator=g,
                                            kind="contours", length=0.25)  # fmt: skip
    d = distance_to_region(contour_map(frames, masks) > 0.5)
    useful = stroke_usefulness(src[None].expand(3, -1, -1, -1), d)
    # straight 12 px strokes centred on the square's sides lie on them (corners aside)
    assert float(useful.median()) < 1.0
    chord = (src[:, 3] - src[:, 0]).norm(dim=-1)
    assert torch.allclose(chord, torch.full_like(chord, 12.0))
    with pytest.raises(ValueError, match="kind"):
        cross_frame_init(frames, 4, kind="blobs")


def test_reanchor_moves_useless_strokes_onto_uncovered_contours():
    frames, masks = _square_scene(t=3)
    contours = contour_map(frames, masks)
    dist = distance_to_region(contours > 0.5)
    still = lambda s, d_, xy: xy.clone()  # noqa: E731
    motion = motion_from_callable(still, 3, 48, 48, dtype=torch.float64)
    good = tangent_strokes(torch.tensor([[24.0, 12.0]], dtype=torch.float64),
                           torch.tensor([[1.0, 0.0]], dtype=torch.float64), 10.0)  # on the top side
    lost = tangent_strokes(torch.tensor([[24.0, 24.0]], dtype=torch.float64),
                           torch.tensor([[1.0, 0.0]], dtype=torch.float64), 10.0)  # in the middle
    pts = torch.cat([good, lost])[None].expand(3, -1, -1, -1).clone()
    ink = torch.zeros(3, 1, 48, 48, dtype=torch.float64)
    ink[:, :, 12, 19:30] = 1.0  # the good stroke's ink
    assert uncovered_contours(contours, ink)[0, 0, 12, 24].item() is False
    g = torch.Generator().manual_seed(1)
    res = reanchor_strokes(pts, contours=contours, distance=dist, ink=ink, motion=motion,
                           length=10.0, max_fraction=0.5, generator=g)  # fmt: skip
    assert res.replaced.tolist() == [1]
    assert torch.equal(res.points[:, 0], pts[:, 0])  # the useful stroke is untouched
    moved = res.points[:, 1:2]
    assert float(stroke_usefulness(moved, dist)) < 1.5  # now on a contour
    assert torch.equal(moved[0], moved[2])  # tracked (here: standing still) to every frame
    # nothing to do: all strokes useful
    again = reanchor_strokes(res.points, contours=contours, distance=dist, ink=ink, motion=motion,
                             length=10.0, generator=g)  # fmt: skip
    assert again.replaced.numel() == 0
    with pytest.raises(ValueError, match="max_fraction"):
        reanchor_strokes(pts, contours=contours, distance=dist, ink=ink, motion=motion,
                         length=10.0, max_fraction=2.0)  # fmt: skip


def test_visibility_fades_strokes_that_leave_the_contours():
    t = 9
    frames, masks = _square_scene(t=t)
    dist = distance_to_region(contour_map(frames, masks) > 0.5)
    on = tangent_strokes(torch.tensor([[24.0, 12.5]], dtype=torch.float64),
                         torch.tensor([[1.0, 0.0]], dtype=torch.float64), 10.0)
    pts = on[None].expand(t, 1, 4, 2).clone()
    pts[5:, 0, :, 1] += 12.0  # from frame 5 on it lies in the middle of the square
    d = contour_distance(pts, dist)
    assert float(d[0, 0]) < 0.5 and float(d[8, 0]) > 6
    raw = stroke_visibility(pts, dist, sigma=0)
    assert raw[:5, 0].tolist() == [1.0] * 5 and raw[5:, 0].tolist() == [0.0] * 4
    smooth = stroke_visibility(pts, dist, sigma=1.5)
    assert torch.all(smooth[1:, 0] <= smooth[:-1, 0] + 1e-12)  # a monotone fade, no blink
    assert 0.05 < float(smooth[4, 0]) < 0.95 and float(smooth[0, 0]) > 0.99
    with pytest.raises(ValueError, match="softness"):
        stroke_visibility(pts, dist, softness=0)


@pytest.fixture(scope="module")
def clip():
    return synthetic_clip(frames=6, size=48, seed=1)


def test_resume_through_reanchoring_is_exact(clip, tmp_path):
    cfg = SketchConfig(num_strokes=8, steps=9, warmup_steps=0, frames_per_step=3, progress=False,
                       reanchor_every=3, reanchor_until=1.0, reanchor_fraction=0.5,
                       checkpoint_every=2)  # fmt: skip
    whole = VideoSketcher(cfg).fit(clip, atlas=AffineAtlas(clip))
    assert whole.meta["reanchored"], "re-anchoring never ran"

    def stop_after(step):
        def cb(info):
            if info.step == step:
                raise KeyboardInterrupt

        return cb

    with pytest.raises(KeyboardInterrupt):  # interrupted right after a re-anchoring step
        VideoSketcher(cfg).fit(clip, atlas=AffineAtlas(clip), checkpoint_dir=tmp_path,
                               callback=stop_after(3))  # fmt: skip
    resumed = VideoSketcher(cfg).fit(clip, atlas=AffineAtlas(clip), checkpoint_dir=tmp_path,
                                     resume=True)  # fmt: skip
    torch.testing.assert_close(resumed.points, whole.points, atol=0, rtol=0)
    torch.testing.assert_close(resumed.widths, whole.widths, atol=0, rtol=0)
    assert math.isfinite(float(whole.widths.sum())) and float(whole.widths.max()) <= cfg.width

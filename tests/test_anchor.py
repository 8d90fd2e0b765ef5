"""StrokeAnchor / AnchorLoss: a chunk of a long clip starts from, and stays at, the strokes the
previous chunk ended with."""

from __future__ import annotations

import pytest
import torch

from affine_atlas import AffineAtlas
from vecsketch import SketchConfig, StrokeAnchor, VideoSketcher
from vecsketch.data import synthetic_clip
from vecsketch.losses import AnchorLoss

pytestmark = pytest.mark.filterwarnings("ignore:no CLIP weights")


def test_anchor_loss_value_and_gradient():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(2, 3, 4, 2, generator=g, dtype=torch.float64) * 10
    loss = AnchorLoss(torch.tensor([0, 2]), a, epsilon=0.0)
    pts = torch.zeros(4, 3, 4, 2, dtype=torch.float64)
    pts[0], pts[2] = a[0], a[1]
    assert float(loss(pts)) == 0.0
    pts[2] += 1.0
    assert float(loss(points=pts)) == pytest.approx(3 * 4 * 2 * 1.0)
    smooth = AnchorLoss(torch.tensor([0, 2]), a, epsilon=0.5)
    x = (pts + 0.1 * torch.rand(pts.shape, generator=g, dtype=torch.float64)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: smooth(points=p), (x,), eps=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="frames"):
        AnchorLoss(torch.tensor([0.5]), a[:1])
    with pytest.raises(ValueError, match="anchor"):
        AnchorLoss(torch.tensor([0, 1]), a[:1])
    with pytest.raises(ValueError, match="index"):
        loss(points=pts[:2])


@pytest.fixture(scope="module")
def clip():
    return synthetic_clip(frames=6, size=48, seed=2)


def test_anchored_frames_start_from_and_stay_at_the_anchor(clip):
    cfg = SketchConfig(num_strokes=5, steps=0, warmup_steps=0, progress=False, visibility=False)
    first = VideoSketcher(cfg.replace(steps=6)).fit(clip, atlas=AffineAtlas(clip))
    anchor = StrokeAnchor(torch.tensor([0, 1]), first.points[4:6], first.widths[4:6], weight=5.0)
    start = VideoSketcher(cfg).fit(clip, atlas=AffineAtlas(clip), anchor=anchor)
    assert torch.equal(start.points[:2], anchor.points)  # the init is the anchor itself
    assert torch.equal(start.widths[:2], anchor.widths)
    assert start.meta["losses"]["anchor"]["weight"] == 5.0
    held = VideoSketcher(cfg.replace(steps=8)).fit(clip, atlas=AffineAtlas(clip), anchor=anchor)
    drift = (held.points[:2] - anchor.points).norm(dim=-1)
    free = (held.points[2:] - start.points[2:]).norm(dim=-1)
    assert float(drift.max()) < 1.0 and float(free.max()) > float(drift.max())
    with pytest.raises(ValueError, match="anchor.points"):
        VideoSketcher(cfg).fit(clip, atlas=AffineAtlas(clip),
                               anchor=StrokeAnchor(torch.tensor([0]), first.points[:1, :3]))  # fmt: skip
    with pytest.raises(ValueError, match="anchor.frames"):
        VideoSketcher(cfg).fit(clip, atlas=AffineAtlas(clip),
                               anchor=StrokeAnchor(torch.tensor([9]), first.points[:1]))  # fmt: skip
    with pytest.raises(ValueError, match="frame_wise"):
        VideoSketcher(cfg.replace(frame_wise=True)).fit(clip, anchor=anchor)
    with pytest.raises(TypeError, match="StrokeAnchor"):
        VideoSketcher(cfg).fit(clip, atlas=AffineAtlas(clip), anchor=(0, first.points))
    # strokes the width rule cannot scale (every one a dot at one place): the error names the
    # anchor (it named only the width rule's points)
    dots = torch.full_like(first.points[:1], 20.0)
    with pytest.raises(ValueError, match=r"anchor.points give strokes the width rule"):
        VideoSketcher(cfg.replace(track_init=False)).fit(
            clip, atlas=AffineAtlas(clip), anchor=StrokeAnchor(torch.tensor([0]), dots))

"""On-object share and edge recall against hand-built scenes."""

from __future__ import annotations

import pytest
import torch

from vecsketch.data import synthetic_clip
from vecsketch.metrics import chamfer_fidelity, edge_recall_from_masks, evaluate, on_object


def _canvas(t=2, h=40, w=40):
    return torch.ones(t, 3, h, w, dtype=torch.float64)


def test_on_object_counts_ink_mass_inside_the_grown_mask():
    frames = _canvas()
    masks = torch.zeros(2, 1, 40, 40, dtype=torch.bool)
    masks[:, :, 10:20, 10:20] = True
    frames[:, :, 15, 12:18] = 0.0  # 6 black pixels on the object in both frames
    frames[1, :, 35, 0:2] = 0.0  # frame 1: 2 more, far away (left behind)
    frames[1, :, 23, 12:14] = 0.5  # and 2 half-ink pixels 3 px below: inside the 8 px growth
    res = on_object(frames, masks, dilate=8)
    assert float(res.per_frame[0]) == pytest.approx(1.0)
    assert float(res.per_frame[1]) == pytest.approx((6 + 1) / (6 + 2 + 1))
    assert res.worst_frame == 1 and res.worst == pytest.approx(7 / 9)
    assert res.mean == pytest.approx((1 + 7 / 9) / 2)
    # no growth: the half-ink pixels are off the object too
    assert float(on_object(frames, masks, dilate=0).per_frame[1]) == pytest.approx(6 / 9)
    # an empty sketch has nothing off the object
    assert on_object(_canvas(), masks).worst == 1.0
    with pytest.raises(ValueError, match="masks"):
        on_object(frames, masks[:1])
    with pytest.raises(ValueError, match="masks"):
        on_object(frames, masks.float())


def test_edge_recall_counts_edge_pixels_near_ink():
    sketch = torch.zeros(3, 1, 20, 20, dtype=torch.bool)
    edges = torch.zeros(3, 1, 20, 20, dtype=torch.bool)
    edges[:, 0, 5, 2:12] = True  # a 10-pixel edge
    sketch[0, 0, 8, 2:12] = True  # 3 px away: all recalled at radius 3
    sketch[1, 0, 9, 2:7] = True  # 4 px away, half its length: nothing at radius 3
    r = edge_recall_from_masks(sketch, edges, radius=3)
    assert r.tolist() == [1.0, 0.0, 0.0]
    assert edge_recall_from_masks(sketch, edges, radius=4)[1] == pytest.approx(0.5)
    assert edge_recall_from_masks(sketch, torch.zeros_like(edges))[2] == 1.0  # nothing to recall
    with pytest.raises(ValueError, match="radius"):
        edge_recall_from_masks(sketch, edges, radius=-1)


def test_evaluate_reports_recall_and_on_object():
    clip = synthetic_clip(frames=3, size=48, seed=0)
    # Canny's own edges as the sketch: full recall, all on the object
    from vecsketch.metrics import canny_sketch

    out = evaluate(canny_sketch(clip), clip, motion=clip)
    assert out["edge_recall"] == pytest.approx(1.0)
    assert out["on_object_worst"] == pytest.approx(1.0)
    blank = evaluate(torch.ones(3, 3, 48, 48), clip, motion=clip)
    assert blank["edge_recall"] == 0.0
    fd = chamfer_fidelity(canny_sketch(clip), clip)
    assert fd.edge_recall.shape == (3,)

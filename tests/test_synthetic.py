"""The synthetic clip: its masks and colours agree with its affine ground truth."""

from __future__ import annotations

import pytest
import torch

from vecsketch.data import synthetic_clip
from vecsketch.flow import sample_bilinear
from vecsketch.video import Clip


@pytest.fixture(scope="module")
def clip():
    return synthetic_clip(frames=8, size=64, seed=1, supersample=3)


def _a3(a: torch.Tensor) -> torch.Tensor:
    return torch.cat((a, torch.tensor([[0.0, 0.0, 1.0]], dtype=a.dtype)))


def _centres(h, w):
    ys, xs = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    return torch.stack((xs, ys), -1).double()


def test_shapes_and_types(clip):
    assert isinstance(clip, Clip)
    assert clip.frames.shape == (8, 3, 64, 64) and clip.frames.dtype == torch.float32
    assert clip.masks.shape == (8, 1, 64, 64) and clip.masks.dtype == torch.bool
    assert clip.foreground_affine.shape == (8, 2, 3) and clip.background_affine.shape == (8, 2, 3)
    assert 0 <= float(clip.frames.min()) and float(clip.frames.max()) <= 1
    assert 0.05 < clip.masks.float().mean() < 0.5


def test_deterministic_and_seeded():
    a = synthetic_clip(frames=3, size=32, seed=5, supersample=2)
    b = synthetic_clip(frames=3, size=32, seed=5, supersample=2)
    c = synthetic_clip(frames=3, size=32, seed=6, supersample=2)
    assert torch.equal(a.frames, b.frames) and torch.equal(a.masks, b.masks)
    assert not torch.equal(a.frames, c.frames)


def test_masks_follow_the_affine_motion(clip):
    """Transport frame 0's mask to frame t with A_t A_0^-1 and compare with frame t's mask."""
    h, w = clip.height, clip.width
    xy = _centres(h, w).reshape(-1, 2)
    m0 = clip.masks[0, 0].reshape(-1)
    a0 = _a3(clip.foreground_affine[0])
    for t in range(1, len(clip)):
        # pixel y of frame t is foreground iff A_0 A_t^-1 y is inside frame 0's object
        back = _a3(clip.foreground_affine[t]) @ torch.linalg.inv(a0)
        src = (
            torch.cat((xy, torch.ones(len(xy), 1, dtype=xy.dtype)), 1) @ torch.linalg.inv(back).t()
        )
        warped = sample_bilinear(m0.view(1, 1, h, w).double(), src[None, :, :2])[0, :, 0] > 0.5
        mt = clip.masks[t, 0].reshape(-1)
        iou = (warped & mt).sum() / (warped | mt).sum()
        assert iou > 0.95, (t, float(iou))
        # the area scales with the determinant of the relative motion
        ratio = mt.sum() / m0.sum()
        assert ratio == pytest.approx(float(torch.linalg.det(back[:2, :2])), rel=0.06)


def test_colours_move_with_the_object(clip):
    """An interior point of frame 0 has the same colour at A_t A_0^-1 x in frame t."""
    h, w = clip.height, clip.width
    interior = torch.nn.functional.max_pool2d((~clip.masks[0]).float(), 5, 1, 2)[0] == 0
    x = _centres(h, w)[interior]
    c0 = clip.frames[0].permute(1, 2, 0)[interior].double()
    t = len(clip) - 1
    m = _a3(clip.foreground_affine[t]) @ torch.linalg.inv(_a3(clip.foreground_affine[0]))
    y = torch.cat((x, torch.ones(len(x), 1, dtype=x.dtype)), 1) @ m.t()
    ct = sample_bilinear(clip.frames[t][None].double(), y[None, :, :2])[0]
    err = (ct - c0).abs().max(dim=1).values
    # identical up to bilinear resampling of a texture with 1-2 px strokes
    assert err.median() < 0.05
    # while the colour at the same pixel did change (the object moved)
    still = clip.frames[t].permute(1, 2, 0)[interior].double()
    assert (still - c0).abs().max(dim=1).values.median() > 0.3


def test_static_background_without_camera(clip):
    # away from the object in both frames (anti-aliased edge pixels mix in its colour)
    both = (clip.masks[0] | clip.masks[-1]).float()
    bg = torch.nn.functional.max_pool2d(both, 3, 1, 1)[0] == 0
    assert torch.equal(clip.frames[0][:, bg], clip.frames[-1][:, bg])
    assert torch.equal(
        clip.background_affine[:, :, 2], torch.zeros(len(clip), 2, dtype=torch.float64)
    )


def test_camera_motion_moves_the_background():
    c = synthetic_clip(frames=4, size=48, seed=2, supersample=2, camera_motion=True)
    shift = c.background_affine[-1, :, 2] - c.background_affine[0, :, 2]
    assert float(shift.norm()) > 2.0
    # background pixels of frame 0 reappear shifted in frame 3 (world -> pixel translation)
    h, w = c.height, c.width
    bg = ~(torch.nn.functional.max_pool2d(c.masks[0].float() + c.masks[-1].float(), 5, 1, 2)[0] > 0)
    x = _centres(h, w)[bg]
    y = x + shift
    keep = (y[:, 0] > 1) & (y[:, 0] < w - 1) & (y[:, 1] > 1) & (y[:, 1] < h - 1)
    c0 = c.frames[0].permute(1, 2, 0)[bg][keep].double()
    c3 = sample_bilinear(c.frames[-1][None].double(), y[keep][None])[0]
    assert (c3 - c0).abs().max(dim=1).values.median() < 0.05


def test_rectangular_and_float64():
    c = synthetic_clip(frames=2, size=(40, 56), supersample=1, dtype=torch.float64)
    assert c.frames.shape == (2, 3, 40, 56) and c.frames.dtype == torch.float64


def test_bad_arguments():
    with pytest.raises(ValueError, match="frames"):
        synthetic_clip(frames=0)
    with pytest.raises(TypeError, match="size"):
        synthetic_clip(size="big")
    with pytest.raises(ValueError, match="object_size"):
        synthetic_clip(frames=2, size=32, object_size=0.9)
    with pytest.raises(TypeError, match="dtype"):
        synthetic_clip(frames=2, size=32, dtype=torch.int32)

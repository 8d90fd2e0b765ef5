"""The steadier target: contours taken once on a texture and carried into every frame through the
atlas move exactly with the object (the synthetic clip's known affine motion is the truth)."""

import numpy as np
import pytest
import torch

from affine_atlas import AffineAtlas
from vecsketch.contours import (
    contour_map,
    distance_to_region,
    silhouette,
    texture_contours_in_frames,
)
from vecsketch.data import synthetic_clip
from vecsketch.imaging import pixel_centres

pytestmark = pytest.mark.filterwarnings("ignore:no CLIP weights")


@pytest.fixture(scope="module")
def clip():
    return synthetic_clip(frames=6, size=64, seed=2)


def _inner(maps, masks):
    """Contour pixels strictly inside the object (the silhouette and its neighbours left out)."""
    core = torch.nn.functional.max_pool2d((~masks).float(), 5, 1, 2) == 0
    return (maps > 0.5) & core


def _mean_distance(a, b):
    """Mean distance (px) from the pixels of a to the nearest pixel of b, (H, W) bool each."""
    return float(distance_to_region(b[None, None])[0, 0][a].mean())


def _warped_by_affine(map0, A0, At):
    """Frame 0's map moved to frame t by the clip's known affines, with OpenCV (x' = At A0^-1 x
    in pixel-centre coordinates)."""
    import cv2

    full = lambda A: np.vstack([A.numpy(), [0.0, 0.0, 1.0]])  # noqa: E731
    M = full(At) @ np.linalg.inv(full(A0))
    # OpenCV's pixel (i, j) is at (j, i): shift the half pixel in and out
    S = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])
    M = np.linalg.inv(S) @ M @ S
    h, w = map0.shape
    out = cv2.warpAffine(map0.numpy().astype(np.float32), M[:2], (w, h), flags=cv2.INTER_LINEAR)
    return torch.from_numpy(out >= 0.5)


def test_mapped_contours_move_exactly_with_the_object(clip):
    T, _, H, W = clip.frames.shape
    atlas = AffineAtlas(clip)
    # the stand-in atlas's uv is frame 0's pixel grid, so frame 0's contours are the texture's
    inner0 = (contour_map(clip.frames[:1], clip.masks[:1]).bool() & ~silhouette(clip.masks[:1]))[0, 0]
    xy = pixel_centres(H, W, dtype=torch.float64)
    uv = torch.stack([atlas.map_foreground(xy, t) for t in range(T)])
    maps = texture_contours_in_frames(inner0.double(), uv, clip.masks)
    assert torch.equal(_inner(maps, clip.masks)[0, 0], _inner(inner0[None, None].double(), clip.masks[:1])[0, 0])
    A = clip.foreground_affine
    for t in range(1, T):
        mapped = _inner(maps, clip.masks)[t, 0]
        truth = _warped_by_affine(inner0.double(), A[0], A[t]) & _inner(torch.ones(1, 1, H, W), clip.masks[t : t + 1])[0, 0]
        assert mapped.sum() > 30
        # the same lines, to the pixel (a neighbour pixel is 0.5 px away): measured 0 in frames
        # 1-3 and at most 0.16 px where the object has shrunk and a line is read more widely
        assert _mean_distance(mapped, truth) < 0.3, t
        assert _mean_distance(truth, mapped) < 0.25, t
        # and they are where frame t's own contours are (the object moved them there)
        own = contour_map(clip.frames[t : t + 1], clip.masks[t : t + 1])[0, 0] > 0.5
        assert _mean_distance(mapped, own) < 0.75, t
    # the silhouette of every frame is there
    assert bool((maps.bool() | ~silhouette(clip.masks)).all())


def test_mapped_contours_are_steadier_than_each_frames_own(clip):
    """Along the known motion, the mapped contours of frame t + 1 brought back to frame t agree
    with frame t's better than each frame's own contour maps do."""
    T, _, H, W = clip.frames.shape
    atlas = AffineAtlas(clip)
    inner0 = (contour_map(clip.frames[:1], clip.masks[:1]).bool() & ~silhouette(clip.masks[:1]))[0, 0]
    xy = pixel_centres(H, W, dtype=torch.float64)
    uv = torch.stack([atlas.map_foreground(xy, t) for t in range(T)])
    mapped = _inner(texture_contours_in_frames(inner0.double(), uv, clip.masks), clip.masks)
    own = _inner(contour_map(clip.frames, clip.masks), clip.masks)
    A = clip.foreground_affine

    def disagreement(maps):
        d = []
        for t in range(T - 1):
            back = _warped_by_affine(maps[t + 1, 0].double(), A[t + 1], A[t])
            d.append(_mean_distance(maps[t, 0], back) + _mean_distance(back, maps[t, 0]))
        return sum(d) / len(d)

    assert disagreement(mapped) < disagreement(own)


class _TexturedAffineAtlas(AffineAtlas):
    """The stand-in atlas with a foreground texture (frame 0 read at uv) and alpha (the masks)."""

    def __init__(self, clip):
        super().__init__(clip)
        self.frame0 = clip.frames[:1].double()
        self.masks = clip.masks
        self.height, self.width, self.num_frames = clip.height, clip.width, len(clip)
        self.dummy = torch.nn.Parameter(torch.zeros(1, dtype=torch.float64), requires_grad=False)

    def atlas_color(self, uv, layer="foreground"):
        g = uv.reshape(1, 1, -1, 2).to(self.frame0.dtype)
        rgb = torch.nn.functional.grid_sample(self.frame0, g, align_corners=False, padding_mode="border")
        return rgb[0, :, 0].t().reshape(*uv.shape[:-1], 3).to(uv.dtype)

    def alpha(self, t):
        return self.masks[t].double()


def test_atlas_contour_maps_follow_the_object(clip):
    from vecsketch.atlas import atlas_contour_maps

    atlas = _TexturedAffineAtlas(clip)
    maps = atlas_contour_maps(atlas, clip.masks)
    assert maps.shape == (len(clip), 1, clip.height, clip.width)
    inner = _inner(maps, clip.masks)
    for t in range(len(clip)):
        own = contour_map(clip.frames[t : t + 1], clip.masks[t : t + 1])[0, 0] > 0.5
        assert inner[t, 0].sum() > 30
        assert _mean_distance(inner[t, 0], own) < 1.0, t
    with pytest.raises(ValueError, match="masks must have shape"):
        atlas_contour_maps(atlas, clip.masks[:2])


def test_texture_contours_in_frames_checks_its_input():
    with pytest.raises(ValueError, match="uv must have shape"):
        texture_contours_in_frames(torch.zeros(8, 8), torch.zeros(2, 8, 8))
    with pytest.raises(ValueError, match="max_spread"):
        texture_contours_in_frames(torch.zeros(8, 8), torch.zeros(2, 8, 8, 2), max_spread=-1)

"""HED as the contour target: ``SketchConfig(contour_target="hed")`` and
``EdgeStructureLoss(target="hed" | "hed_soft")``."""

from __future__ import annotations

import math

import pytest
import torch

import vecsketch.edges as edges
import vecsketch.sketcher as sketcher_module
from affine_atlas import AffineAtlas
from vecsketch import SketchConfig, VideoSketcher
from vecsketch.contours import hed_maps, silhouette
from vecsketch.data import synthetic_clip
from vecsketch.init import Contours
from vecsketch.init.initial import initial_strokes
from vecsketch.losses import EdgeStructureLoss

LINE = 10  # the stub HED's one edge: pixel column 10 (x in [10, 11))


def _stub_hed(calls: list):
    """A stand-in for vecsketch.edges.hed_edges: a soft ridge along column LINE, whatever the
    image (so that its contours differ from Canny's everywhere but there)."""

    def hed_edges(frames, *, model=None, path=None, batch=4):
        calls.append(frames.shape[0])
        t, _, h, w = frames.shape
        x = torch.arange(w, dtype=frames.dtype) + 0.5
        ridge = torch.exp(-0.5 * ((x - (LINE + 0.5)) / 1.2) ** 2) * 0.9
        return ridge.expand(t, 1, h, w).clone().to(frames.device)

    return hed_edges


@pytest.fixture
def stub(monkeypatch):
    calls: list = []
    monkeypatch.setattr(edges, "hed_edges", _stub_hed(calls))
    return calls


@pytest.fixture(scope="module")
def clip():
    return synthetic_clip(frames=5, size=48, seed=3)


def test_hed_maps_are_the_ridges_plus_the_silhouette_on_the_object(stub):
    frames = torch.rand(2, 3, 24, 32)
    ridges, soft = hed_maps(frames)
    assert ridges.shape == (2, 1, 24, 32) and ridges.dtype == frames.dtype
    cols = ridges[0, 0].nonzero()[:, 1].unique().tolist()
    assert cols == [LINE]  # non-maximum suppression leaves the crest, 1 px wide
    assert float(soft.max()) == pytest.approx(0.9, abs=1e-6)
    masks = torch.zeros(2, 1, 24, 32, dtype=torch.bool)
    masks[:, :, 4:20, 14:28] = True  # the object lies right of the ridge, 3 px past it
    ridges, soft = hed_maps(frames, masks)
    # the ridge is 4 px from the object: off it; the silhouette is added
    assert torch.equal(ridges.bool(), silhouette(masks))
    assert float(soft[..., :, : LINE + 1].max()) == 0.0  # zeroed off the grown object
    masks[:, :, 4:20, 11:28] = True  # now the ridge is within 2 px of it
    ridges, _ = hed_maps(frames, masks)
    assert bool(ridges[0, 0, 4:20, LINE].all())


def test_contour_target_hed_routes_one_hed_map_to_every_consumer(stub, clip, monkeypatch):
    seen: dict = {}
    real_init, real_vis, real_terms = initial_strokes, sketcher_module.stroke_visibility, VideoSketcher.loss_terms

    def init_spy(*args, **kw):
        seen["init"] = kw.get("contours")
        return real_init(*args, **kw)

    def vis_spy(points, distance, **kw):
        seen["visibility"] = distance
        return real_vis(points, distance, **kw)

    def terms_spy(self, *args, **kw):
        terms = real_terms(self, *args, **kw)
        seen["semantic"] = terms["semantic"][0]
        return terms

    class PolicySpy(sketcher_module.ReanchorPolicy):
        def __init__(self, config, contours, *args, **kw):
            seen["reanchor"] = contours
            super().__init__(config, contours, *args, **kw)

    monkeypatch.setattr(sketcher_module, "initial_strokes", init_spy)
    monkeypatch.setattr(sketcher_module, "stroke_visibility", vis_spy)
    monkeypatch.setattr(sketcher_module, "ReanchorPolicy", PolicySpy)
    monkeypatch.setattr(VideoSketcher, "loss_terms", terms_spy)
    cfg = SketchConfig(num_strokes=6, steps=4, frames_per_step=2, progress=False,
                       reanchor_every=2, contour_target="hed")  # fmt: skip
    VideoSketcher(cfg).fit(clip, atlas=AffineAtlas(clip))
    assert stub == [len(clip)], "HED must run once per fit, over the clip's frames"
    m = clip.masks.to(clip.frames.dtype)
    targets = clip.frames * m + (1 - m)  # what the sketcher compares with (mask_targets)
    want = Contours.of(targets, clip.masks, target="hed")
    torch.testing.assert_close(seen["init"], want.maps)
    torch.testing.assert_close(seen["reanchor"].maps, want.maps)
    torch.testing.assert_close(seen["visibility"], want.distance)
    loss = seen["semantic"]
    assert isinstance(loss, EdgeStructureLoss) and loss.target == "hed"
    torch.testing.assert_close(loss.target_maps, want.maps)
    # and the maps are HED's, not Canny's: they differ from the default run's
    canny = Contours.of(targets, clip.masks)
    assert not torch.equal(canny.maps, want.maps)


def test_hed_soft_gives_the_loss_the_soft_map(stub, clip):
    cfg = SketchConfig(num_strokes=4, contour_target="hed_soft", progress=False)
    contours = Contours.of(clip.frames, clip.masks, target="hed_soft")
    terms = VideoSketcher(cfg).loss_terms(clip, AffineAtlas(clip), None, None, contours)
    torch.testing.assert_close(terms["semantic"][0].target_maps, contours.soft)
    assert contours.soft is not None and not torch.equal(contours.soft, contours.maps)


def test_init_places_strokes_on_the_given_contours(stub, clip):
    maps, _ = hed_maps(clip.frames)
    cfg = SketchConfig(num_strokes=12, frame_wise=True)
    s = initial_strokes(cfg, clip.frames, contours=maps, generator=torch.Generator().manual_seed(0))
    centres = s.points[:, :, 1:3].mean(2)  # a straight stroke is centred on its start pixel
    assert bool(((centres[..., 0] >= LINE) & (centres[..., 0] <= LINE + 1)).all())
    # the strokes run along the contour: vertical
    d = s.points[:, :, 3] - s.points[:, :, 0]
    assert bool((d[..., 0].abs() < 0.2 * d[..., 1].abs()).all())


def test_stored_maps_equal_the_maps_computed_per_call(stub):
    targets = torch.rand(4, 3, 32, 32)
    rendered = torch.rand(4, 3, 32, 32)
    live = EdgeStructureLoss(target="hed")
    live._hed[(targets.dtype, targets.device)] = object()  # the stub never reads the model
    maps = live.target_map(targets)
    stored = live.with_target_maps(maps)
    assert live.target_maps is None  # a copy: the loss itself is unchanged
    frames = torch.tensor([2, 0])
    a = stored(rendered=rendered[frames], targets=targets[frames], frames=frames)
    b = live(rendered=rendered[frames], targets=targets[frames])
    torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match="index past"):
        stored(rendered=rendered[:1], targets=targets[:1], frames=torch.tensor([7]))
    with pytest.raises(ValueError, match="target"):
        EdgeStructureLoss(target="sobel")
    with pytest.raises(ValueError, match="contour_target"):
        SketchConfig(contour_target="canny")


def test_missing_weights_are_one_line_naming_the_install_command(monkeypatch, clip):
    monkeypatch.delenv(edges.WEIGHTS_ENV_VAR, raising=False)
    monkeypatch.setattr(edges, "_package_weights", lambda: None)
    with pytest.raises(FileNotFoundError) as exc:
        VideoSketcher(SketchConfig(num_strokes=4, steps=1, contour_target="hed", progress=False)
                      ).fit(clip, atlas=AffineAtlas(clip))  # fmt: skip
    assert edges.INSTALL_COMMAND in str(exc.value) and "\n" not in str(exc.value)


# ------------------------------------------------------------------------ with the real weights


def _real_hed():
    try:
        return edges.load_hed()
    except (FileNotFoundError, ImportError) as exc:
        pytest.skip(f"no HED weights here: {exc}")


def _disc(size=64, radius=16.0, centre=(31.0, 33.0)):
    """A dark disc on white, anti-aliased: its boundary is the one edge of the scene."""
    ys, xs = torch.meshgrid(torch.arange(size) + 0.5, torch.arange(size) + 0.5, indexing="ij")
    r = torch.hypot(xs - centre[0], ys - centre[1])
    dark = (radius + 0.5 - r).clamp(0, 1)
    img = (1.0 - 0.8 * dark).expand(1, 3, size, size).clone()
    return img, r, radius


def test_real_hed_target_ink_lands_on_the_known_edge():
    net = _real_hed()
    img, r, radius = _disc()
    ridges, soft = hed_maps(img, model=net)
    on = ridges[0, 0] > 0.5
    dist = (r - radius).abs()  # pixels from the true circle
    assert int(on.sum()) > 0.8 * 2 * math.pi * radius
    assert float((dist[on] <= 2.0).float().mean()) >= 0.95  # the ink lies on the edge
    ring = dist <= 0.5
    near = torch.nn.functional.max_pool2d(on[None, None].float(), 5, 1, 2)[0, 0] > 0
    assert float(near[ring].float().mean()) >= 0.95  # and covers all of it
    # the loss prefers a sketch on the edge to the same sketch 5 px inside
    loss = EdgeStructureLoss(target="hed")
    loss._hed[(img.dtype, img.device)] = net

    def circle(rad):
        return (1.0 - 0.9 * ((r - rad).abs() < 0.75).float()).expand(1, 3, *r.shape)

    assert float(loss(rendered=circle(radius), targets=img)) < 0.7 * float(
        loss(rendered=circle(radius - 5), targets=img)
    )

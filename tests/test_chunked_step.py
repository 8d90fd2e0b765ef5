"""A step evaluated in chunks of frames equals the whole step: values and gradients (float64),
with the same random views per frame, through backward_step and through VideoSketcher."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from affine_atlas import AffineAtlas
from vecsketch import SketchConfig, VideoSketcher
from vecsketch.data import synthetic_clip
from vecsketch.losses import (
    CombinedLoss,
    EdgeStructureLoss,
    LossContext,
    SemanticLoss,
    StrokeShapeLoss,
    backward_step,
    frame_chunks,
)
from vecsketch.raster import render_strokes

pytestmark = pytest.mark.filterwarnings("ignore:no CLIP weights")


class TinyTower(nn.Module):
    """The interface of a vecsketch.clip tower (forward_features, layer_names), tiny, float64."""

    layer_names = ("layer2", "layer3", "embedding")
    input_resolution = 24

    def __init__(self) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(2)
        self.c1 = nn.Conv2d(3, 4, 3, stride=2, padding=1).double()
        self.c2 = nn.Conv2d(4, 6, 3, stride=2, padding=1).double()
        self.fc = nn.Linear(6, 5).double()
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(torch.randn(p.shape, generator=g, dtype=torch.float64) * 0.4)

    def forward_features(self, x, layers):
        out = {}
        a = torch.tanh(self.c1(x))
        out["layer2"] = a
        b = torch.tanh(self.c2(a))
        out["layer3"] = b
        out["embedding"] = self.fc(b.mean((-1, -2)))
        return {k: v for k, v in out.items() if k in layers}


@pytest.fixture(scope="module")
def clip():
    return synthetic_clip(frames=6, size=32, seed=2, dtype=torch.float64)


def _semantic():
    # fresh random views every call (the reference's): only per-frame seeds make chunks agree
    return SemanticLoss(TinyTower(), num_augs=2, frames_per_step=None, augment_pool=None)


def test_frame_chunks():
    assert frame_chunks(5, None) == [slice(0, 5)]
    assert frame_chunks(5, 2) == [slice(0, 2), slice(2, 4), slice(4, 5)]
    with pytest.raises(ValueError, match="frames_per_chunk"):
        frame_chunks(5, 0)


@pytest.mark.parametrize("chunk", [1, 2, 4])
def test_chunked_step_gradients_equal_the_whole_step(clip, chunk):
    g = torch.Generator().manual_seed(0)
    points0 = 4 + 24 * torch.rand(6, 5, 4, 2, generator=g, dtype=torch.float64)
    widths = torch.full((6, 5), 1.5, dtype=torch.float64)
    frames = torch.tensor([0, 2, 3, 5])
    seeds = torch.tensor([11, 22, 33, 44])
    frame_loss = CombinedLoss({"semantic": _semantic(), "edges": EdgeStructureLoss()},
                              {"semantic": 2.0, "edges": 0.5})  # fmt: skip
    point_loss = CombinedLoss({"shape": StrokeShapeLoss()}, {"shape": 0.1})
    results = {}
    for size in (None, chunk):
        p = points0.clone().requires_grad_(True)
        res = backward_step(
            LossContext(points=p, widths=widths),
            frame_loss=frame_loss,
            point_loss=point_loss,
            render=lambda idx, p=p: render_strokes(p[idx], widths[idx], height=32, width=32),
            targets=clip.frames,
            frames=frames,
            seeds=seeds,
            frames_per_chunk=size,
        )
        results[size] = (res, p.grad.clone())
    (whole, g_whole), (parts, g_parts) = results[None], results[chunk]
    assert parts.total == pytest.approx(whole.total, rel=1e-12)
    assert parts.terms == pytest.approx(whole.terms, rel=1e-12)
    assert torch.allclose(g_parts, g_whole, rtol=1e-10, atol=1e-13)
    assert float(g_whole.abs().sum()) > 0
    # and a direct computation: the mean over frames of each term, plus the point term
    p = points0.clone().requires_grad_(True)
    imgs = render_strokes(p[frames], widths[frames], height=32, width=32)
    direct = frame_loss(LossContext(points=p, rendered=imgs, targets=clip.frames[frames],
                                    frames=frames, seeds=seeds))  # fmt: skip
    direct = direct + point_loss(points=p)
    direct.backward()
    assert float(direct.detach()) == pytest.approx(whole.total, rel=1e-12)
    assert torch.allclose(p.grad, g_whole, rtol=1e-10, atol=1e-13)


def test_per_frame_seeds_fix_each_frames_views(clip):
    loss = _semantic()
    imgs = clip.frames[:3]
    sk = torch.ones_like(imgs) * 0.9
    a = loss(rendered=sk, targets=imgs, frames=torch.tensor([0, 1, 2]), seeds=torch.tensor([5, 6, 7]))
    b = loss(rendered=sk, targets=imgs, frames=torch.tensor([0, 1, 2]), seeds=torch.tensor([5, 6, 7]))
    c = loss(rendered=sk, targets=imgs, frames=torch.tensor([0, 1, 2]), seeds=torch.tensor([5, 6, 8]))
    assert float(a) == float(b) and float(a) != float(c)
    # frame 1 alone with its seed scores what it contributes inside the batch of three
    parts = [loss(rendered=sk[i : i + 1], targets=imgs[i : i + 1], frames=torch.tensor([i]),
                  seeds=torch.tensor([5 + i])) for i in range(3)]  # fmt: skip
    assert float(sum(parts) / 3) == pytest.approx(float(a), rel=1e-12)
    with pytest.raises(ValueError, match="seeds"):
        loss(rendered=sk, targets=imgs, seeds=torch.tensor([1.0, 2.0, 3.0]))


def test_sketcher_chunked_equals_unchunked(clip):
    base = dict(num_strokes=5, steps=4, warmup_steps=0, frames_per_step=4, progress=False,
                dtype="float64", track_init=False, w_motion=0.0)  # fmt: skip
    runs = []
    for chunk in (None, 3):
        cfg = SketchConfig(**base, frames_per_chunk=chunk)
        video = VideoSketcher(cfg, semantic=_semantic()).fit(clip, atlas=AffineAtlas(clip))
        runs.append(video)
    assert torch.allclose(runs[0].points, runs[1].points, rtol=0, atol=1e-9)
    h0 = [r["total"] for r in runs[0].meta["history"]]
    h1 = [r["total"] for r in runs[1].meta["history"]]
    assert h0 == pytest.approx(h1, rel=1e-10)


def test_resume_with_a_loss_that_draws_random_views_is_exact(clip, tmp_path):
    """The sketcher owns the one generator every draw comes from and checkpoints it."""
    cfg = SketchConfig(num_strokes=4, steps=6, warmup_steps=0, frames_per_step=3, progress=False,
                       dtype="float64", track_init=False, w_motion=0.0, checkpoint_every=2,
                       reanchor_every=0)  # fmt: skip
    whole = VideoSketcher(cfg, semantic=_semantic()).fit(clip, atlas=AffineAtlas(clip))

    def stop(info):
        if info.step == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        VideoSketcher(cfg, semantic=_semantic()).fit(clip, atlas=AffineAtlas(clip),
                                                     checkpoint_dir=tmp_path, callback=stop)  # fmt: skip
    resumed = VideoSketcher(cfg, semantic=_semantic()).fit(
        clip, atlas=AffineAtlas(clip), checkpoint_dir=tmp_path, resume=True
    )
    torch.testing.assert_close(resumed.points, whole.points, rtol=0, atol=0)
    # the checkpoint records which terms ran, with their weights
    assert set(resumed.meta["losses"]) >= {"semantic", "consistency", "region", "shape"}
    assert resumed.meta["losses"]["semantic"]["loss"] == "SemanticLoss"


def test_one_knob_for_frames_per_step_and_the_atlas_follows_the_dtype(clip):
    import warnings

    cfg = SketchConfig(num_strokes=3, steps=1, warmup_steps=0, frames_per_step=5, progress=False,
                       dtype="float64", atlas_steps=3, reanchor_every=0)  # fmt: skip
    sk = VideoSketcher(cfg)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        video = sk.fit(clip)
    assert next(video.atlas.parameters()).dtype == torch.float64  # trained in the config's dtype
    with pytest.warns(UserWarning, match="clip_weights.*ignored"):
        VideoSketcher(cfg.replace(clip_weights="RN101.pt"), semantic=_semantic())

def test_the_sketcher_alone_picks_the_frames_of_a_step(clip, monkeypatch):
    """A semantic loss the sketcher builds gets frames_per_step=None: it scores exactly the
    frames the sketcher rendered (SketchConfig.frames_per_step is the one knob)."""
    import vecsketch.losses as losses

    seen = {}

    def fake(weights, **kw):
        seen.update(kw["semantic_options"])
        return _semantic()

    monkeypatch.setattr(losses, "semantic_loss", fake)
    cfg = SketchConfig(num_strokes=3, steps=1, frames_per_step=5, progress=False,
                       semantic_options={"num_augs": 2})  # fmt: skip
    VideoSketcher(cfg).semantic_loss()
    assert seen == {"num_augs": 2, "frames_per_step": None}
    # the user's own choice is kept
    seen.clear()
    VideoSketcher(cfg.replace(semantic_options={"frames_per_step": 2})).semantic_loss()
    assert seen == {"frames_per_step": 2}

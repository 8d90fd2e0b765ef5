"""VideoSketcher: composition, determinism, checkpoint/resume, custom losses, the baseline."""

import pytest
import torch

from affine_atlas import AffineAtlas
from vecsketch import SketchConfig, SketchVideo, VideoSketcher
from vecsketch.data import synthetic_clip
from vecsketch.losses import SketchLoss

pytestmark = pytest.mark.filterwarnings("ignore:no CLIP weights")


@pytest.fixture(scope="module")
def clip():
    return synthetic_clip(frames=6, size=48, seed=1)


def small(**kw):
    base = dict(
        num_strokes=6,
        steps=8,
        warmup_steps=10,
        frames_per_step=3,
        progress=False,
        checkpoint_every=3,
    )
    base.update(kw)
    return SketchConfig(**base)


def test_fit_returns_a_sketch_video(clip):
    video = VideoSketcher(small()).fit(clip, atlas=AffineAtlas(clip))
    assert isinstance(video, SketchVideo)
    assert video.points.shape == (6, 6, 4, 2) and video.widths.shape == (6, 6)
    assert (video.height, video.width) == (48, 48) and torch.isfinite(video.points).all()
    assert video.meta["config"]["num_strokes"] == 6 and len(video.meta["history"]) == 8
    assert video.render().shape == (6, 3, 48, 48)


def test_deterministic_from_seed(clip):
    a = VideoSketcher(small(seed=3)).fit(clip, atlas=AffineAtlas(clip))
    b = VideoSketcher(small(seed=3)).fit(clip, atlas=AffineAtlas(clip))
    c = VideoSketcher(small(seed=4)).fit(clip, atlas=AffineAtlas(clip))
    assert torch.equal(a.points, b.points) and torch.equal(a.widths, b.widths)
    assert not torch.equal(a.points, c.points)


def test_resume_after_interruption_loses_nothing(clip, tmp_path):
    cfg = small(steps=9, refine_steps=4)
    whole = VideoSketcher(cfg).fit(clip, atlas=AffineAtlas(clip))

    def interrupt(info):
        if info.phase == "main" and info.step == 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        VideoSketcher(cfg).fit(
            clip, atlas=AffineAtlas(clip), checkpoint_dir=tmp_path, callback=interrupt
        )
    assert (tmp_path / "sketch.pt").is_file()
    steps_seen = []
    resumed = VideoSketcher(cfg).fit(
        clip,
        atlas=AffineAtlas(clip),
        checkpoint_dir=tmp_path,
        resume=True,
        callback=lambda i: steps_seen.append((i.phase, i.step)),
    )
    # the interrupted step 4 had finished, so the resumed run starts at step 5
    assert steps_seen[0] == ("main", 5) and steps_seen[-1] == ("refine", 3)
    torch.testing.assert_close(resumed.points, whole.points, atol=0, rtol=0)
    # a finished run resumes to its result at once
    again = VideoSketcher(cfg).fit(
        clip,
        atlas=AffineAtlas(clip),
        checkpoint_dir=tmp_path,
        resume=True,
        callback=lambda i: pytest.fail("nothing left to do"),
    )
    torch.testing.assert_close(again.points, whole.points, atol=0, rtol=0)


def test_resume_refuses_changed_settings(clip, tmp_path):
    VideoSketcher(small()).fit(clip, atlas=AffineAtlas(clip), checkpoint_dir=tmp_path)
    with pytest.raises(ValueError, match="settings changed"):
        VideoSketcher(small(num_strokes=7)).fit(
            clip, atlas=AffineAtlas(clip), checkpoint_dir=tmp_path, resume=True
        )
    # the budget may change
    more = VideoSketcher(small(steps=10)).fit(
        clip, atlas=AffineAtlas(clip), checkpoint_dir=tmp_path, resume=True
    )
    assert len(more.meta["history"]) == 10


def test_resume_reads_a_setting_the_checkpoint_predates_as_its_default(clip, tmp_path):
    """A checkpoint written before a SketchConfig field existed ran as that field's default: it
    resumes while the field stays at its default, and is refused once it does not."""
    from vecsketch.checkpoint import load_checkpoint, save_checkpoint

    whole = VideoSketcher(small()).fit(clip, atlas=AffineAtlas(clip), checkpoint_dir=tmp_path)
    path = tmp_path / "sketch.pt"
    state = load_checkpoint(path)
    for newer in ("lifetimes", "lifetime_min_frames", "trajectory", "contour_target"):
        del state["config"][newer]  # as an older version wrote it
    save_checkpoint(path, state)
    again = VideoSketcher(small()).fit(
        clip, atlas=AffineAtlas(clip), checkpoint_dir=tmp_path, resume=True,
        callback=lambda i: pytest.fail("nothing left to do"),
    )  # fmt: skip
    torch.testing.assert_close(again.points, whole.points, atol=0, rtol=0)
    with pytest.raises(ValueError, match=r"settings changed \(\['lifetimes'\]\)"):
        VideoSketcher(small(lifetimes=True)).fit(
            clip, atlas=AffineAtlas(clip), checkpoint_dir=tmp_path, resume=True
        )


def test_coherent_strokes_follow_the_object(clip):
    """With the true correspondence, strokes move with the object; frame-wise ones do not."""
    from vecsketch.metrics import stroke_jitter

    cfg = small(steps=20, warmup_steps=100, num_strokes=8)
    ours = VideoSketcher(cfg).fit(clip, atlas=AffineAtlas(clip))
    base = VideoSketcher(cfg.replace(frame_wise=True)).fit(clip)
    j_ours = stroke_jitter(ours.points, motion=clip).mean
    j_base = stroke_jitter(base.points, motion=clip).mean
    # measured: 1.4 px against 14.5 px (tiny 48 px frames; 0.35 against 34 on the 128 px demo clip)
    assert j_ours < 2.5 and j_base > 5 * j_ours, (j_ours, j_base)


class CountingLoss(SketchLoss):
    requires = ("points",)

    def __init__(self):
        super().__init__()
        self.calls = 0

    def compute(self, ctx):
        self.calls += 1
        return ctx.points.square().mean() * 0


def test_custom_and_replaced_losses(clip):
    extra = CountingLoss()
    sem = CountingLoss()
    # a semantic loss without a tuned weight gets the CLIP one, and is told so
    with pytest.warns(UserWarning, match="CountingLoss has no default_weight"):
        sk = VideoSketcher(small(), semantic=sem, extra_losses={"mine": (extra, 1.0)})
        video = sk.fit(clip, atlas=AffineAtlas(clip))
    assert extra.calls == 8 and sem.calls == 8
    assert "mine" in video.meta["history"][0]


def test_frame_wise_needs_no_atlas_and_has_no_consistency(clip):
    video = VideoSketcher(small(frame_wise=True)).fit(clip)
    assert video.atlas is None and video.motion is None
    assert "consistency" not in video.meta["history"][-1]


def test_step_timings_are_reported(clip):
    video = VideoSketcher(small()).fit(clip, atlas=AffineAtlas(clip))
    timings = video.meta["timings"]
    for k in ("render", "frame_terms", "point_terms", "backward", "optimizer"):
        assert timings[f"step_{k}_seconds"] >= 0
    for k in ("atlas", "flow", "init", "total"):
        assert timings[f"{k}_seconds"] >= 0
    assert timings["total_seconds"] >= timings["flow_seconds"] + timings["init_seconds"]


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(num_strokes=0), "num_strokes must be >= 1"),
        (dict(steps=-1), "steps must be >= 0"),
        (dict(width=0.0), "width must be a positive number"),
        (dict(w_semantic=-1.0), "w_semantic must be a number >= 0"),
        (dict(frames_per_step=0), "frames_per_step must be >= 1"),
        (dict(dtype="float16"), "dtype must be"),
        (dict(width_method="x"), "width_method"),
        (dict(device="gpu9"), "device must be"),
    ],
)
def test_config_errors(kw, match):
    with pytest.raises((ValueError, TypeError), match=match):
        SketchConfig(**kw)


def test_fit_errors(clip):
    with pytest.raises(TypeError, match="clip must be a vecsketch.video.Clip"):
        VideoSketcher(small()).fit(clip.frames)
    with pytest.raises(ValueError, match="resume=True needs a checkpoint_dir"):
        VideoSketcher(small()).fit(clip, atlas=AffineAtlas(clip), resume=True)
    with pytest.raises(TypeError, match="config must be a SketchConfig"):
        VideoSketcher({"num_strokes": 3})


def test_config_roundtrip():
    cfg = small(semantic_options={"levels": 3})
    assert SketchConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown SketchConfig fields"):
        SketchConfig.from_dict({"strokes": 3})


@pytest.mark.slow
def test_fit_trains_its_own_atlas(clip, tmp_path):
    video = VideoSketcher(small(atlas_steps=60, atlas_seconds=None)).fit(
        clip, checkpoint_dir=tmp_path
    )
    assert (tmp_path / "atlas.pt").is_file() and video.points.shape == (6, 6, 4, 2)

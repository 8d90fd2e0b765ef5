"""The thin composer: fit is the recipe, the pieces are public, a loss declares what it needs,
a fit returns what it made, resume checks what it was made from, one loop runs every phase."""

from __future__ import annotations

import ast
import inspect
import textwrap
import warnings

import pytest
import torch

from affine_atlas import AffineAtlas
from vecsketch import SketchConfig, SketchVideo, VideoSketcher
from vecsketch.atlas import fit_atlas
from vecsketch.data import synthetic_clip
from vecsketch.losses import SketchLoss
from vecsketch.phases import PhaseRunner, cosine_lr
from vecsketch.video import Clip

pytestmark = pytest.mark.filterwarnings("ignore:no CLIP weights")


@pytest.fixture(scope="module")
def clip():
    return synthetic_clip(frames=5, size=40, seed=2)


def small(**kw) -> SketchConfig:
    base = dict(num_strokes=4, steps=4, frames_per_step=2, progress=False, checkpoint_every=2,
                atlas_steps=5)  # fmt: skip
    base.update(kw)
    return SketchConfig(**base)


# -- the recipe --------------------------------------------------------------------------------


def test_fit_reads_as_a_short_recipe():
    """fit stays a recipe: under 60 lines of code (docstring aside)."""
    src = textwrap.dedent(inspect.getsource(VideoSketcher.fit))
    fn = ast.parse(src).body[0]
    body = fn.body[1:] if isinstance(fn.body[0], ast.Expr) else fn.body
    lines = fn.end_lineno - body[0].lineno + 1
    assert lines < 60, f"VideoSketcher.fit has {lines} lines of code; compose pieces instead"


def test_a_fit_returns_what_it_made(clip):
    atlas = AffineAtlas(clip)
    video = VideoSketcher(small()).fit(clip, atlas=atlas)
    assert video.atlas is atlas and not atlas.training
    assert all(not p.requires_grad for p in atlas.parameters())
    assert video.motion is not None and video.motion.forward.shape == (4, 2, 40, 40)
    assert video.base_widths.shape == (5, 4)
    # the shown widths are the base widths faded by the visibility: never wider
    assert bool((video.widths <= video.base_widths + 1e-6).all())


def test_the_per_fit_attributes_of_the_sketcher_are_deprecated(clip):
    sk = VideoSketcher(small())
    video = sk.fit(clip, atlas=AffineAtlas(clip))
    with pytest.warns(DeprecationWarning, match=r"video\.atlas"):
        assert sk.atlas is video.atlas
    with pytest.warns(DeprecationWarning, match=r"video\.base_widths"):
        assert torch.equal(sk.widths, video.base_widths)
    with pytest.warns(DeprecationWarning, match="timings"):
        assert sk.timings == video.meta["timings"]


def test_clip_to_changes_dtype_and_keeps_the_original(clip):
    c64 = clip.to(dtype=torch.float64)
    assert c64.frames.dtype == torch.float64 and clip.frames.dtype == torch.float32
    assert c64.masks.dtype == torch.bool and torch.equal(c64.masks, clip.masks)
    assert torch.equal(c64.frames.float(), clip.frames)
    assert clip.to("cpu", torch.float32) is clip
    with pytest.raises(TypeError, match="dtype must be"):
        clip.to(dtype=torch.float16)


# -- the loss contract -------------------------------------------------------------------------


class InsideAtlas(SketchLoss):
    """A user's loss that reads the atlas: control points whose atlas coordinates leave the
    square [-1, 1]^2 cost their distance to it."""

    requires = ("points", "atlas")

    def __init__(self):
        super().__init__()
        self.seen = []

    def compute(self, ctx):
        self.seen.append(ctx.atlas)
        T = ctx.points.shape[0]
        t = torch.arange(T).view(T, 1, 1).expand(ctx.points.shape[:-1])
        uv = ctx.atlas.map_foreground(ctx.points, t)
        return (uv.abs() - 1).clamp(min=0).sum()


class Silent(SketchLoss):  # declares nothing: must be refused, not guessed
    def compute(self, ctx):
        return ctx.points.sum() * 0


def test_a_loss_that_needs_the_atlas_gets_the_fits_atlas(clip):
    loss = InsideAtlas()
    atlas = AffineAtlas(clip)
    video = VideoSketcher(small(), extra_losses={"inside": (loss, 0.1)}).fit(clip, atlas=atlas)
    assert loss.seen and all(a is atlas for a in loss.seen)
    assert "inside" in video.meta["history"][0] and "inside" in video.meta["losses"]


def test_a_loss_that_declares_nothing_is_refused_by_name():
    with pytest.raises(ValueError, match=r"Silent \(term 'mine'\) declares no requires"):
        VideoSketcher(small(), extra_losses={"mine": (Silent(), 1.0)})


def test_a_need_that_does_not_exist_is_refused():
    class Typo(SketchLoss):
        requires = ("point",)

    with pytest.raises(ValueError, match=r"requires \['point'\], which the composer does not"):
        VideoSketcher(small(), extra_losses={"typo": (Typo(), 1.0)})


def test_a_need_the_run_cannot_supply_is_refused_before_any_step(clip):
    calls = []
    loss = InsideAtlas()
    sk = VideoSketcher(small(frame_wise=True), extra_losses={"inside": (loss, 1.0)})
    with pytest.raises(ValueError, match="requires atlas, but this run has no atlas"):
        sk.fit(clip, callback=calls.append)
    assert calls == [] and loss.seen == []

    class NeedsMasks(SketchLoss):
        requires = ("rendered", "masks")

    unmasked = Clip(clip.frames, fps=clip.fps)
    sk = VideoSketcher(small(), extra_losses={"m": (NeedsMasks(), 1.0)})
    with pytest.raises(ValueError, match="requires masks, but the clip has no masks"):
        sk.fit(unmasked, atlas=AffineAtlas(clip))


# -- resume checks what a run was made from ----------------------------------------------------


def _interrupt_after(n):
    def cb(info):
        if info.step == n - 1:
            raise KeyboardInterrupt

    return cb


def test_resume_with_another_clip_of_the_same_size_is_refused(clip, tmp_path):
    sk = VideoSketcher(small())
    with pytest.raises(KeyboardInterrupt):
        sk.fit(clip, atlas=AffineAtlas(clip), checkpoint_dir=tmp_path, callback=_interrupt_after(2))
    other = synthetic_clip(frames=5, size=40, seed=3)
    with pytest.raises(ValueError, match="made from other frames"):
        sk.fit(other, atlas=AffineAtlas(other), checkpoint_dir=tmp_path, resume=True)
    no_masks = Clip(clip.frames, fps=clip.fps, foreground_affine=clip.foreground_affine)
    with pytest.raises(ValueError, match="with masks, this run has none"):
        sk.fit(no_masks, atlas=AffineAtlas(clip), checkpoint_dir=tmp_path, resume=True)
    # the right clip continues, and ends where an uninterrupted run ends
    resumed = sk.fit(clip, atlas=AffineAtlas(clip), checkpoint_dir=tmp_path, resume=True)
    whole = VideoSketcher(small()).fit(clip, atlas=AffineAtlas(clip))
    assert torch.equal(resumed.points, whole.points)


def test_the_atlas_cache_is_used_only_for_its_own_clip(tmp_path):
    clip = synthetic_clip(frames=3, size=24, seed=0)
    steps = []
    a = fit_atlas(clip, steps=4, progress=False, cache=tmp_path / "atlas.pt")
    b = fit_atlas(clip, steps=4, progress=False, cache=tmp_path / "atlas.pt",
                  callback=lambda *args: steps.append(1))  # fmt: skip
    assert steps == []  # loaded, not trained
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb)
    other = synthetic_clip(frames=3, size=24, seed=5)
    with pytest.warns(UserWarning, match="another the clip"):
        fit_atlas(other, steps=4, progress=False, cache=tmp_path / "atlas.pt",
                  callback=lambda *args: steps.append(1))  # fmt: skip
    assert len(steps) == 4
    with pytest.warns(UserWarning, match=r"settings \['steps'\]"):
        fit_atlas(other, steps=5, progress=False, cache=tmp_path / "atlas.pt")


# -- the one loop ------------------------------------------------------------------------------


def test_the_phase_runner_resumes_checkpoints_and_saves_a_stop():
    saved, done = [], []

    def step(i):
        done.append(i)
        return {"loss": float(i)}

    r = PhaseRunner(7, first=3, progress=False, checkpoint_every=2, save=saved.append)
    assert r.run(step) == "steps" and done == [3, 4, 5, 6] and r.done == 7
    assert saved == ["checkpoint", "checkpoint"]  # after steps 4 and 6 were done (counts 4, 6)

    saved.clear()

    def stop_at_2(i, logs):
        if i == 2:
            raise KeyboardInterrupt

    r = PhaseRunner(10, progress=False, save=saved.append)
    with pytest.raises(KeyboardInterrupt):
        r.run(step, callback=stop_at_2)
    assert r.done == 3 and saved == ["interrupted"]


def test_the_phase_runner_stops_on_its_time_budget_and_not_before_a_step():
    r = PhaseRunner(100, progress=False, max_seconds=1e-9)
    assert r.run(lambda i: None) == "max_seconds" and r.done == 1
    r = PhaseRunner(3, progress=False, max_seconds=1e-9, elapsed=5.0)
    assert r.run(lambda i: None) == "max_seconds" and r.done == 0


def test_the_phase_runner_shows_a_bar_with_the_logs(capsys):
    r = PhaseRunner(3, desc="demo phase", progress=True)
    r.run(lambda i: {"loss": 0.5})
    err = capsys.readouterr().err
    assert "demo phase" in err and "loss=0.5" in err


def test_cosine_lr_goes_from_one_to_final():
    vals = [cosine_lr(s, 11, 0.1) for s in range(11)]
    assert vals[0] == 1.0 and abs(vals[-1] - 0.1) < 1e-12
    assert all(a >= b for a, b in zip(vals, vals[1:], strict=False))


def test_default_suite_has_no_stray_warnings(clip):
    """The composer's own code uses no deprecated name."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        video = VideoSketcher(small()).fit(clip, atlas=AffineAtlas(clip))
    assert isinstance(video, SketchVideo)


def test_the_user_loss_example_of_the_method_page_runs():
    """docs/method.md shows a user's own loss that needs the atlas, plugged in without editing
    the library: the example runs as written."""
    import re
    from pathlib import Path

    page = (Path(__file__).resolve().parents[1] / "docs" / "method.md").read_text()
    section = page.split("### A loss of your own", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        exec(compile(code, "docs/method.md", "exec"), {"__name__": "__main__"})


def test_a_long_clip_resumed_with_another_clip_is_refused(tmp_path):
    from vecsketch.long_clip import sketch_long_clip

    def run(clip, resume):
        return sketch_long_clip(clip, small(steps=2), chunk_frames=6, overlap=2,
                                checkpoint_dir=tmp_path, resume=resume, progress=False,
                                atlas=AffineAtlas)  # fmt: skip

    clip = synthetic_clip(frames=10, size=32, seed=1)
    first = run(clip, False)
    again = run(clip, True)  # every chunk finished: loaded, and of the same clip
    assert torch.equal(first.points, again.points)
    with pytest.raises(ValueError, match=r"result\.pt: it was made from other frames"):
        run(synthetic_clip(frames=10, size=32, seed=7), True)

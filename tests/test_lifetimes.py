"""Strokes with lifetimes: the temporal terms cut at a break, the visibility hiding both frames of
it, new lives on contours that appear mid-clip, and every export leaving a hidden stroke undrawn."""

import io
import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch
from torch import nn

from vecsketch import SketchConfig, SketchVideo, VideoSketcher
from vecsketch.contours import distance_to_region, silhouette
from vecsketch.init.reanchor import ReanchorPolicy, renew_strokes
from vecsketch.losses import ConsistencyLoss, MotionConsistencyLoss
from vecsketch.motion import Motion
from vecsketch.video import Clip
from vecsketch.visibility import life_breaks, stroke_visibility

pytestmark = pytest.mark.filterwarnings("ignore:no CLIP weights")


def _still(T, H, W, dtype=torch.float64):
    zero = torch.zeros(T - 1, 2, H, W, dtype=dtype)
    ok = torch.ones(T - 1, 1, H, W, dtype=torch.bool)
    return Motion(zero, ok, zero.clone(), ok.clone())


def _random_points(T=5, N=3, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(T, N, 4, 2, generator=g, dtype=dtype) * 20 + 4).requires_grad_(True)


# ------------------------------------------------------------------ the temporal terms


@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_consistency_leaves_out_exactly_the_pairs_across_a_break(reduction):
    p = _random_points()
    same = torch.ones(5, 3, dtype=torch.bool)
    same[2, 1] = same[4, 0] = False
    identity = lambda xy, t: xy  # noqa: E731
    got = ConsistencyLoss(identity, reduction=reduction, same_life=same)(p)
    # by hand: every (t, t + 1) pair of every stroke and control point, minus the two broken
    q = p.detach().numpy()
    kept = [
        np.abs(q[t + 1, n] - q[t, n]).sum()
        for t in range(4)
        for n in range(3)
        if same[t + 1, n]
    ]
    want = 2 * sum(kept) if reduction == "sum" else sum(kept) / (4 * len(kept))
    assert float(got.detach()) == pytest.approx(want, rel=1e-12)
    # the default is today's loss, and an all-True mask equals it
    ones = torch.ones(5, 3, dtype=torch.bool)
    plain = ConsistencyLoss(identity, reduction=reduction)(p)
    assert float(ConsistencyLoss(identity, reduction=reduction, same_life=ones)(p).detach()) == float(plain.detach())


def test_consistency_gives_no_gradient_across_the_break():
    p = _random_points(T=3, N=1)
    same = torch.ones(3, 1, dtype=torch.bool)
    same[1, 0] = False  # frame 0 is a life of its own
    ConsistencyLoss(lambda xy, t: xy, same_life=same)(p).backward()
    assert float(p.grad[0].abs().max()) == 0.0
    assert float(p.grad[1].abs().max()) > 0.0


@pytest.mark.parametrize("epsilon", [0.0, 0.5])
def test_flow_chain_leaves_out_exactly_the_pairs_across_a_break(epsilon):
    T, N = 5, 3
    p = _random_points(T, N)
    same = torch.ones(T, N, dtype=torch.bool)
    same[1, 2] = same[3, 0] = False
    motion = _still(T, 32, 32)
    got = MotionConsistencyLoss(motion, epsilon=epsilon, same_life=same)(p)
    q = p.detach().numpy()

    def rho(d):
        return np.abs(d).sum() if epsilon == 0 else (np.sqrt(d * d + epsilon**2) - epsilon).sum()

    # with no motion both directions pull a point onto its twin: twice rho of every kept pair
    want = sum(
        2 * rho(q[t + 1, n, k] - q[t, n, k])
        for t in range(T - 1)
        for n in range(N)
        for k in range(4)
        if same[t + 1, n]
    )
    assert float(got.detach()) == pytest.approx(want, rel=1e-10)
    plain = MotionConsistencyLoss(motion, epsilon=epsilon)(p)
    ones = torch.ones(T, N, dtype=torch.bool)
    assert float(MotionConsistencyLoss(motion, epsilon=epsilon, same_life=ones)(p).detach()) == float(plain.detach())


def test_same_life_is_checked():
    with pytest.raises(ValueError, match="same_life must be a .T, N. bool tensor"):
        ConsistencyLoss(lambda xy, t: xy, same_life=torch.ones(3, 2))
    with pytest.raises(ValueError, match="same_life must have shape"):
        ConsistencyLoss(lambda xy, t: xy, same_life=torch.ones(4, 2, dtype=torch.bool))(
            _random_points(T=3, N=2)
        )


# ------------------------------------------------------------------ the visibility


def _line_scene(T=12, H=32, W=32):
    contours = torch.zeros(T, 1, H, W)
    contours[:, 0, 16, 2:30] = 1
    points = torch.tensor([[4.0, 16.5], [10, 16.5], [16, 16.5], [22, 16.5]]).expand(T, 2, 4, 2)
    return points.clone(), distance_to_region(contours > 0.5)


def test_visibility_hides_both_frames_of_a_break_and_fades_towards_it():
    points, distance = _line_scene()
    same = torch.ones(12, 2, dtype=torch.bool)
    same[6, 0] = False
    v = stroke_visibility(points, distance, same_life=same)
    assert v[:, 1].tolist() == [1.0] * 12  # stroke 1 never breaks: drawn everywhere
    assert v[5, 0] == 0 and v[6, 0] == 0  # both frames of the break
    assert 0 < v[4, 0] < v[2, 0] <= 1 and 0 < v[7, 0] < v[9, 0] <= 1  # fading out, fading in
    assert v[0, 0] > 0.99 and v[11, 0] > 0.99  # far from the break: drawn
    # no mask (or no break) is today's visibility exactly
    plain = stroke_visibility(points, distance)
    assert torch.equal(stroke_visibility(points, distance, same_life=torch.ones_like(same)), plain)


def test_life_breaks_marks_the_last_frame_of_one_life_and_the_first_of_the_next():
    same = torch.ones(6, 2, dtype=torch.bool)
    same[0, 1] = False  # row 0 is never read
    same[3, 1] = False
    assert life_breaks(same).tolist() == [[False, False], [False, False], [False, True],
                                          [False, True], [False, False], [False, False]]  # fmt: skip


# ------------------------------------------------------------------ new lives


def _squares(T=12, H=40, W=40, switch=6):
    """Square A (frames before ``switch``) and square B (from it on), as masks and contours."""
    masks = torch.zeros(T, 1, H, W, dtype=torch.bool)
    a, b, c, d = (round(f * H) for f in (0.15, 0.45, 0.55, 0.85))  # 6, 18, 22, 34 at 40 px
    masks[:switch, :, a:b, a:b] = True
    masks[switch:, :, c:d, c:d] = True
    return masks, silhouette(masks).to(torch.float64)


def test_renew_strokes_puts_idle_frames_on_the_contour_that_appeared():
    T, switch = 12, 6
    masks, contours = _squares(T, switch=switch)
    distance = distance_to_region(contours > 0.5).double()
    # two strokes along A's top edge in every frame: idle once A has gone
    top = torch.tensor([[7.0, 6.5], [9, 6.5], [11, 6.5], [13, 6.5]], dtype=torch.float64)
    points = torch.stack([top, top + torch.tensor([3.0, 0])]).expand(T, 2, 4, 2).clone()
    res = renew_strokes(points, same_life=None, contours=contours, distance=distance,
                        ink=torch.zeros(T, 1, 40, 40), motion=_still(T, 40, 40), length=6.0,
                        max_fraction=1.0, generator=torch.Generator().manual_seed(0))  # fmt: skip
    assert sorted(res.lives[:, 0].tolist()) == [0, 1]
    assert res.lives[:, 1].tolist() == [switch, switch] and res.lives[:, 2].tolist() == [T - 1] * 2
    assert torch.equal(res.points[:switch], points[:switch])  # the old lives are untouched
    # the new lives draw B's outline in every frame of theirs (sampled along the curve)
    from vecsketch.visibility import contour_distance

    d = contour_distance(res.points, distance)
    assert float(d[switch:].max()) < 1.0, d
    assert res.same_life[switch].tolist() == [False, False]
    assert int((~res.same_life).sum()) == 2
    # the tracked new life is the same mark in each of its frames (nothing moves)
    assert float((res.points[switch:] - res.points[switch]).abs().max()) < 1e-9


def test_renew_strokes_leaves_short_gaps_and_drawn_strokes_alone():
    T = 12
    masks, contours = _squares(T, switch=9)  # A is gone for 3 frames only
    distance = distance_to_region(contours > 0.5).double()
    top = torch.tensor([[7.0, 6.5], [9, 6.5], [11, 6.5], [13, 6.5]], dtype=torch.float64)
    points = top.expand(T, 1, 4, 2).clone()
    res = renew_strokes(points, same_life=None, contours=contours, distance=distance,
                        ink=torch.zeros(T, 1, 40, 40), motion=_still(T, 40, 40), length=6.0,
                        min_frames=4, max_fraction=1.0)  # fmt: skip
    assert res.lives.shape == (0, 4) and bool(res.same_life.all())
    assert torch.equal(res.points, points)


def test_policy_with_lifetimes_updates_the_shared_mask_and_clears_the_moments():
    T = 12
    masks, contours = _squares(T)
    from vecsketch.init.reanchor import Contours

    cfg = SketchConfig(num_strokes=2, lifetimes=True, reanchor_every=1, reanchor_fraction=1.0,
                       progress=False)  # fmt: skip
    top = torch.tensor([[7.0, 6.5], [9, 6.5], [11, 6.5], [13, 6.5]])
    points = torch.stack([top, top + 3]).expand(T, 2, 4, 2).clone().requires_grad_(True)
    opt = torch.optim.Adam([points], lr=0.1)
    points.sum().backward()
    opt.step()
    same = torch.ones(T, 2, dtype=torch.bool)
    loss = ConsistencyLoss(lambda xy, t: xy, same_life=same)
    policy = ReanchorPolicy(cfg, Contours.from_maps(contours.float()), _still(T, 40, 40, torch.float32),
                            torch.ones(T, 2), torch.tensor([[0.0, 0, 0, 1]] * 2), same_life=same)  # fmt: skip
    moved = policy(points, opt, 1, 10, torch.Generator().manual_seed(0))
    assert moved == 2 and policy.log[0]["lives"]
    assert not bool(same[6].any())  # the mask the loss holds is the one updated
    assert loss.same_life is same
    assert float(opt.state[points]["exp_avg"][6:].abs().max()) == 0.0
    assert float(opt.state[points]["exp_avg"][:5].abs().min()) > 0.0
    with pytest.raises(ValueError, match="needs the run's same_life"):
        ReanchorPolicy(cfg, Contours.from_maps(contours.float()), None, None, None)


def test_config_fields_are_checked():
    assert SketchConfig().lifetimes is False and SketchConfig().contour_source == "frames"
    with pytest.raises(TypeError, match="lifetimes"):
        SketchConfig(lifetimes="yes")
    with pytest.raises(ValueError, match="lifetime_min_frames must be >= 2"):
        SketchConfig(lifetime_min_frames=1)
    with pytest.raises(ValueError, match="contour_source"):
        SketchConfig(contour_source="hed?")


# ------------------------------------------------------------------ end to end


class _StillAtlas(nn.Module):
    """Nothing moves: a pixel's atlas position is the pixel (scaled to [-1, 1])."""

    def map_foreground(self, xy, t):
        return xy / 32.0 - 1.0


def _square_clip(T=12, size=64, switch=6):
    masks, _ = _squares(T, size, size, switch)
    frames = torch.ones(T, 3, size, size)
    frames[masks.expand(-1, 3, -1, -1)] = 0.35
    return Clip(frames, masks, fps=10.0)


def _visible(video):
    """Strokes drawn per frame: width above 0.3x the frame's widest (the jitter metric's rule)."""
    w = video.widths
    return (w > 0.3 * w.max(1, keepdim=True).values.clamp(min=1e-9)).sum(1)


def _square_config(**kw):
    # 6 strokes of 6.4 px: together about what one square's outline needs
    return SketchConfig(num_strokes=6, steps=24, frames_per_step=4, reanchor_every=6,
                        reanchor_until=1.0, reanchor_fraction=1.0, lifetime_min_frames=4,
                        stroke_length=0.1, atlas_steps=10, progress=False, **kw)  # fmt: skip


@pytest.fixture(scope="module")
def square_runs():
    clip = _square_clip()
    on = VideoSketcher(_square_config(lifetimes=True)).fit(clip, atlas=_StillAtlas())
    off = VideoSketcher(_square_config()).fit(clip, atlas=_StillAtlas())
    return clip, on, off


def test_strokes_are_reborn_where_a_new_contour_appears(square_runs):
    clip, on, off = square_runs
    n = on.num_strokes
    seen_on, seen_off = _visible(on), _visible(off)
    near_break = {4, 5, 6, 7}  # the two frames of the breaks and the fade beside them
    far = [t for t in range(len(clip)) if t not in near_break]
    assert min(int(seen_on[t]) for t in far) >= 0.75 * n, seen_on
    # one life per stroke cannot draw both squares: some half of the clip goes (nearly) bare
    assert min(int(seen_off[:4].sum()), int(seen_off[8:].sum())) < 0.5 * 4 * n, seen_off
    # the breaks are recorded, and their frames are not drawn
    assert on.meta["breaks"] and "breaks" not in off.meta
    same = on.same_life
    assert (on.widths[life_breaks(same)] == 0).all()
    # every frame's ink is on the square that is there (B after the switch)
    ink = 1 - on.render().mean(1, keepdim=True)
    region = (torch.nn.functional.max_pool2d(clip.masks.float(), 7, 1, 3) > 0)
    assert float((ink * region).sum() / ink.sum()) > 0.95
    assert float(ink[8:].sum()) > 0.5 * float(ink[:4].sum())


def test_lifetimes_survive_save_and_load(square_runs, tmp_path):
    _, on, _ = square_runs
    for name in ("v.npz", "v.json"):
        back = SketchVideo.load(on.save(tmp_path / name))
        assert torch.equal(back.widths, on.widths) and torch.equal(back.same_life, on.same_life)
    assert not bool(back.same_life.all())


def test_an_interrupted_run_with_lifetimes_resumes_to_the_same_sketch(square_runs, tmp_path):
    clip, on, _ = square_runs
    cfg = _square_config(lifetimes=True)

    def interrupt(info):
        if info.phase == "main" and info.step == 8:  # after the first renewal (step 6)
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        VideoSketcher(cfg).fit(clip, atlas=_StillAtlas(), checkpoint_dir=tmp_path, callback=interrupt)
    resumed = VideoSketcher(cfg).fit(clip, atlas=_StillAtlas(), checkpoint_dir=tmp_path, resume=True)
    torch.testing.assert_close(resumed.points, on.points, atol=0, rtol=0)
    torch.testing.assert_close(resumed.widths, on.widths, atol=0, rtol=0)
    assert resumed.meta["breaks"] == on.meta["breaks"]


# ------------------------------------------------------------------ exports


def _hidden_video():
    """Two strokes over 3 frames: stroke 0 hidden (width 0) in frames 0 and 2, drawn in 1."""
    a = torch.tensor([[4.0, 8.0], [12.0, 4.0], [20.0, 12.0], [28.0, 8.0]])
    b = torch.tensor([[4.0, 24.0], [12.0, 20.0], [20.0, 28.0], [28.0, 24.0]])
    points = torch.stack([a, b]).expand(3, 2, 4, 2).clone()
    widths = torch.tensor([[0.0, 2.0], [3.0, 2.0], [0.0, 2.0]])
    return SketchVideo(points, widths, torch.tensor([[0.0, 0, 0, 1]] * 2), 32, 32, 4.0)


def _resvg(text):
    resvg_py = pytest.importorskip("resvg_py")
    from PIL import Image

    png = bytes(resvg_py.svg_to_bytes(svg_string=text, background="#ffffff"))
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64) / 255.0


def test_per_frame_svg_does_not_draw_a_hidden_stroke(tmp_path):
    from vecsketch.export import frame_svgs

    video = _hidden_video()
    files = frame_svgs(video, tmp_path)
    for t, f in enumerate(files):
        text = f.read_text()
        img = _resvg(text)
        dark = img.mean(-1) < 0.9
        assert dark[14:, :].any()  # stroke 1 is drawn in every frame
        assert dark[:14, :].any() == (t == 1), t  # stroke 0 only where its width is not 0
        # and the file says so (an independent XML parse): its width there is 0
        paths = [e for e in ET.fromstring(text).iter() if e.tag.endswith("path")]
        assert len(paths) == 2
        assert float(paths[0].get("stroke-width")) == float(video.widths[t, 0])


def test_animated_svg_hides_the_stroke_in_exactly_those_frames():
    from vecsketch.export import animated_svg_string

    video = _hidden_video()
    text = animated_svg_string(video)
    root = ET.fromstring(text)
    paths = [e for e in root.iter() if e.tag.endswith("path")]
    widths = [a for a in paths[0] if a.get("attributeName") == "stroke-width"]
    assert len(widths) == 1 and widths[0].get("calcMode") == "discrete"
    assert [float(v) for v in widths[0].get("values").split(";")] == [0.0, 3.0, 0.0]
    # what a renderer without animation shows (frame 0): stroke 0 is not drawn
    dark = _resvg(text).mean(-1) < 0.9
    assert not dark[:14].any() and dark[14:].any()


def test_lottie_hides_the_stroke_in_exactly_those_frames():
    from vecsketch.export.lottie import lottie_dict

    video = _hidden_video()
    doc = json.loads(json.dumps(lottie_dict(video)))
    rl = pytest.importorskip("rlottie_python")
    anim = rl.LottieAnimation.from_data(json.dumps(doc))
    for t in range(3):
        rgba = np.asarray(anim.render_pillow_frame(frame_num=t, width=32, height=32), np.float64)
        img = rgba[..., :3] / 255.0 + (1.0 - rgba[..., 3:] / 255.0)
        dark = img.mean(-1) < 0.9
        assert dark[14:].any()
        assert dark[:14].any() == (t == 1), t


def test_the_atlas_target_and_hed_do_not_combine():
    from vecsketch import SketchConfig

    with pytest.raises(ValueError, match="contour_source='atlas'.*contour_target='hed'"):
        SketchConfig(contour_source="atlas", contour_target="hed")
    assert SketchConfig(contour_source="atlas").contour_target == "contours"

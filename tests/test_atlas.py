"""The layered neural atlas: maps, gradients, files, training, resumption and metrics."""

from __future__ import annotations

import math

import pytest
import torch

from vecsketch.atlas import (
    AtlasConfig,
    GridEncoding,
    LayeredAtlas,
    PositionalEncoding,
    correspondence_error,
    fit_atlas,
    mask_iou,
    psnr,
)
from vecsketch.atlas import losses as L
from vecsketch.atlas.coords import Normalizer
from vecsketch.atlas.init import affine_from_flow, fit_affine
from vecsketch.checkpoint import load_checkpoint, save_checkpoint
from vecsketch.data import synthetic_clip
from vecsketch.flow import FlowField
from vecsketch.video import Clip

# Small, fast settings for unit tests (the benchmark runs the real budgets).
TINY = dict(
    samples=1024,
    color_grid_finest=128,
    color_grid_levels=4,
    alpha_grid_finest=32,
    alpha_grid_levels=3,
    mapping_grid_finest=16,
    mapping_grid_levels=2,
    bootstrap_steps=60,
    global_rigidity_steps=60,
    checkpoint_every=10,
)


@pytest.fixture(scope="module")
def tiny_clip() -> Clip:
    return synthetic_clip(frames=6, size=40, seed=3, supersample=2)


def _randomise(atlas: LayeredAtlas, scale: float = 0.05) -> LayeredAtlas:
    """Non-trivial parameters (grids start at zero) so that maps and gradients are generic."""
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in atlas.parameters():
            p.add_(torch.randn(p.shape, generator=g, dtype=p.dtype) * scale)
    return atlas


def _a3(a: torch.Tensor) -> torch.Tensor:
    return torch.cat((a.double(), torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)))


# ----------------------------------------------------------------------------- building blocks


def test_grid_encoding_matches_manual_trilinear():
    torch.manual_seed(0)
    enc = GridEncoding([(5, 4, 3)], 2, (1.0, 0.5, 1.0), reduce="sum", init_std=1.0).double()
    x = torch.rand(20, 3, dtype=torch.float64) * 2 - 1
    x[:, 1] *= 0.5
    grid = enc.grids[0][0]  # (F, D=3 (t), H=4 (y), W=5 (x))
    # manual: node coordinates at align_corners positions
    gx = (x[:, 0] + 1) / 2 * 4
    gy = (x[:, 1] / 0.5 + 1) / 2 * 3
    gt = (x[:, 2] + 1) / 2 * 2
    out = torch.zeros(20, 2, dtype=torch.float64)
    for dx in (0, 1):
        for dy in (0, 1):
            for dt in (0, 1):
                ix = (gx.floor() + dx).clamp(0, 4).long()
                iy = (gy.floor() + dy).clamp(0, 3).long()
                it = (gt.floor() + dt).clamp(0, 2).long()
                wx = 1 - (gx - ix).abs()
                wy = 1 - (gy - iy).abs()
                wt = 1 - (gt - it).abs()
                w = (wx.clamp(0) * wy.clamp(0) * wt.clamp(0))[:, None]
                out += w * grid[:, it, iy, ix].t()
    assert torch.allclose(enc(x), out, atol=1e-12)
    enc2 = GridEncoding([(3, 3), (5, 5)], 3, (1.0, 1.0), reduce="concat")
    assert enc2(torch.zeros(7, 2)).shape == (7, 6) and enc2.out_dim == 6


def test_positional_encoding_shape_and_values():
    pe = PositionalEncoding(3, 4)
    x = torch.rand(5, 3)
    y = pe(x)
    assert y.shape == (5, 3 * 9) and pe.out_dim == 27
    assert torch.allclose(y[:, :3], x)
    assert torch.allclose(y[:, 3 + 2 * 3 : 3 + 3 * 3], torch.sin(4 * math.pi * x), atol=1e-6)
    assert PositionalEncoding(3, 0)(x) is x and PositionalEncoding(3, 0).out_dim == 3
    no_input = PositionalEncoding(3, 2, include_input=False)
    assert no_input(x).shape == (5, no_input.out_dim) == (5, 12)
    # what encodes nothing, or is not a count, is refused (it returned its input as "0 columns")
    for args, kw, word in [((3, 0), {"include_input": False}, "encodes nothing"),
                           ((3, -1), {}, "num_frequencies"), ((0, 2), {}, "in_dim"),
                           ((3, 2.5), {}, "num_frequencies")]:  # fmt: skip
        with pytest.raises(ValueError, match=word):
            PositionalEncoding(*args, **kw)


def test_rigidity_loss_is_zero_for_rotations_and_grows_with_stretch():
    ang = torch.rand(50, dtype=torch.float64) * 6.28
    rot = torch.stack(
        (torch.stack((ang.cos(), -ang.sin()), -1), torch.stack((ang.sin(), ang.cos()), -1)), 1
    )
    assert float(L.rigidity_loss(rot, eps=0.0)) == pytest.approx(0.0, abs=1e-9)
    assert float(L.rigidity_loss(rot * 1.2, eps=0.0)) > 0.05
    shear = rot.clone()
    shear[:, 0, 1] += 0.3
    assert float(L.rigidity_loss(shear, eps=0.0)) > 0.01


def test_jacobian_of_scaled_identity_is_identity():
    norm = Normalizer(32, 48, 4, 0.8)
    xy = torch.rand(10, 2, dtype=torch.float64) * 30
    t = torch.zeros(10, dtype=torch.float64)

    def m(p):
        return norm.uv_scale * norm.xyt(p, t)[:, :2]

    jac = L.jacobian(
        m(xy),
        m(xy + torch.tensor([2.0, 0.0])),
        m(xy + torch.tensor([0.0, 3.0])),
        2.0,
        3.0,
        norm.uv_per_pixel,
    )
    assert torch.allclose(jac, torch.eye(2, dtype=torch.float64).expand(10, 2, 2))


def test_nla_preset_has_the_published_size():
    atlas = LayeredAtlas(AtlasConfig.nla(), 48, 64, 5)
    n = atlas.num_parameters()
    assert n["mapping_fg"] == 264_706 and n["mapping_bg"] == 133_122  # 6x256 and 4x256
    assert 1.21e6 < n["total"] < 1.23e6


def test_coordinate_normalisation():
    norm = Normalizer(20, 40, 5, 0.8)
    xyt = norm.xyt(
        torch.tensor([[0.0, 0.0], [40.0, 20.0], [20.0, 10.0]]), torch.tensor([0.0, 4.0, 2.0])
    )
    assert torch.allclose(xyt, torch.tensor([[-1.0, -0.5, -1.0], [1.0, 0.5, 1.0], [0.0, 0.0, 0.0]]))
    assert norm.uv_per_pixel == pytest.approx(2 * 0.8 / 40)


# ----------------------------------------------------------------------------- public maps


@pytest.mark.parametrize("preset", ["default", "nla"])
def test_map_foreground_gradient_matches_finite_differences(preset):
    cfg = AtlasConfig.from_preset(
        preset,
        mapping_hidden=32,
        mapping_fg_layers=3,
        mapping_bg_layers=2,
        alpha_hidden=16,
        color_hidden=16,
    )
    atlas = _randomise(LayeredAtlas(cfg, 24, 32, 5).double())
    g = torch.Generator().manual_seed(2)
    xy = torch.rand(6, 2, generator=g, dtype=torch.float64) * torch.tensor([30.0, 22.0]) + 1
    t = torch.tensor([0, 1, 2, 3, 4, 2.5], dtype=torch.float64)
    xy.requires_grad_(True)
    uv = atlas.map_foreground(xy, t)
    eps = 1e-6
    for k in range(2):  # d uv_k / d xy, point by point, against central differences
        (grad,) = torch.autograd.grad(uv[:, k].sum(), xy, retain_graph=True)
        for d in range(2):
            e = torch.zeros_like(xy)
            e[:, d] = eps
            with torch.no_grad():
                fd = (
                    atlas.map_foreground(xy + e, t)[:, k] - atlas.map_foreground(xy - e, t)[:, k]
                ) / (2 * eps)
            assert torch.allclose(grad[:, d], fd, rtol=1e-5, atol=1e-8), (k, d)
    assert torch.autograd.gradcheck(
        lambda p: atlas.map_background(p, t), (xy,), eps=1e-6, atol=1e-6
    )


def test_map_shapes_dtypes_and_broadcasting():
    atlas = _randomise(LayeredAtlas(AtlasConfig.default(**TINY), 16, 20, 4))
    xy = torch.rand(3, 5, 2) * 15
    assert atlas.map_foreground(xy, 2).shape == (3, 5, 2)
    assert atlas.map_foreground(xy, 1.5).shape == (3, 5, 2)
    assert atlas.map_background(xy, torch.tensor([0, 1, 2, 3, 3])).shape == (3, 5, 2)
    assert atlas.map_foreground(xy[0, 0], 0).shape == (2,)
    same = atlas.map_foreground(xy, torch.full((3, 5), 2))
    assert torch.allclose(same, atlas.map_foreground(xy, 2))
    # float64 input on a float32 atlas: computed in float32, returned as float64
    out = atlas.map_foreground(xy.double(), 2)
    assert out.dtype == torch.float64 and torch.allclose(out.float(), atlas.map_foreground(xy, 2))
    a = atlas.alpha_at(xy, 1)
    assert a.shape == (3, 5) and bool(((a > 0) & (a < 1)).all())
    assert atlas.reconstruct(0).shape == (3, 16, 20) and atlas.alpha(3).shape == (1, 16, 20)


def test_map_errors():
    atlas = LayeredAtlas(AtlasConfig.default(**TINY), 16, 20, 4)
    with pytest.raises(ValueError, match=r"xy must have shape \(\.\.\., 2\)"):
        atlas.map_foreground(torch.zeros(5, 3), 0)
    with pytest.raises(TypeError, match="xy must be float32 or float64"):
        atlas.map_foreground(torch.zeros(5, 2, dtype=torch.long), 0)
    with pytest.raises(TypeError, match="xy must be a torch.Tensor"):
        atlas.map_foreground([[1.0, 2.0]], 0)
    with pytest.raises(ValueError, match=r"t must lie in \[0, 3\]"):
        atlas.map_foreground(torch.zeros(5, 2), 4)
    with pytest.raises(ValueError, match="does not broadcast"):
        atlas.map_foreground(torch.zeros(5, 2), torch.zeros(4))
    with pytest.raises(TypeError, match="t must be"):
        atlas.map_foreground(torch.zeros(5, 2), "0")
    with pytest.raises(ValueError, match="finite"):
        atlas.map_foreground(torch.full((5, 2), float("nan")), 0)
    with pytest.raises(ValueError, match=r"t must be in \[0, 3\]"):
        atlas.reconstruct(7)


def test_save_load_roundtrip(tmp_path):
    atlas = _randomise(LayeredAtlas(AtlasConfig.default(**TINY), 16, 20, 4))
    atlas.info = {"steps": 3, "history": [{"step": 1, "loss": 0.5}]}
    path = atlas.save(tmp_path / "a.pt")
    back = LayeredAtlas.load(path)
    assert back.config == atlas.config and back.info["steps"] == 3
    for (k, v), (k2, v2) in zip(atlas.state_dict().items(), back.state_dict().items(), strict=True):
        assert k == k2 and torch.equal(v, v2)
    xy = torch.rand(10, 2) * 15
    assert torch.equal(atlas.map_foreground(xy, 1), back.map_foreground(xy, 1))
    assert torch.equal(atlas.reconstruct(2), back.reconstruct(2))
    (tmp_path / "junk.pt").write_bytes(b"nope")
    with pytest.raises(ValueError, match="cannot read checkpoint"):
        LayeredAtlas.load(tmp_path / "junk.pt")
    with pytest.raises(FileNotFoundError):
        LayeredAtlas.load(tmp_path / "missing.pt")


def test_load_refuses_files_that_hold_no_atlas(tmp_path):
    atlas = LayeredAtlas(AtlasConfig.default(**TINY), 16, 20, 4)
    good = atlas.state()
    path = tmp_path / "a.pt"

    def refused(content, reason):
        save_checkpoint(path, content) if isinstance(content, dict) else torch.save(content, path)
        with pytest.raises(ValueError, match=reason) as info:
            LayeredAtlas.load(path)
        assert str(path) in str(info.value) and "\n" not in str(info.value)

    refused([1, 2, 3], "it holds a list, expected a dict")
    refused({"weights": torch.zeros(3)}, "not a vecsketch atlas \\(format None, expected")
    refused(dict(good, format="vecsketch.atlas/0"), "format 'vecsketch.atlas/0'")
    refused({k: v for k, v in good.items() if k != "model"}, "lacks \\['model'\\]")
    refused(dict(good, shape=[4, 16]), "shape must be \\[T, H, W\\] >= 1, got \\[4, 16\\]")
    refused(dict(good, dtype="os"), "dtype must be one of .*got 'os'")
    refused(dict(good, config=[1]), "config must be a dict, got list")
    refused(dict(good, config=dict(good["config"], steps=0)), "steps must be a positive int")
    wrong = dict(good["model"])
    key = next(iter(wrong))
    wrong[key] = torch.zeros(wrong[key].numel() + 1)
    refused(dict(good, model=wrong), f"weights do not fit its configuration: .*{key}")
    refused(dict(good, model={}), "weights do not fit its configuration: .*Missing key")
    # A byte flipped inside a weight of a saved atlas is refused by the checkpoint's checksum.
    _randomise(atlas).save(path)
    weight = atlas.state_dict()[key].numpy().tobytes()
    raw = bytearray(path.read_bytes())
    assert raw.find(weight) >= 0
    raw[raw.find(weight) + len(weight) // 2] ^= 0x01
    path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="is corrupted: its checksum does not match"):
        LayeredAtlas.load(path)


# ----------------------------------------------------------------------------- metrics


def test_correspondence_error_of_the_true_mapping_is_zero(tiny_clip):
    """Set M_f to the ground truth (affine, no residual): the metric must report ~0 px."""
    clip = tiny_clip
    atlas = LayeredAtlas(AtlasConfig.default(**TINY), clip.height, clip.width, len(clip)).double()
    norm = atlas.norm
    L_ = norm.long_side
    n_mat = torch.tensor(
        [[2.0 / L_, 0, -clip.width / L_], [0, 2.0 / L_, -clip.height / L_], [0, 0, 1]],
        dtype=torch.float64,
    )
    ref = _a3(clip.foreground_affine[2])
    with torch.no_grad():
        for t in range(len(clip)):
            g = ref @ torch.linalg.inv(_a3(clip.foreground_affine[t]))  # frame t -> frame 2
            atlas.mapping_fg.affine[t] = (0.8 * n_mat @ g @ torch.linalg.inv(n_mat))[:2]
    res = correspondence_error(atlas, clip, [(0, 3), (1, 5)])
    assert res.median < 1e-4 and res.mean < 1e-3
    assert all(p.count > 50 for p in res.pairs)
    # shifting frame 5's atlas coordinates by du moves every match in frame 5 by
    # d = (J_5 2 / L)^-1 (du, 0) pixels (J_5: the affine's linear part), whatever the point
    du = norm.uv_per_pixel
    with torch.no_grad():
        atlas.mapping_fg.affine[5, 0, 2] += du
    d = torch.linalg.solve(
        atlas.mapping_fg.affine[5, :, :2].detach() * (2 / L_), torch.tensor([du, 0.0]).double()
    )
    res2 = correspondence_error(atlas, clip, [(1, 5)])
    assert res2.median == pytest.approx(float(d.norm()), rel=1e-3)
    assert res2.pairs[0].max == pytest.approx(float(d.norm()), rel=1e-3)
    # without sub-pixel refinement the nearest pixel centre is up to ~0.7 px away
    res3 = correspondence_error(atlas, clip, [(0, 3)], refine=False)
    assert 0.2 < res3.mean < 0.71


def test_correspondence_error_needs_ground_truth(tiny_clip):
    atlas = LayeredAtlas(
        AtlasConfig.default(**TINY), tiny_clip.height, tiny_clip.width, len(tiny_clip)
    )
    plain = Clip(frames=tiny_clip.frames, masks=tiny_clip.masks)
    with pytest.raises(ValueError, match="foreground_affine"):
        correspondence_error(atlas, plain)
    with pytest.raises(ValueError, match="pairs"):
        correspondence_error(atlas, tiny_clip, [(0, 9)])


def test_psnr_and_iou():
    a = torch.zeros(3, 4, 4)
    assert float(psnr(a + 0.1, a)) == pytest.approx(20.0)
    m1 = torch.zeros(4, 4, dtype=torch.bool)
    m1[:2] = True
    m2 = torch.zeros(4, 4, dtype=torch.bool)
    m2[1:3] = True
    assert float(mask_iou(m1, m2)) == pytest.approx(4 / 12)
    assert float(mask_iou(m1 & False, m2 & False)) == 1.0


def test_affine_from_flow_recovers_a_known_motion():
    torch.manual_seed(0)
    src = torch.rand(500, 2, dtype=torch.float64) * 50
    f_true = torch.tensor([[0.98, -0.1, 3.0], [0.12, 1.02, -2.0], [0, 0, 1]], dtype=torch.float64)
    dst = src @ f_true[:2, :2].t() + f_true[:2, 2]
    dst[:40] += 15.0  # outliers (another motion) are down-weighted
    assert torch.allclose(fit_affine(src, dst, iters=8), f_true, atol=1e-2)
    # through a flow field: uniform 2 px shift per frame -> frame t maps to the middle frame
    h, w, t = 24, 30, 5
    fwd = torch.zeros(t - 1, 2, h, w)
    fwd[:, 0] = 2.0
    masks = torch.zeros(t, 1, h, w, dtype=torch.bool)
    masks[:, :, 4:20, 5:25] = True
    ok = torch.ones(t - 1, 1, h, w, dtype=torch.bool)
    flow = FlowField(fwd, -fwd, ok, ok)
    norm = Normalizer(h, w, t, 0.8)
    aff = affine_from_flow(flow, masks, norm, layer="foreground")
    # frame 0 is 2 frames before the middle: its points sit 4 px further right there
    expect_shift = 0.8 * 4 * 2 / w
    assert aff[0, 0, 2] == pytest.approx(expect_shift, abs=1e-6)
    assert aff[2, 0, 2] == pytest.approx(0.0, abs=1e-9)
    assert affine_from_flow(flow, None, norm, layer="foreground") is None


# ----------------------------------------------------------------------------- training


def _fit(clip, steps, **kw):
    cfg = AtlasConfig.default(**{**TINY, **kw.pop("cfg", {})})
    return fit_atlas(clip, cfg, steps=steps, progress=False, **kw)


def test_short_run_loss_falls_and_correspondence_improves(tiny_clip):
    logs = []
    start = _fit(tiny_clip, 1)
    atlas = _fit(tiny_clip, 250, callback=lambda s, lg, a: logs.append(lg))
    first = sum(lg["rgb"] for lg in logs[:10]) / 10
    last = sum(lg["rgb"] for lg in logs[-10:]) / 10
    assert last < 0.2 * first
    pairs = [(0, 3), (1, 5), (0, 5)]
    before = correspondence_error(start, tiny_clip, pairs)
    after = correspondence_error(atlas, tiny_clip, pairs)
    assert after.mean < 0.8 * before.mean and after.median < 1.0
    assert float(atlas.mask_iou(tiny_clip).mean()) > 0.9
    assert atlas.psnr(tiny_clip).shape == (len(tiny_clip),)
    assert atlas.info["steps"] == 250 and atlas.info["stopped_by"] == "steps"


def test_flow_initialisation_beats_identity(tiny_clip):
    flow_init = correspondence_error(_fit(tiny_clip, 1), tiny_clip, [(0, 5)])
    identity = correspondence_error(
        _fit(tiny_clip, 1, cfg=dict(affine_init="identity")), tiny_clip, [(0, 5)]
    )
    assert flow_init.mean < 0.5 * identity.mean


def test_resume_after_interruption_matches_an_uninterrupted_run(tiny_clip, tmp_path):
    full = _fit(tiny_clip, 40)

    def stop_at_25(step, logs, atlas):
        if step == 25:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _fit(tiny_clip, 40, checkpoint_dir=tmp_path, callback=stop_at_25)
    ckpt = load_checkpoint(tmp_path / "atlas_train.pt")  # checksummed: not a bare torch.save
    assert ckpt["step"] == 25  # the interrupted step was saved, nothing lost
    resumed = _fit(tiny_clip, 40, checkpoint_dir=tmp_path, resume=True)
    assert resumed.info["steps"] == 40
    for (k, v), v2 in zip(full.state_dict().items(), resumed.state_dict().values(), strict=True):
        assert torch.allclose(v, v2, rtol=0, atol=1e-6), k
    # the final checkpoint loads as an atlas too
    assert torch.equal(
        LayeredAtlas.load(tmp_path / "atlas_train.pt").reconstruct(1), resumed.reconstruct(1)
    )


def test_resume_refuses_a_different_clip_or_settings(tiny_clip, tmp_path):
    _fit(tiny_clip, 10, checkpoint_dir=tmp_path)
    other = synthetic_clip(frames=6, size=40, seed=4, supersample=2)
    with pytest.raises(ValueError, match="different clip"):
        _fit(other, 20, checkpoint_dir=tmp_path, resume=True)
    with pytest.raises(ValueError, match="different settings"):
        _fit(tiny_clip, 20, checkpoint_dir=tmp_path, resume=True, cfg=dict(rgb_weight=1.0))
    with pytest.raises(ValueError, match="checkpoint_dir"):
        _fit(tiny_clip, 20, resume=True)


def test_max_seconds_stops_cleanly(tiny_clip):
    atlas = _fit(tiny_clip, 100_000, max_seconds=1.0)
    assert atlas.info["stopped_by"] == "max_seconds" and 0 < atlas.info["steps"] < 100_000


def test_clip_without_masks_trains(tiny_clip):
    plain = Clip(frames=tiny_clip.frames, fps=tiny_clip.fps)
    logs = []
    atlas = _fit(plain, 30, callback=lambda s, lg, a: logs.append(lg))
    assert "bootstrap" not in logs[0] and math.isfinite(logs[-1]["loss"])
    assert atlas.reconstruct(0).shape == (3, 40, 40)


def test_single_frame_and_float64(tiny_clip):
    one = tiny_clip.subclip(0, 1)
    atlas = _fit(one, 5, dtype=torch.float64)
    assert next(atlas.parameters()).dtype == torch.float64
    assert (
        atlas.map_foreground(torch.rand(3, 2, dtype=torch.float64) * 30, 0).dtype == torch.float64
    )


def test_fit_errors(tiny_clip):
    with pytest.raises(TypeError, match="Clip"):
        fit_atlas(tiny_clip.frames, progress=False)
    with pytest.raises(ValueError, match="steps"):
        fit_atlas(tiny_clip, steps=0, progress=False)
    with pytest.raises(TypeError, match="AtlasConfig"):
        fit_atlas(tiny_clip, config={"steps": 3}, progress=False)
    with pytest.raises(ValueError, match="max_seconds"):
        fit_atlas(tiny_clip, max_seconds=-1, progress=False)
    with pytest.raises(ValueError, match="mapping_kind"):
        AtlasConfig(mapping_kind="hash")
    with pytest.raises(ValueError, match="samples"):
        AtlasConfig(samples=0)
    with pytest.raises(ValueError, match="rgb_weight"):
        AtlasConfig(rgb_weight=-1.0)
    with pytest.raises(ValueError, match="preset"):
        AtlasConfig.from_preset("fast")


def test_export_writes_pictures(tiny_clip, tmp_path):
    atlas = _fit(tiny_clip, 20)
    files = atlas.export(tmp_path / "out", tiny_clip, atlas_resolution=64)
    for name in (
        "reconstruction.mp4",
        "alpha.mp4",
        "comparison.mp4",
        "atlas_foreground.png",
        "atlas_background.png",
        "atlas_foreground_used.png",
        "psnr.json",
        "frame_0000_reconstruction.png",
        "frame_0000_alpha.png",
    ):
        assert files[name].is_file() and files[name].stat().st_size > 0, name
    # The atlas videos are written like the sketch's MP4s: H.264 (browsers play it) with the
    # ``video`` extra, every frame there.
    import importlib.util

    from vecsketch.export.previews import mp4_codec
    from vecsketch.video import load_clip

    for name in ("reconstruction.mp4", "alpha.mp4", "comparison.mp4"):
        if importlib.util.find_spec("imageio_ffmpeg") is not None:
            assert mp4_codec(files[name]).startswith("avc1."), name
        assert load_clip(files[name]).num_frames == tiny_clip.num_frames, name


# ----------------------------------------------------------------------------- slow targets


@pytest.mark.slow
def test_synthetic_target_correspondence():
    """The issue's target on the 128 x 128, 24-frame clip: median <= 0.6 px and mean <= 1.0 px
    per pair, alpha IoU >= 0.97 (a fixed step budget: no timing in tests; the benchmark times)."""
    clip = synthetic_clip(frames=24, size=128, seed=0)
    atlas = fit_atlas(clip, AtlasConfig.default(), steps=2000, progress=False)
    res = correspondence_error(atlas, clip)
    for p in res.pairs:
        assert p.median <= 0.6 and p.mean <= 1.0, res.table()
    assert float(atlas.mask_iou(clip).min()) >= 0.97


@pytest.mark.slow
def test_blackswan_target_psnr():
    from vecsketch.data import shared_data_path
    from vecsketch.video import load_clip

    root = shared_data_path("blackswan")
    clip = load_clip(root / "frames", root / "masks", max_frames=50, crop="mask", size=224)
    atlas = fit_atlas(clip, AtlasConfig.default(), steps=6000, progress=False)
    assert float(atlas.psnr(clip).mean()) >= 36.0
    assert float(atlas.mask_iou(clip).min()) >= 0.97

"""Tests of vecsketch.clip: CLIP's visual towers, their weights loader and its safety.

Full-size towers are only run where it is cheap (parameter counts and shapes on the meta device,
one forward of RN50 and ViT-B/32 at batch 1); everything else uses small configurations of the
same classes. Independent truth: exact published parameter counts, torch's own
nn.MultiheadAttention / F.multi_head_attention_forward, and a functional re-derivation of the
ResNet from its state-dict keys.
"""

from __future__ import annotations

import copy
import io
import os
import pickle
import re
import struct
import warnings
import zipfile
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from vecsketch.clip import (
    CLIP_MEAN,
    CLIP_STD,
    MODEL_NAMES,
    WEIGHTS_ENV_VAR,
    ModifiedResNet,
    UnsafeCheckpointError,
    VisionTransformer,
    create_visual,
    load_visual,
    load_visual_state_dict,
    normalize,
    read_torchscript_state_dict,
    resolve_weights_path,
    visual_from_state_dict,
)
from vecsketch.clip.archive import is_torchscript_archive
from vecsketch.clip.tower import resize_positional_embedding

PUBLISHED_PARAMS = {
    "RN50": 38_316_896,
    "RN101": 56_259_936,
    "ViT-B/32": 87_849_216,
    "ViT-B/16": 86_192_640,
}
TINY_RESNET = dict(layers=(1, 2, 1, 1), output_dim=64, heads=4, input_resolution=64, width=8)
TINY_VIT = dict(input_resolution=64, patch_size=16, width=128, layers=2, heads=2, output_dim=32)

# Key names of OpenAI's text tower; several collide with ViT names once "visual." is stripped.
FAKE_TEXT_KEYS = {
    "positional_embedding": (77, 16),
    "text_projection": (16, 8),
    "logit_scale": (),
    "token_embedding.weight": (10, 16),
    "transformer.resblocks.0.attn.in_proj_weight": (48, 16),
    "ln_final.weight": (16,),
}


def tiny(kind: str) -> nn.Module:
    tower = ModifiedResNet(**TINY_RESNET) if kind == "resnet" else VisionTransformer(**TINY_VIT)
    return randomize(tower).eval().requires_grad_(False)


def randomize(module: nn.Module) -> nn.Module:
    """Give every parameter and float buffer distinct values, so each key's value matters."""
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, t in list(module.named_parameters()) + list(module.named_buffers()):
            if not t.is_floating_point():
                t.fill_(7)
            elif name.endswith("running_var"):
                t.copy_(torch.rand(t.shape, generator=g) + 0.5)
            else:
                t.copy_(torch.randn(t.shape, generator=g) * (0.3 if t.dim() > 1 else 0.1))
    return module


def images_for(tower: nn.Module, batch: int = 1, size: int | None = None) -> torch.Tensor:
    s = size or tower.input_resolution
    return normalize(torch.rand(batch, 3, s, s, generator=torch.Generator().manual_seed(2)))


def half_rounded(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.half().to(v.dtype) if v.is_floating_point() else v for k, v in state.items()}


def assert_same_state(loaded: nn.Module, expected: dict[str, torch.Tensor]) -> None:
    got = loaded.state_dict()
    assert set(got) == set(expected)
    for k, v in expected.items():
        assert torch.equal(got[k], v.to(got[k].dtype)), k


# -- architecture ----------------------------------------------------------------------------


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_parameter_counts_match_published(name):
    with torch.device("meta"):  # counts need no memory and no init
        tower = create_visual(name)
    assert sum(p.numel() for p in tower.parameters()) == PUBLISHED_PARAMS[name]
    assert tower.name == name


EXPECTED_SHAPES = {
    "RN50": {
        "stem": (64, 56, 56),
        "layer1": (256, 56, 56),
        "layer2": (512, 28, 28),
        "layer3": (1024, 14, 14),
        "layer4": (2048, 7, 7),
        "embedding": (1024,),
    },
    "RN101": {
        "stem": (64, 56, 56),
        "layer1": (256, 56, 56),
        "layer2": (512, 28, 28),
        "layer3": (1024, 14, 14),
        "layer4": (2048, 7, 7),
        "embedding": (512,),
    },
    "ViT-B/32": {**{f"block{i}": (50, 768) for i in range(12)}, "embedding": (512,)},
    "ViT-B/16": {**{f"block{i}": (197, 768) for i in range(12)}, "embedding": (512,)},
}


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_feature_names_and_shapes_full_size(name):
    with torch.device("meta"):  # shape propagation only
        tower = create_visual(name)
        feats = tower.forward_features(torch.empty(2, 3, 224, 224), tower.layer_names)
    assert tower.layer_names == tuple(EXPECTED_SHAPES[name])
    assert {k: tuple(v.shape[1:]) for k, v in feats.items()} == EXPECTED_SHAPES[name]
    assert all(v.shape[0] == 2 for v in feats.values())
    assert tower.embed_dim == EXPECTED_SHAPES[name]["embedding"][0]
    assert tower.input_resolution == 224


@pytest.mark.parametrize("name", ["RN50", "ViT-B/32"])
def test_full_size_forward(name):
    tower = create_visual(name)
    x = images_for(tower)
    feats = tower.forward_features(x, tower.layer_names)
    assert {k: tuple(v.shape[1:]) for k, v in feats.items()} == EXPECTED_SHAPES[name]
    assert all(bool(torch.isfinite(v).all()) for v in feats.values())
    torch.testing.assert_close(tower(x), feats["embedding"], rtol=0, atol=0)


def test_tiny_shapes():
    r = ModifiedResNet(**TINY_RESNET).eval()
    feats = r.forward_features(torch.zeros(2, 3, 64, 64), r.layer_names)
    assert {k: tuple(v.shape) for k, v in feats.items()} == {
        "stem": (2, 8, 16, 16),
        "layer1": (2, 32, 16, 16),
        "layer2": (2, 64, 8, 8),
        "layer3": (2, 128, 4, 4),
        "layer4": (2, 256, 2, 2),
        "embedding": (2, 64),
    }
    v = VisionTransformer(**TINY_VIT).eval()
    feats = v.forward_features(torch.zeros(2, 3, 64, 64), v.layer_names)
    assert {k: tuple(t.shape) for k, t in feats.items()} == {
        "block0": (2, 17, 128),
        "block1": (2, 17, 128),
        "embedding": (2, 32),
    }


def test_published_key_names():
    with torch.device("meta"):
        rn = create_visual("RN101").state_dict()
        vit = create_visual("ViT-B/32").state_dict()
    for key, shape in {
        "conv1.weight": (32, 3, 3, 3),
        "conv3.weight": (64, 32, 3, 3),
        "layer1.0.conv1.weight": (64, 64, 1, 1),
        "layer1.0.downsample.0.weight": (256, 64, 1, 1),
        "layer2.0.downsample.1.running_var": (512,),
        "layer3.22.bn3.num_batches_tracked": (),
        "attnpool.positional_embedding": (50, 2048),
        "attnpool.q_proj.weight": (2048, 2048),
        "attnpool.c_proj.weight": (512, 2048),
    }.items():
        assert tuple(rn[key].shape) == shape, key
    assert "layer3.23.conv1.weight" not in rn
    for key, shape in {
        "conv1.weight": (768, 3, 32, 32),
        "class_embedding": (768,),
        "positional_embedding": (50, 768),
        "ln_pre.weight": (768,),
        "transformer.resblocks.11.attn.in_proj_weight": (2304, 768),
        "transformer.resblocks.0.attn.in_proj_bias": (2304,),
        "transformer.resblocks.0.attn.out_proj.weight": (768, 768),
        "transformer.resblocks.0.mlp.c_fc.weight": (3072, 768),
        "transformer.resblocks.0.mlp.c_proj.bias": (768,),
        "transformer.resblocks.0.ln_2.bias": (768,),
        "ln_post.weight": (768,),
        "proj": (768, 512),
    }.items():
        assert tuple(vit[key].shape) == shape, key


# -- numerics against independent references ------------------------------------------------


def _bn(x, sd, p):
    return F.batch_norm(
        x, sd[p + "running_mean"], sd[p + "running_var"], sd[p + "weight"], sd[p + "bias"]
    )


def _reference_resnet(x, sd, layers, heads):
    """The modified ResNet re-derived from its key names with torch.nn.functional."""
    for i, stride in ((1, 2), (2, 1), (3, 1)):
        x = F.relu(_bn(F.conv2d(x, sd[f"conv{i}.weight"], stride=stride, padding=1), sd, f"bn{i}."))
    x = F.avg_pool2d(x, 2)
    for stage, blocks in enumerate(layers, start=1):
        for j in range(blocks):
            p, s = f"layer{stage}.{j}.", (2 if stage > 1 and j == 0 else 1)
            out = F.relu(_bn(F.conv2d(x, sd[p + "conv1.weight"]), sd, p + "bn1."))
            out = F.relu(_bn(F.conv2d(out, sd[p + "conv2.weight"], padding=1), sd, p + "bn2."))
            out = _bn(F.conv2d(F.avg_pool2d(out, s), sd[p + "conv3.weight"]), sd, p + "bn3.")
            if p + "downsample.0.weight" in sd:
                short = F.conv2d(F.avg_pool2d(x, s), sd[p + "downsample.0.weight"])
                x = _bn(short, sd, p + "downsample.1.")
            x = F.relu(out + x)
    t = x.flatten(2).permute(2, 0, 1)  # (HW, B, C), the layout torch's MHA expects
    t = torch.cat([t.mean(0, keepdim=True), t]) + sd["attnpool.positional_embedding"][:, None]
    a = "attnpool."
    qkv_bias = torch.cat([sd[a + "q_proj.bias"], sd[a + "k_proj.bias"], sd[a + "v_proj.bias"]])
    out, _ = F.multi_head_attention_forward(
        t[:1],
        t,
        t,
        t.shape[-1],
        heads,
        in_proj_weight=None,
        in_proj_bias=qkv_bias,
        bias_k=None,
        bias_v=None,
        add_zero_attn=False,
        dropout_p=0.0,
        out_proj_weight=sd[a + "c_proj.weight"],
        out_proj_bias=sd[a + "c_proj.bias"],
        use_separate_proj_weight=True,
        q_proj_weight=sd[a + "q_proj.weight"],
        k_proj_weight=sd[a + "k_proj.weight"],
        v_proj_weight=sd[a + "v_proj.weight"],
        need_weights=False,
    )
    return out[0]


def test_resnet_matches_functional_reference():
    tower = tiny("resnet").double()
    x = images_for(tower, batch=2).double()
    ref = _reference_resnet(x, tower.state_dict(), TINY_RESNET["layers"], TINY_RESNET["heads"])
    torch.testing.assert_close(tower(x), ref, rtol=1e-10, atol=1e-10)


def _reference_vit(x, tower):
    """The ViT forward with torch's nn.MultiheadAttention in (tokens, batch, width) layout."""
    t = tower.conv1(x).flatten(2).permute(2, 0, 1)  # (P, B, C)
    cls = tower.class_embedding.expand(1, x.shape[0], -1)
    t = tower.ln_pre(torch.cat([cls, t]) + tower.positional_embedding[:, None])
    weights = []
    for block in tower.transformer.resblocks:
        mha = nn.MultiheadAttention(t.shape[-1], tower.heads).to(t.dtype)
        mha.load_state_dict(block.attn.state_dict())
        h = block.ln_1(t)
        a, w = mha(h, h, h, need_weights=True, average_attn_weights=False)  # w: (B, heads, T, T)
        weights.append(w[:, :, 0])
        t = t + a
        m = block.mlp.c_fc(block.ln_2(t))
        t = t + block.mlp.c_proj(m * torch.sigmoid(1.702 * m))
    return tower.ln_post(t[0]) @ tower.proj, torch.stack(weights, dim=1)


def test_vit_matches_multihead_attention_reference():
    tower = tiny("vit").double()
    x = images_for(tower, batch=2).double()
    emb, att = _reference_vit(x, tower)
    torch.testing.assert_close(tower(x), emb, rtol=1e-10, atol=1e-10)
    got = tower.cls_attention(x, include_cls=True)
    torch.testing.assert_close(got, att, rtol=1e-10, atol=1e-10)


def test_cls_attention_shapes_and_normalisation():
    tower = tiny("vit")
    x = images_for(tower, batch=2)
    att = tower.cls_attention(x)
    assert att.shape == (2, 2, 2, 16)  # (B, L, heads, patches)
    full = tower.cls_attention(x, include_cls=True)
    assert full.shape == (2, 2, 2, 17)
    torch.testing.assert_close(full[..., 1:], att)
    torch.testing.assert_close(full.sum(-1), torch.ones(2, 2, 2))
    assert bool((att >= 0).all()) and bool((att.sum(-1) < 1).all())
    # Batch elements are independent.
    torch.testing.assert_close(tower.cls_attention(x[1:]), att[1:])


def test_cls_attention_full_size_shape():
    with torch.device("meta"):
        tower = create_visual("ViT-B/16")
        assert tower.cls_attention(torch.empty(1, 3, 224, 224)).shape == (1, 12, 12, 196)


def test_gradients_reach_the_images():
    for kind in ("resnet", "vit"):
        tower = tiny(kind)
        x = images_for(tower).requires_grad_(True)
        name = "layer2" if kind == "resnet" else "block1"
        tower.forward_features(x, [name])[name].square().mean().backward()
        assert x.grad is not None and bool(torch.isfinite(x.grad).all())
        assert float(x.grad.abs().max()) > 0


def test_float64_images_into_float32_tower():
    tower = tiny("resnet")
    x = images_for(tower)
    out = tower(x.double())
    assert out.dtype == torch.float64
    torch.testing.assert_close(out, tower(x).double())


def test_half_precision_tower_takes_float32_images():
    for kind in ("resnet", "vit"):
        tower = tiny(kind)
        half = visual_from_state_dict(tower.state_dict(), dtype=torch.float16)
        assert half.dtype == torch.float16
        x = images_for(tower)
        out, ref = half(x), tower(x)
        assert out.dtype == torch.float32
        torch.testing.assert_close(out, ref, rtol=0, atol=5e-3 * float(ref.abs().max()))


# -- early stopping ---------------------------------------------------------------------------


def _count_calls(modules: dict[str, nn.Module]) -> dict[str, int]:
    counts = dict.fromkeys(modules, 0)
    for name, module in modules.items():

        def hook(*_args, _name=name):
            counts[_name] += 1

        module.register_forward_hook(hook)
    return counts


def test_resnet_stops_after_deepest_requested_layer():
    tower = tiny("resnet")
    counts = _count_calls(
        {n: getattr(tower, n) for n in ("layer1", "layer2", "layer3", "layer4", "attnpool")}
    )
    feats = tower.forward_features(images_for(tower), ["layer2"])
    assert list(feats) == ["layer2"]
    assert counts == {"layer1": 1, "layer2": 1, "layer3": 0, "layer4": 0, "attnpool": 0}
    tower.forward_features(images_for(tower), ["layer3", "stem"])
    assert counts == {"layer1": 2, "layer2": 2, "layer3": 1, "layer4": 0, "attnpool": 0}


def test_vit_stops_after_deepest_requested_block():
    tower = VisionTransformer(64, 16, 128, 4, 2, 32).eval()
    blocks = {f"b{i}": b for i, b in enumerate(tower.transformer.resblocks)}
    counts = _count_calls({**blocks, "ln_post": tower.ln_post})
    tower.forward_features(torch.zeros(1, 3, 64, 64), "block1")
    assert counts == {"b0": 1, "b1": 1, "b2": 0, "b3": 0, "ln_post": 0}


# -- other input sizes and bad input ---------------------------------------------------------


def test_positional_embedding_resampling():
    pos = torch.randn(1 + 4 * 4, 8)
    assert resize_positional_embedding(pos, (4, 4)) is pos  # native size: untouched
    const = torch.cat([torch.randn(1, 8), torch.ones(16, 8) * 3.0])
    out = resize_positional_embedding(const, (6, 2))
    assert out.shape == (13, 8)
    torch.testing.assert_close(out[0], const[0])
    torch.testing.assert_close(out[1:], torch.full((12, 8), 3.0))


def test_non_native_sizes_resample_positional_embeddings():
    r = tiny("resnet")
    assert r(images_for(r, size=128)).shape == (1, 64)
    x = normalize(torch.rand(1, 3, 96, 64))
    assert r.forward_features(x, ["layer4", "embedding"])["layer4"].shape == (1, 256, 3, 2)
    v = tiny("vit")
    assert v(images_for(v, size=96)).shape == (1, 32)
    assert v.cls_attention(images_for(v, size=96)).shape == (1, 2, 2, 36)
    assert v.forward_features(images_for(v, size=32), "block0")["block0"].shape == (1, 5, 128)


@pytest.mark.parametrize(
    "bad, exc, match",
    [
        ("not a tensor", TypeError, "images must be a torch.Tensor"),
        (torch.zeros(1, 3, 64, 64, dtype=torch.uint8), TypeError, "floating-point"),
        (torch.zeros(3, 64, 64), ValueError, r"\(B, 3, H, W\)"),
        (torch.zeros(1, 4, 64, 64), ValueError, r"\(B, 3, H, W\)"),
        (torch.zeros(1, 1, 64, 64), ValueError, r"\(B, 3, H, W\)"),
        (torch.zeros(1, 3, 64, 48), ValueError, "multiples of 32"),
        (torch.zeros(1, 3, 64, 64, device="meta"), ValueError, "same device"),
    ],
)
def test_bad_images_raise_clear_errors(bad, exc, match):
    tower = tiny("resnet")
    with pytest.raises(exc, match=match):
        tower(bad)


def test_bad_layer_names_and_vit_sizes():
    r, v = tiny("resnet"), tiny("vit")
    x = images_for(r)
    with pytest.raises(ValueError, match="valid names: stem, layer1"):
        r.forward_features(x, ["layer5"])
    with pytest.raises(ValueError, match="at least one"):
        r.forward_features(x, [])
    with pytest.raises(TypeError, match="layers must be"):
        r.forward_features(x, 3)
    with pytest.raises(ValueError, match="multiples of 16"):
        v(torch.zeros(1, 3, 64, 40))
    with pytest.raises(ValueError, match="block0"):
        v.forward_features(torch.zeros(1, 3, 64, 64), "layer1")


def test_create_visual_rejects_unknown_names():
    with pytest.raises(ValueError, match=r"'RN50', 'RN101', 'ViT-B/32', 'ViT-B/16'"):
        create_visual("ViT-L/14")
    t = create_visual("RN50")
    assert not t.training and not any(p.requires_grad for p in t.parameters())


# -- normalisation ----------------------------------------------------------------------------


def test_normalisation_constants_and_rgb_order():
    assert CLIP_MEAN == (0.48145466, 0.4578275, 0.40821073)
    assert CLIP_STD == (0.26862954, 0.26130258, 0.27577711)
    red = torch.zeros(1, 3, 2, 2, dtype=torch.float64)
    red[:, 0] = 1.0
    out = normalize(red)
    assert out.dtype == torch.float64
    expected = [
        (1 - CLIP_MEAN[0]) / CLIP_STD[0],
        -CLIP_MEAN[1] / CLIP_STD[1],
        -CLIP_MEAN[2] / CLIP_STD[2],
    ]
    torch.testing.assert_close(out[0, :, 0, 0], torch.tensor(expected, dtype=torch.float64))
    mean_image = torch.tensor(CLIP_MEAN).view(1, 3, 1, 1).expand(2, 3, 4, 4)
    torch.testing.assert_close(normalize(mean_image), torch.zeros(2, 3, 4, 4))


def test_normalize_rejects_bad_input():
    with pytest.raises(TypeError, match="images.float\\(\\) / 255"):
        normalize(torch.zeros(1, 3, 4, 4, dtype=torch.uint8))
    with pytest.raises(ValueError, match="in \\[0, 1\\]"):
        normalize(torch.full((1, 3, 4, 4), 255.0))
    with pytest.raises(ValueError, match="\\(B, 3, H, W\\) RGB"):
        normalize(torch.zeros(1, 4, 4, 4))


# -- round trips through every accepted file format ------------------------------------------


class _FullModel(nn.Module):
    """Stand-in for a whole CLIP model: the tower as ``visual`` plus text-side parameters."""

    def __init__(self, visual: nn.Module) -> None:
        super().__init__()
        self.visual = visual
        self.logit_scale = nn.Parameter(torch.tensor(4.6))
        self.text_projection = nn.Parameter(torch.randn(16, 8))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.visual(x) * self.logit_scale.exp()


def _save_torchscript(tower: nn.Module, path: Path, half: bool) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about Python-side input checks
        # A copy: the traced module shares its tensors, and .half() below would convert them.
        module = torch.jit.trace(
            _FullModel(copy.deepcopy(tower)), images_for(tower), check_trace=False
        )
        if half:
            module = module.half()
        torch.jit.save(module, str(path))  # (deprecated in favour of torch.export)


def _write(fmt: str, tower: nn.Module, path: Path, half: bool) -> None:
    sd = {
        k: (v.half() if half and v.is_floating_point() else v)
        for k, v in tower.state_dict().items()
    }
    if fmt == "openai":
        full = {"visual." + k: v for k, v in sd.items()}
        full.update({k: torch.randn(s) for k, s in FAKE_TEXT_KEYS.items()})
        torch.save(full, path)
    elif fmt == "legacy":  # torch.save's pre-1.6 (non-zip) format
        torch.save(
            {"visual." + k: v for k, v in sd.items()}, path, _use_new_zipfile_serialization=False
        )
    elif fmt == "visual_only":
        torch.save(sd, path)
    elif fmt == "open_clip":
        wrapped = {"module.visual." + k: v for k, v in sd.items()}
        wrapped.update({"module." + k: torch.randn(s) for k, s in FAKE_TEXT_KEYS.items()})
        torch.save({"epoch": 3, "name": "test", "state_dict": wrapped}, path)
    else:
        _save_torchscript(tower, path, half)


@pytest.mark.parametrize("half", [False, True], ids=["fp32", "fp16"])
@pytest.mark.parametrize("fmt", ["openai", "legacy", "visual_only", "open_clip", "torchscript"])
@pytest.mark.parametrize("kind", ["resnet", "vit"])
def test_round_trip(kind, fmt, half, tmp_path):
    tower = tiny(kind)
    path = tmp_path / "weights.pt"
    _write(fmt, tower, path, half)
    loaded = load_visual(path)
    assert type(loaded) is type(tower)
    assert loaded.config == tower.config  # architecture inferred from names and shapes
    assert loaded.dtype == torch.float32 and not loaded.training
    expected = half_rounded(tower.state_dict()) if half else tower.state_dict()
    assert_same_state(loaded, expected)
    x = images_for(tower)
    if half:  # exact against the rounded weights, loose against the original ones
        reference = type(tower)(**tower.config).eval()
        reference.load_state_dict(expected)
        torch.testing.assert_close(loaded(x), reference(x), rtol=0, atol=0)
        torch.testing.assert_close(loaded(x), tower(x), rtol=0.05, atol=0.05)
    else:
        torch.testing.assert_close(loaded(x), tower(x), rtol=0, atol=0)


def test_torchscript_archive_layout_and_no_jit(tmp_path, monkeypatch):
    tower = tiny("vit")
    path = tmp_path / "ViT-B-32.pt"
    _save_torchscript(tower, path, half=True)
    names = zipfile.ZipFile(path).namelist()
    assert "ViT-B-32/data.pkl" in names and "ViT-B-32/constants.pkl" in names
    assert any(n.startswith("ViT-B-32/code/") for n in names)
    assert any(n.startswith("ViT-B-32/data/") for n in names)

    def forbidden(*args, **kwargs):
        raise AssertionError("the loader must not use TorchScript or torch.load on archives")

    monkeypatch.setattr(torch.jit, "load", forbidden)
    monkeypatch.setattr(torch, "load", forbidden)
    sd = read_torchscript_state_dict(path)
    assert sd["visual.proj"].dtype == torch.float16 and sd["logit_scale"].shape == ()
    assert "visual.transformer.resblocks.1.attn.in_proj_weight" in sd
    loaded = load_visual(path, dtype=torch.float64)
    assert loaded.dtype == torch.float64
    assert_same_state(loaded, half_rounded(tower.state_dict()))


def test_full_size_round_trip_rn50_fp16(tmp_path):
    tower = create_visual("RN50")
    path = tmp_path / "RN50.pt"
    _write("openai", tower, path, half=True)
    loaded = load_visual(path, name="RN50")
    assert loaded.name == "RN50" and loaded.config == tower.config
    expected = half_rounded(tower.state_dict())
    assert_same_state(loaded, expected)
    tower.load_state_dict(expected)
    x = images_for(tower)
    torch.testing.assert_close(loaded(x), tower(x), rtol=0, atol=0)


def test_inferred_published_architectures_from_shapes():
    for name in MODEL_NAMES:
        with torch.device("meta"):
            sd = create_visual(name).state_dict()
        full = {"visual." + k: v for k, v in sd.items()}  # meta tensors: shapes only
        assert visual_from_state_dict(full, device="meta").name == name


def test_loader_rejects_foreign_or_incomplete_state_dicts(tmp_path):
    with pytest.raises(ValueError, match="not a CLIP visual tower"):
        visual_from_state_dict({"fc.weight": torch.zeros(2, 2)})
    sd = tiny("resnet").state_dict()
    del sd["layer2.1.bn2.weight"]
    with pytest.raises(ValueError, match="missing keys.*layer2.1.bn2.weight"):
        visual_from_state_dict(sd)
    sd = tiny("vit").state_dict()
    sd["extra.weight"] = torch.zeros(1)
    with pytest.raises(ValueError, match="unexpected keys.*extra.weight"):
        visual_from_state_dict(sd)
    sd = {k: v for k, v in tiny("resnet").state_dict().items() if "num_batches" not in k}
    assert visual_from_state_dict(sd).config == ModifiedResNet(**TINY_RESNET).config
    bad = tmp_path / "garbage.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot read CLIP weights"):
        load_visual(bad)


# -- the format comes from the contents, errors say what the file is -------------------------


@pytest.mark.parametrize(
    "fmt, name",
    [("open_clip", "code.pt"), ("openai", "code.pt"), ("open_clip", "code"),
     ("visual_only", "constants.pt"), ("torchscript", "code.pt"), ("torchscript", "weights.bin")],
)  # fmt: skip
def test_format_is_read_from_the_contents_never_the_name(fmt, name, tmp_path):
    # torch.save names the archive's top folder after the file: code.pt holds code/data.pkl.
    tower = tiny("resnet")
    path = tmp_path / name
    _write(fmt, tower, path, half=False)
    assert is_torchscript_archive(path) == (fmt == "torchscript")
    loaded = load_visual(path)
    assert loaded.config == tower.config
    assert_same_state(loaded, tower.state_dict())


CLIP_EXPECTED = (
    "expected a CLIP checkpoint \\(OpenAI .pt TorchScript archive or a state dict / open_clip "
    "checkpoint\\)$"
)


def _truncated(tmp_path: Path) -> bytes:
    _write("openai", tiny("resnet"), tmp_path / "whole.pt", half=False)
    raw = (tmp_path / "whole.pt").read_bytes()
    return raw[: len(raw) // 2]


def _flipped_in_data_pkl(tmp_path: Path) -> bytes:
    """A TorchScript archive with one bit flipped inside its data.pkl (the zip CRC fails)."""
    path = tmp_path / "ts.pt"
    _save_torchscript(tiny("resnet"), path, half=False)
    info = zipfile.ZipFile(path).getinfo("ts/data.pkl")
    raw = bytearray(path.read_bytes())
    name_len, extra_len = struct.unpack_from("<HH", raw, info.header_offset + 26)
    start = info.header_offset + 30 + name_len + extra_len  # the member's stored bytes
    raw[start + info.compress_size // 2] ^= 0x01
    return bytes(raw)


BAD_FILES = {
    "empty": (lambda tmp: b"", "the file is empty \\(0 bytes\\)"),
    "text": (lambda tmp: b"version https://git-lfs.github.com/spec/v1\noid sha256:ab\n",
             "the file is text, not a checkpoint \\(it begins 'version https://git-lfs"),
    "html": (lambda tmp: b"<!DOCTYPE html>\n<html><head><title>Error 404</title></head></html>",
             "this looks like an HTML page, not a checkpoint \\(a failed download\\?\\)"),
    "html-lower": (lambda tmp: b"  <html lang=en><body>Access denied</body></html>",
                   "this looks like an HTML page"),
    "binary": (lambda tmp: bytes(range(1, 256)) * 4,
               "it is damaged or not a checkpoint \\(Unsupported operand"),
    "truncated": (_truncated, "it is damaged or not a checkpoint \\(PytorchStreamReader"),
}  # fmt: skip


@pytest.mark.parametrize("kind", list(BAD_FILES))
def test_bad_weights_files_say_what_the_file_is_and_what_was_expected(kind, tmp_path, monkeypatch):
    make, reason = BAD_FILES[kind]
    folder = tmp_path / "cache"
    folder.mkdir()
    path = folder / "RN101.pt"  # e.g. a failed download saved under the published name
    path.write_bytes(make(tmp_path))
    monkeypatch.setenv(WEIGHTS_ENV_VAR, str(folder))
    with pytest.raises(ValueError) as info:
        load_visual(name="RN101")
    msg = str(info.value)
    assert re.match(f"cannot read CLIP weights {re.escape(str(path))}: {reason}.*; {CLIP_EXPECTED}",
                    msg), msg  # fmt: skip
    assert "\n" not in msg
    assert "weights_only" not in msg and "safe_globals" not in msg  # never suggest unsafe loading


def test_damaged_torchscript_archives_are_value_errors(tmp_path):
    path = tmp_path / "RN50.pt"
    path.write_bytes(_flipped_in_data_pkl(tmp_path))
    with pytest.raises(
        ValueError, match="is a damaged zip archive: Bad CRC-32 for file 'ts/data.pkl'"
    ):
        load_visual(path)
    _save_torchscript(tiny("vit"), path, half=False)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) - 40])  # the end of the central directory cut off
    with pytest.raises(ValueError, match="cannot read CLIP weights .*it is damaged"):
        load_visual(path)


# -- security ---------------------------------------------------------------------------------


def _evil_pickle(target: tuple, marker: Path) -> bytes:
    """A pickle that calls ``target(...)`` on load, which would create ``marker``."""
    module, name = target
    command = {
        ("os", "system"): f"touch {marker}",
        ("builtins", "exec"): f"open({str(marker)!r}, 'w').close()",
        ("subprocess", "call"): ["touch", str(marker)],
    }[target]
    args = pickle.dumps((command,), protocol=2)[2:-1]  # the tuple's opcodes, no PROTO/STOP
    return b"\x80\x02c" + f"{module}\n{name}\n".encode() + args + b"R."


EVIL = [("os", "system"), ("builtins", "exec"), ("subprocess", "call")]


@pytest.mark.parametrize("target", EVIL, ids=[".".join(t) for t in EVIL])
def test_crafted_payloads_are_live(target, tmp_path):
    # Sanity check of the refusal tests below: an ordinary unpickler does run the payload.
    marker = tmp_path / "pwned"
    pickle.loads(_evil_pickle(target, marker))
    assert marker.exists()


@pytest.mark.parametrize("target", EVIL, ids=[".".join(t) for t in EVIL])
def test_crafted_torchscript_archive_is_refused(target, tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "RN50.pt"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("RN50/data.pkl", _evil_pickle(target, marker))
        zf.writestr("RN50/constants.pkl", pickle.dumps((), protocol=2))
        zf.writestr("RN50/code/__torch__/model.py", "import os\nos.system('true')\n")
        zf.writestr("RN50/version", "3\n")
    with pytest.raises(UnsafeCheckpointError, match=f"{target[0]}.{target[1]}"):
        load_visual(path)
    assert not marker.exists()


@pytest.mark.parametrize("target", EVIL, ids=[".".join(t) for t in EVIL])
def test_crafted_pickle_file_is_refused(target, tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "weights.pt"
    path.write_bytes(_evil_pickle(target, marker))
    with pytest.raises(UnsafeCheckpointError, match=f"refusing to load.*{target[1]}"):
        load_visual(path)
    # The same payload in torch.save's zip layout.
    buf = io.BytesIO()
    torch.save({"x": torch.zeros(1)}, buf)
    zpath = tmp_path / "zipped.pt"
    with zipfile.ZipFile(io.BytesIO(buf.getvalue())) as src, zipfile.ZipFile(zpath, "w") as dst:
        for item in src.namelist():
            evil = item.endswith("data.pkl")
            dst.writestr(item, _evil_pickle(target, marker) if evil else src.read(item))
    with pytest.raises(UnsafeCheckpointError, match="refusing to load"):
        load_visual(zpath)
    assert not marker.exists()


def test_whole_pickled_module_is_refused_with_advice(tmp_path):
    path = tmp_path / "model.pt"
    torch.save(tiny("resnet"), path)  # torch.save(model), not model.state_dict()
    with pytest.raises(UnsafeCheckpointError, match=r"torch.save\(model.state_dict\(\), path\)"):
        load_visual(path)


# -- finding the weights ----------------------------------------------------------------------


@pytest.fixture
def fake_home(tmp_path, monkeypatch):
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.delenv(WEIGHTS_ENV_VAR, raising=False)
    return home


def test_missing_weights_error_lists_every_place(fake_home, tmp_path, monkeypatch):
    cache = fake_home / ".cache" / "clip"
    with pytest.raises(FileNotFoundError) as info:
        load_visual(name="RN101")
    msg = str(info.value)
    assert str(cache) in msg and WEIGHTS_ENV_VAR in msg and "path=" in msg
    missing = tmp_path / "nowhere" / "RN101.pt"
    monkeypatch.setenv(WEIGHTS_ENV_VAR, str(missing))
    cache.mkdir(parents=True)
    with pytest.raises(FileNotFoundError) as info:
        load_visual(name="RN101")
    msg = str(info.value)
    assert str(missing) in msg and str(cache / "RN101.pt") in msg
    with pytest.raises(FileNotFoundError) as info:
        load_visual()  # any architecture: every published file name is listed
    assert all(f in str(info.value) for f in ("RN50.pt", "ViT-B-32.pt", "ViT-B-16.pt"))
    with pytest.raises(FileNotFoundError, match="path argument"):
        load_visual(tmp_path / "typo.pt")


def test_env_var_and_cache_are_searched(fake_home, tmp_path, monkeypatch):
    tower = tiny("resnet")
    weights = tmp_path / "mine.pt"
    torch.save(tower.state_dict(), weights)
    monkeypatch.setenv(WEIGHTS_ENV_VAR, str(weights))  # a file
    assert resolve_weights_path() == weights
    assert_same_state(load_visual(), tower.state_dict())

    folder = tmp_path / "weights"
    folder.mkdir()
    os.replace(weights, folder / "RN101.pt")
    monkeypatch.setenv(WEIGHTS_ENV_VAR, str(folder))  # a folder of published names
    assert resolve_weights_path() == folder / "RN101.pt"
    with pytest.raises(ValueError, match="holds a ModifiedResNet.*name='RN101'"):
        load_visual(name="RN101")  # the file is not really RN101

    monkeypatch.delenv(WEIGHTS_ENV_VAR)
    cache = fake_home / ".cache" / "clip"
    cache.mkdir(parents=True)
    os.replace(folder / "RN101.pt", cache / "RN101.pt")
    assert resolve_weights_path(name="RN101") == cache / "RN101.pt"
    assert_same_state(load_visual(), tower.state_dict())
    torch.save(tiny("vit").state_dict(), cache / "ViT-B-32.pt")
    with pytest.raises(ValueError, match="several CLIP weight files"):
        load_visual()
    assert load_visual_state_dict(cache / "ViT-B-32.pt").keys() == tiny("vit").state_dict().keys()
    monkeypatch.setenv(WEIGHTS_ENV_VAR, str(tmp_path / "absent"))  # falls back to the cache
    assert resolve_weights_path(name="ViT-B/32") == cache / "ViT-B-32.pt"
    with pytest.raises(ValueError, match="name must be one of"):
        resolve_weights_path(name="RN50x4")


@pytest.mark.parametrize("kind", ["resnet", "vit"])
def test_heads_the_weights_do_not_store_can_be_given(kind, tmp_path):
    # A tower trained with other heads than the published 64 channels per head has the same
    # tensors: loaded by the published rule it computes something else, with heads= it is exact.
    cfg = dict(TINY_RESNET if kind == "resnet" else TINY_VIT)
    cfg["heads"] = cfg["heads"] * 2
    torch.manual_seed(0)
    tower = (ModifiedResNet if kind == "resnet" else VisionTransformer)(**cfg).eval()
    path = tmp_path / "custom.pt"
    torch.save(tower.state_dict(), path)
    x = images_for(tower)
    published = load_visual(path)
    assert published.config["heads"] == cfg["heads"] // 2
    assert not torch.allclose(published(x), tower(x), atol=1e-4)
    given = load_visual(path, heads=cfg["heads"])
    assert given.config == tower.config
    torch.testing.assert_close(given(x), tower(x), rtol=0, atol=0)
    same = visual_from_state_dict(tower.state_dict(), heads=cfg["heads"])
    torch.testing.assert_close(same(x), tower(x), rtol=0, atol=0)
    with pytest.raises(ValueError, match="heads=3 does not divide the attention width"):
        load_visual(path, heads=3)
    for bad in (0, -2, 2.0, True):
        with pytest.raises(ValueError, match="heads must be a positive int or None"):
            visual_from_state_dict(tower.state_dict(), heads=bad)

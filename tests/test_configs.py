"""The one number validator, configs that check every field at construction, and the US
spelling of the atlas's color names (with the old names deprecated, and old files still loading).
"""

from __future__ import annotations

import math
import re
import warnings

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from vecsketch import SketchConfig
from vecsketch._checks import require_bool, require_choice, require_device, require_number
from vecsketch.atlas import AtlasColor, AtlasConfig, LayeredAtlas, fit_atlas
from vecsketch.atlas.config import RENAMED_FIELDS
from vecsketch.checkpoint import load_checkpoint, save_checkpoint
from vecsketch.clip import MODEL_NAMES
from vecsketch.data import synthetic_clip

# ----------------------------------------------------------------------------- require_number

NOT_NUMBERS = st.one_of(
    st.booleans(),
    st.just(np.True_),
    st.text(max_size=5),
    st.none(),
    st.just([1.0]),
    st.just(torch.tensor(1.0)),
)
NOT_FINITE = st.sampled_from([math.nan, math.inf, -math.inf, np.float32("nan"), np.float64("inf")])


@given(NOT_NUMBERS)
def test_require_number_refuses_what_is_not_a_number(value):
    with pytest.raises(TypeError, match=r"^speed must be a number >= 0, got "):
        require_number("speed", value, minimum=0)


@given(NOT_FINITE)
def test_require_number_refuses_nan_and_inf(value):
    with pytest.raises(ValueError, match=r"^speed must be a finite number, got "):
        require_number("speed", value)


@given(st.floats(max_value=0.0, allow_nan=False) | st.integers(max_value=0))
def test_require_number_refuses_values_outside_the_bounds(value):
    with pytest.raises(ValueError, match=r"^w must be a positive number, got "):
        require_number("w", value, minimum=0, exclusive_min=True)
    if value < 0:
        with pytest.raises(ValueError, match=r"^w must be a number >= 0, got "):
            require_number("w", value, minimum=0)


@given(st.floats(min_value=-1e300, max_value=1e300) | st.integers(-(10**30), 10**30))
def test_require_number_returns_a_good_value_unchanged(value):
    out = require_number("x", value)
    assert out == value and type(out) is type(value)
    # NumPy scalars come back as the Python number of the same value
    np_value = (
        np.float64(value)
        if isinstance(value, float)
        else np.int64(max(min(value, 2**62), -(2**62)))
    )
    back = require_number("x", np_value)
    assert back == np_value and type(back) in (float, int)


@pytest.mark.parametrize(
    "kw, value, text",
    [
        (dict(minimum=0, maximum=1), 1.5, "a number in [0, 1]"),
        (dict(minimum=0, maximum=1, exclusive_min=True), 0.0, "a number in (0, 1]"),
        (dict(maximum=2, exclusive_max=True), 2, "a number < 2"),
        (dict(minimum=0, maximum=2**63, exclusive_max=True, integer=True), -1,
         "an int in [0, 2**63)"),
        (dict(minimum=1, integer=True), 0, "a positive int"),
        (dict(minimum=2, integer=True), 1, "an int >= 2"),
        (dict(minimum=0, exclusive_min=True, allow_none=True), -1.0, "a positive number or None"),
    ],
)  # fmt: skip
def test_require_number_says_what_it_expected(kw, value, text):
    with pytest.raises(ValueError) as info:
        require_number("v", value, **kw)
    assert str(info.value) == f"v must be {text}, got {value!r}"


def test_require_number_bounds_and_kinds():
    assert require_number("v", 1, minimum=0, maximum=1) == 1  # bounds are inclusive by default
    assert require_number("v", None, allow_none=True) is None
    assert require_number("v", 10**400, integer=True) == 10**400  # no float overflow on ints
    with pytest.raises(ValueError, match="v must be an int in"):
        require_number("v", 2**63, minimum=0, maximum=2**63, exclusive_max=True, integer=True)
    for not_int in (1.5, 2.0, "3", True, math.nan):
        with pytest.raises(TypeError, match="v must be an int"):
            require_number("v", not_int, integer=True)
    assert type(require_number("v", np.int32(3), integer=True)) is int


@given(st.one_of(st.text(max_size=3), st.integers(), st.none(), st.floats()))
def test_require_bool_takes_only_true_and_false(value):
    with pytest.raises(TypeError, match=r"^flag must be True or False, got "):
        require_bool("flag", value)


def test_require_bool_and_choice_accept_their_values():
    assert require_bool("f", True) is True and require_bool("f", np.False_) is False
    assert require_choice("c", "b", ("a", "b")) == "b"
    with pytest.raises(ValueError, match=r"^c must be 'a', 'b' or 'z', got 'x'$"):
        require_choice("c", "x", ("a", "b", "z"))
    with pytest.raises(TypeError, match=r"^c must be 'a' or 'b', got int 3$"):
        require_choice("c", 3, ("a", "b"))


def test_require_device_refuses_devices_this_machine_lacks(monkeypatch):
    assert require_device("device", "cpu") == "cpu"
    assert require_device("device", torch.device("cpu")) == "cpu"
    for bad in ("gpu9", "meta", ""):
        with pytest.raises(ValueError, match="device must be a torch device string"):
            require_device("device", bad)
    with pytest.raises(TypeError, match="device must be a torch device string"):
        require_device("device", 0)
    # Both CUDA cases, whatever this machine has: torch's answers are replaced.
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match=r"device 'cuda': CUDA is not available here"):
        require_device("device", "cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert require_device("device", "cuda:1") == "cuda:1"
    with pytest.raises(ValueError, match=r"device 'cuda:99': this machine has 2 CUDA device"):
        require_device("device", "cuda:99")


# ----------------------------------------------------------------------------- SketchConfig

SKETCH_REFUSALS = [
    *[("seed", v) for v in (1.5, "abc", math.nan, True, -1, 2**63)],
    *[(flag, v) for flag in ("width_rule", "track_init", "visibility", "frame_wise",
                             "mask_targets", "progress") for v in ("no", "yes", 2, None)],
    ("device", "cuda:99"), ("device", "gpu9"), ("device", 3),
    ("clip_model", "RN99"), ("clip_model", None),
    ("dtype", "float16"), ("init", "random"), ("flow_method", "lk"), ("atlas_preset", "x"),
    ("width", 0.0), ("width", True), ("width", math.inf), ("lr", "1"), ("gamma", math.nan),
    ("lr_final", 0.0), ("lr_final", 1.5), ("reanchor_until", 1.1), ("reanchor_fraction", -0.1),
    ("w_motion", -1e-9), ("w_semantic", math.nan), ("w_region", False),
    ("atlas_seconds", 0), ("visibility_threshold", -1), ("clip_weights", 5),
    ("num_strokes", 0), ("steps", 1.0), ("frames_per_step", True), ("semantic_options", []),
]  # fmt: skip


@pytest.mark.parametrize("field, value", SKETCH_REFUSALS)
def test_sketch_config_refuses_a_bad_field_in_one_line_naming_it(field, value):
    if field == "device" and value == "cuda:99" and torch.cuda.device_count() > 99:
        pytest.skip("this machine has 100 GPUs")
    with pytest.raises((TypeError, ValueError)) as info:
        SketchConfig(**{field: value})
    text = str(info.value)
    assert text.startswith(field) and "\n" not in text, text


def test_sketch_config_messages_say_what_was_expected():
    cases = {
        "seed": (1.5, "seed must be an int in [0, 2**63), got float 1.5"),
        "track_init": ("no", "track_init must be True or False, got str 'no'"),
        "clip_model": ("RN99", f"clip_model must be {', '.join(map(repr, MODEL_NAMES[:-1]))} or "
                               f"{MODEL_NAMES[-1]!r}, got 'RN99'"),
    }  # fmt: skip
    for field, (value, message) in cases.items():
        with pytest.raises((TypeError, ValueError)) as info:
            SketchConfig(**{field: value})
        assert str(info.value) == message


def test_sketch_config_refuses_cuda_without_it(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match=r"^device 'cuda': CUDA is not available here"):
        SketchConfig(device="cuda")
    with pytest.raises(ValueError, match="device 'cuda'"):
        SketchConfig().replace(device="cuda")  # replace checks too


def test_sketch_config_accepts_every_model_name_and_numpy_values():
    for name in MODEL_NAMES:
        assert SketchConfig(clip_model=name).clip_model == name
    cfg = SketchConfig(
        seed=np.int64(7), width=np.float32(2.5), progress=np.True_, steps=np.int64(3)
    )
    assert (cfg.seed, cfg.width, cfg.progress, cfg.steps) == (7, 2.5, True, 3)
    assert all(
        type(v) in (int, float, bool) for v in (cfg.seed, cfg.width, cfg.progress, cfg.steps)
    )
    assert SketchConfig(seed=2**63 - 1).seed == 2**63 - 1


def test_sketch_config_from_dict_reads_saved_configs(monkeypatch):
    cfg = SketchConfig(num_strokes=5, seed=4, progress=False)
    saved = cfg.to_dict()
    assert SketchConfig.from_dict(saved) == cfg
    older = {k: v for k, v in saved.items() if k not in ("visibility", "reanchor_every")}
    assert SketchConfig.from_dict(older) == cfg  # fields it lacks take their defaults
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    on_gpu = dict(saved, device="cuda")
    with pytest.raises(ValueError, match=r"CUDA is not available.*from_dict\(d, device='cpu'\)"):
        SketchConfig.from_dict(on_gpu)
    assert SketchConfig.from_dict(on_gpu, device="cpu") == cfg
    with pytest.raises(ValueError, match="unknown SketchConfig fields"):
        SketchConfig.from_dict(saved, strokes=3)


# ----------------------------------------------------------------------------- AtlasConfig

ATLAS_REFUSALS = [
    ("seed", 1.5), ("seed", True), ("seed", -1), ("seed", "0"), ("seed", math.nan),
    ("detach_alpha_weights", "no"), ("detach_alpha_weights", 1),
    ("rgb_weight", True), ("rgb_weight", math.nan), ("flow_weight", -1.0), ("lr_alpha", math.inf),
    ("lr_color", "1e-2"), ("pretrain_lr", -1), ("lr_final", 0), ("uv_scale", 1.5),
    ("foreground_fraction", math.nan), ("max_seconds", 0), ("max_seconds", True),
    ("global_rigidity_offset", 0), ("flow_threshold", -1),
    ("steps", 0), ("steps", 10.0), ("samples", 3), ("mapping_hidden", True),
    ("alpha_grid_finest", 0), ("color_grid_levels", "6"), ("pretrain_steps", -1),
    ("color_skips", (4, -1)), ("color_skips", "47"), ("color_kind", "hash"),
    ("mapping_kind", None), ("affine_init", "zero"), ("flow_method", "lk"), ("preset", "fast"),
]  # fmt: skip


@pytest.mark.parametrize("field, value", ATLAS_REFUSALS)
def test_atlas_config_refuses_a_bad_field_in_one_line_naming_it(field, value):
    with pytest.raises((TypeError, ValueError)) as info:
        AtlasConfig(**{field: value})
    text = str(info.value)
    assert text.startswith(field) and "\n" not in text, text


def test_atlas_config_keeps_good_values():
    cfg = AtlasConfig(seed=np.int64(5), color_skips=[1, 2], max_seconds=3, lr_final=1)
    assert cfg.seed == 5 and type(cfg.seed) is int and cfg.color_skips == (1, 2)
    assert AtlasConfig.from_dict(cfg.to_dict()) == cfg
    nla = AtlasConfig.nla()
    assert nla.color_kind == "mlp" and nla.lr_color == 1e-4 and nla.lr_final == 1.0


# ----------------------------------------------------------------------------- old names


def _caught(fn):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = fn()
    return out, [w for w in caught if issubclass(w.category, DeprecationWarning)]


@pytest.mark.parametrize("old, new", sorted(RENAMED_FIELDS.items()))
def test_deprecated_atlas_config_names_warn_with_the_new_name_and_mean_the_same(old, new):
    value = AtlasConfig.nla().to_dict()[new]
    value = tuple(value) if isinstance(value, list) else value
    cfg, caught = _caught(lambda: AtlasConfig(**{old: value}))
    assert getattr(cfg, new) == value and len(caught) == 1
    assert new in str(caught[0].message) and old in str(caught[0].message)
    assert caught[0].filename == __file__  # points at the caller's line
    read, caught = _caught(lambda: getattr(cfg, old))
    assert read == value and len(caught) == 1 and new in str(caught[0].message)
    again, caught = _caught(lambda: AtlasConfig().replace(**{old: value}))
    assert again == cfg and len(caught) == 1
    preset, caught = _caught(lambda: AtlasConfig.nla(**{old: value}))
    assert getattr(preset, new) == value and len(caught) == 1
    assert old not in cfg.to_dict() and new in cfg.to_dict()


def test_deprecated_attribute_assignment_and_conflicts():
    cfg = AtlasConfig()
    _, caught = _caught(lambda: setattr(cfg, "lr_colour", 0.5))
    assert cfg.lr_color == 0.5 and len(caught) == 1
    with pytest.raises(TypeError, match="give lr_color or its deprecated name lr_colour"):
        _caught(lambda: AtlasConfig(lr_colour=1.0, lr_color=1.0))
    with pytest.raises(ValueError, match="lr_color must be a number >= 0"):  # checked as well
        _caught(lambda: AtlasConfig(lr_colour=-1.0))


def test_deprecated_atlas_color_names():
    atlas = LayeredAtlas(AtlasConfig.default(color_grid_finest=16, color_grid_levels=2), 8, 8, 2)
    net, caught = _caught(lambda: atlas.colour)
    assert (
        net is atlas.color
        and isinstance(net, AtlasColor)
        and "LayeredAtlas.color" in str(caught[0].message)
    )
    uv = torch.rand(5, 2) * 2 - 1
    rgb, caught = _caught(lambda: atlas.atlas_colour(uv, "background"))
    assert torch.equal(rgb, atlas.atlas_color(uv, "background")) and len(caught) == 1
    counts = atlas.num_parameters()
    old, caught = _caught(lambda: counts["colour"])
    assert old == counts["color"] > 0 and len(caught) == 1
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total")

    import vecsketch.atlas.color as color_module

    def old_module_names():
        from vecsketch.atlas.colour import COLOUR_KINDS
        from vecsketch.atlas.colour import AtlasColor as Old

        return COLOUR_KINDS, Old

    (kinds, cls), caught = _caught(old_module_names)
    assert kinds == color_module.COLOR_KINDS and cls is AtlasColor and len(caught) == 2
    assert all("vecsketch.atlas.color" in str(w.message) for w in caught)


def _old_format(state: dict) -> dict:
    """An atlas state as versions before the US spelling wrote it."""
    model = {re.sub(r"^color\.", "colour.", k): v for k, v in state["model"].items()}
    config = {next((o for o, n in RENAMED_FIELDS.items() if n == k), k): v
              for k, v in state["config"].items()}  # fmt: skip
    assert any(k.startswith("colour.") for k in model) and "lr_colour" in config
    return dict(state, model=model, config=config)


def test_an_atlas_saved_with_the_old_names_loads_to_the_same_atlas(tmp_path):
    cfg = AtlasConfig.default(color_grid_finest=16, color_grid_levels=2, alpha_grid_finest=8)
    atlas = LayeredAtlas(cfg, 12, 16, 3).double()
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():  # non-trivial weights (grids start at zero)
        for p in atlas.parameters():
            p.add_(torch.randn(p.shape, generator=g, dtype=p.dtype) * 0.05)
    save_checkpoint(tmp_path / "old.pt", _old_format(atlas.state()))
    old, caught = _caught(lambda: LayeredAtlas.load(tmp_path / "old.pt"))
    assert not caught  # the file, not the caller, has the old names: nothing to warn about
    assert old.config == cfg
    for k, v in atlas.state_dict().items():
        assert torch.equal(old.state_dict()[k], v), k
    for t in range(3):
        assert torch.equal(old.reconstruct(t), atlas.reconstruct(t))


def test_a_training_checkpoint_with_the_old_names_resumes_bit_for_bit(tmp_path):
    clip = synthetic_clip(frames=3, size=16, seed=2)
    cfg = AtlasConfig.default(samples=64, color_grid_finest=16, color_grid_levels=2,
                              alpha_grid_finest=8, mapping_grid_finest=8, mapping_grid_levels=2,
                              pretrain_steps=2, checkpoint_every=3)  # fmt: skip
    new_dir, old_dir = tmp_path / "new", tmp_path / "old"
    fit_atlas(clip, cfg, steps=3, progress=False, checkpoint_dir=new_dir)
    fit_atlas(clip, cfg, steps=3, progress=False, checkpoint_dir=old_dir)
    path = old_dir / "atlas_train.pt"
    state = load_checkpoint(path)
    save_checkpoint(path, dict(state, atlas=_old_format(state["atlas"])))
    a = fit_atlas(clip, cfg, steps=6, progress=False, checkpoint_dir=new_dir, resume=True)
    b, caught = _caught(
        lambda: fit_atlas(clip, cfg, steps=6, progress=False, checkpoint_dir=old_dir, resume=True)
    )
    assert not caught and a.info["steps"] == b.info["steps"] == 6
    for k, v in a.state_dict().items():
        assert torch.equal(b.state_dict()[k], v), k

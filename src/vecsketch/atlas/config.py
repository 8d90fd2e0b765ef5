"""Training and architecture settings of a layered neural atlas, with two presets.

- :meth:`AtlasConfig.default`: multiresolution grids and a per-frame affine mapping, sized to
  train on 2 CPU cores in minutes.
- :meth:`AtlasConfig.nla`: the published Layered Neural Atlases architecture (MLPs; M_f 6x256,
  M_b 4x256, alpha 8x256 with 5 PE frequencies, atlas 8x256 with 10 PE frequencies and skips,
  about 1.22M parameters) and loss weights; meant for a GPU (hours per video).

Loss weights are in NLA's units (the RGB term weighs 5000); see ``docs/atlas.md`` for the
formula of every term.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from vecsketch._checks import (
    describe,
    require_bool,
    require_choice,
    require_number,
    require_positive_int,
)

PRESETS = ("default", "nla")
KINDS = ("grid", "mlp")
#: Fields renamed to US spelling: old name -> new name. The old names still work (keyword,
#: attribute, :meth:`AtlasConfig.replace`) with a DeprecationWarning naming the new one, and
#: :meth:`AtlasConfig.from_dict` reads files saved with them.
RENAMED_FIELDS = {
    "colour_kind": "color_kind",
    "colour_layers": "color_layers",
    "colour_hidden": "color_hidden",
    "colour_pe_frequencies": "color_pe_frequencies",
    "colour_skips": "color_skips",
    "colour_grid_coarsest": "color_grid_coarsest",
    "colour_grid_finest": "color_grid_finest",
    "colour_grid_levels": "color_grid_levels",
    "lr_colour": "lr_color",
}


@dataclass
class AtlasConfig:
    """All settings of :func:`vecsketch.atlas.fit_atlas` (a plain, serialisable dataclass).

    Every field is checked at construction (also by :meth:`replace` and :meth:`from_dict`); a
    wrong type raises a ``TypeError``, a value out of range a ``ValueError``, naming the field:

    - choices: ``preset`` "default" | "nla" | "custom"; ``mapping_kind``, ``alpha_kind``,
      ``color_kind`` "grid" | "mlp"; ``affine_init`` "flow" | "identity"; ``flow_method``
      "dis" | "farneback".
    - ints >= 1: ``steps``, ``checkpoint_every``, every ``*_layers``, ``*_hidden``,
      ``*_grid_coarsest``, ``*_grid_levels``, ``mapping_grid_finest``; ``samples`` >= 4 (one
      2x2 patch); ints >= 1 or None: ``mapping_time_nodes``, ``alpha_time_nodes``,
      ``alpha_grid_finest``, ``color_grid_finest``.
    - ints >= 0: ``alpha_pe_frequencies``, ``color_pe_frequencies``, ``pretrain_steps``,
      ``global_rigidity_steps``, ``bootstrap_steps``; ``color_skips`` a sequence of them
      (stored as a tuple).
    - ``seed``: an int in [0, 2**63).
    - numbers (ints or finite floats, never bool): ``uv_scale`` in (0, 1];
      ``foreground_fraction`` in [0, 1]; ``lr_final`` in (0, 1]; ``lr_mapping``,
      ``lr_affine``, ``lr_alpha``, ``lr_color``, ``pretrain_lr`` and every ``*_weight`` >= 0;
      ``global_rigidity_offset`` and ``flow_threshold`` > 0; ``max_seconds`` > 0 or None.
    - ``detach_alpha_weights``: True or False.

    The fields once spelled ``colour_*`` / ``lr_colour`` (:data:`RENAMED_FIELDS`) are
    ``color_*`` / ``lr_color``; the old names still work, with a DeprecationWarning.
    """

    preset: str = "default"

    # --- architecture -------------------------------------------------------------------
    uv_scale: float = 0.8  # the mappings start as uv = uv_scale * (x_n, y_n)
    mapping_kind: str = "grid"  # "grid" (affine per frame + grid residual) or "mlp"
    mapping_fg_layers: int = 6  # mlp only
    mapping_bg_layers: int = 4  # mlp only
    mapping_hidden: int = 256  # mlp only
    mapping_grid_coarsest: int = 4  # grid residual: cells along the long side, coarsest level
    mapping_grid_finest: int = 32
    mapping_grid_levels: int = 3
    mapping_time_nodes: int | None = None  # None: one node per frame
    affine_init: str = "flow"  # grid mappings: per-frame affine from optical flow, or "identity"
    alpha_kind: str = "grid"
    alpha_layers: int = 8  # mlp only
    alpha_hidden: int = 256  # mlp only
    alpha_pe_frequencies: int = 5  # mlp only
    alpha_grid_coarsest: int = 8
    alpha_grid_finest: int | None = None  # None: auto, about 2 px cells (at most 256)
    alpha_grid_levels: int = 4
    alpha_time_nodes: int | None = None
    color_kind: str = "grid"
    color_layers: int = 8  # mlp only
    color_hidden: int = 256  # mlp only
    color_pe_frequencies: int = 10  # mlp only
    color_skips: tuple[int, ...] = (4, 7)  # mlp only
    color_grid_coarsest: int = 16  # cells across the atlas domain [-1, 1]
    color_grid_finest: int | None = None  # None: auto, 1.7-3.4 texels per pixel
    color_grid_levels: int = 6

    # --- optimisation -------------------------------------------------------------------
    steps: int = 6000
    max_seconds: float | None = None
    samples: int = 8192  # pixels per step, drawn as 2x2 patches (samples / 4 patches)
    foreground_fraction: float = 0.5  # share of patches drawn inside the masks (when given)
    lr_mapping: float = 2e-4
    lr_affine: float = 5e-3
    lr_alpha: float = 2e-2
    lr_color: float = 1e-2
    lr_final: float = 0.1  # learning rates decay exponentially to this fraction
    pretrain_steps: int = 100
    pretrain_lr: float = 1e-3
    seed: int = 0
    checkpoint_every: int = 500

    # --- losses (NLA units) -------------------------------------------------------------
    rgb_weight: float = 5000.0
    gradient_weight: float = 1000.0
    sparsity_weight: float = 1000.0
    rigidity_weight: float = 1.0
    global_rigidity_fg_weight: float = 5.0
    global_rigidity_bg_weight: float = 50.0
    global_rigidity_offset: float = 0.125  # finite-difference step, fraction of the long side
    global_rigidity_steps: int = 3000
    flow_weight: float = 0.5
    residual_weight: float = 1.0  # grid mappings: mean squared residual displacement (px^2)
    alpha_flow_weight: float = 49.0
    bootstrap_weight: float = 2000.0
    bootstrap_steps: int = 2000
    detach_alpha_weights: bool = True  # alpha as a constant weight in the flow/sparsity terms
    flow_method: str = "dis"
    flow_threshold: float = 1.0

    # ------------------------------------------------------------------------------------
    def __post_init__(self) -> None:
        require_choice("preset", self.preset, PRESETS + ("custom",))
        require_choice("affine_init", self.affine_init, ("flow", "identity"))
        for name in ("mapping_kind", "alpha_kind", "color_kind"):
            require_choice(name, getattr(self, name), KINDS)
        require_choice("flow_method", self.flow_method, ("dis", "farneback"))
        for name in _POSITIVE_INTS:
            setattr(self, name, require_number(name, getattr(self, name), minimum=1,
                                               integer=True))  # fmt: skip
        for name in _POSITIVE_INTS_OR_NONE:
            setattr(self, name, require_number(name, getattr(self, name), minimum=1,
                                               integer=True, allow_none=True))  # fmt: skip
        for name in _COUNTS:
            setattr(self, name, require_number(name, getattr(self, name), minimum=0,
                                               integer=True))  # fmt: skip
        if self.samples < 4:
            raise ValueError(f"samples must be >= 4 (one 2x2 patch), got {self.samples}")
        skips = self.color_skips
        if isinstance(skips, (str, bytes)) or not hasattr(skips, "__iter__"):
            raise TypeError(f"color_skips must be a sequence of ints >= 0, got {describe(skips)}")
        self.color_skips = tuple(
            require_positive_int(f"color_skips[{i}]", v, minimum=0) for i, v in enumerate(skips)
        )
        self.seed = int(require_number("seed", self.seed, minimum=0, maximum=2**63,
                                       exclusive_max=True, integer=True))  # fmt: skip
        for f in fields(self):
            if f.name.endswith("_weight") or f.name in _RATES:
                setattr(self, f.name, require_number(f.name, getattr(self, f.name), minimum=0))
        for name in ("global_rigidity_offset", "flow_threshold"):
            setattr(self, name, require_number(name, getattr(self, name), minimum=0,
                                               exclusive_min=True))  # fmt: skip
        self.uv_scale = require_number("uv_scale", self.uv_scale, minimum=0, maximum=1,
                                       exclusive_min=True)  # fmt: skip
        self.lr_final = require_number("lr_final", self.lr_final, minimum=0, maximum=1,
                                       exclusive_min=True)  # fmt: skip
        self.foreground_fraction = require_number(
            "foreground_fraction", self.foreground_fraction, minimum=0, maximum=1
        )
        self.max_seconds = require_number(
            "max_seconds", self.max_seconds, minimum=0, exclusive_min=True, allow_none=True
        )
        self.detach_alpha_weights = require_bool("detach_alpha_weights", self.detach_alpha_weights)

    @classmethod
    def default(cls, **overrides: Any) -> AtlasConfig:
        """The CPU preset: grids + per-frame affine mappings (minutes on 2 cores)."""
        return cls(preset="default", **overrides)

    @classmethod
    def nla(cls, **overrides: Any) -> AtlasConfig:
        """NLA's published architecture and loss weights (MLPs, lr 1e-4, 10,000 samples)."""
        base: dict[str, Any] = dict(
            preset="nla",
            mapping_kind="mlp",
            alpha_kind="mlp",
            color_kind="mlp",
            steps=300_000,
            samples=10_000,
            foreground_fraction=0.0,
            lr_mapping=1e-4,
            lr_affine=1e-4,
            lr_alpha=1e-4,
            lr_color=1e-4,
            lr_final=1.0,
            pretrain_steps=100,
            pretrain_lr=1e-4,
            global_rigidity_offset=100 / 768,  # NLA: 100 px at 768 px wide
            global_rigidity_steps=5000,
            bootstrap_steps=10_000,
            detach_alpha_weights=False,
            residual_weight=0.0,
            flow_weight=5.0,
        )
        base.update(_new_names(overrides, stacklevel=4))
        return cls(**base)

    @classmethod
    def from_preset(cls, preset: str, **overrides: Any) -> AtlasConfig:
        if preset == "default":
            return cls.default(**overrides)
        if preset == "nla":
            return cls.nla(**overrides)
        raise ValueError(f"preset must be one of {PRESETS}, got {preset!r}")

    def replace(self, **changes: Any) -> AtlasConfig:
        """A copy with ``changes`` (old field names are accepted with a DeprecationWarning)."""
        return replace(self, **_new_names(changes, stacklevel=4))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["color_skips"] = list(self.color_skips)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> AtlasConfig:
        """The config of :meth:`to_dict`, checked. Reads files written before the US spelling:
        their ``colour_*`` / ``lr_colour`` keys are taken as the ``color_*`` fields (without a
        warning: the file, not the caller's code, has the old names)."""
        if not isinstance(d, Mapping):
            raise TypeError(f"d must be a mapping of AtlasConfig fields, got {describe(d)}")
        values: dict[str, Any] = {}
        for k, v in d.items():
            new = RENAMED_FIELDS.get(k, k)
            if new in values:
                raise ValueError(f"the AtlasConfig fields {k!r} and {new!r} are both given")
            values[new] = v
        known = {f.name for f in fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown AtlasConfig fields: {sorted(unknown)}")
        return cls(**values)


_POSITIVE_INTS = (
    "steps", "checkpoint_every", "samples", "mapping_fg_layers", "mapping_bg_layers",
    "mapping_hidden", "mapping_grid_coarsest", "mapping_grid_finest", "mapping_grid_levels",
    "alpha_layers", "alpha_hidden", "alpha_grid_coarsest", "alpha_grid_levels", "color_layers",
    "color_hidden", "color_grid_coarsest", "color_grid_levels",
)  # fmt: skip
_POSITIVE_INTS_OR_NONE = (
    "mapping_time_nodes", "alpha_time_nodes", "alpha_grid_finest", "color_grid_finest",
)  # fmt: skip
_COUNTS = (
    "alpha_pe_frequencies", "color_pe_frequencies", "pretrain_steps", "global_rigidity_steps",
    "bootstrap_steps",
)  # fmt: skip
_RATES = ("lr_mapping", "lr_affine", "lr_alpha", "lr_color", "pretrain_lr")


def _warn_renamed(old: str, stacklevel: int) -> None:
    new = RENAMED_FIELDS[old]
    warnings.warn(
        f"AtlasConfig.{old} is deprecated; use AtlasConfig.{new} (US spelling)",
        DeprecationWarning,
        stacklevel=stacklevel,
    )


def _new_names(kwargs: dict[str, Any], stacklevel: int) -> dict[str, Any]:
    """``kwargs`` with the deprecated field names replaced by the new ones (warning once each;
    ``stacklevel`` as warnings.warn counts it from :func:`_warn_renamed`: 4 is the caller of
    the method that calls this)."""
    out = dict(kwargs)
    for old, new in RENAMED_FIELDS.items():
        if old in out:
            _warn_renamed(old, stacklevel)
            if new in out:
                raise TypeError(f"give {new} or its deprecated name {old}, not both")
            out[new] = out.pop(old)
    return out


def _accept_old_names(init: Any) -> Any:
    @functools.wraps(init)
    def __init__(self: AtlasConfig, *args: Any, **kwargs: Any) -> None:
        init(self, *args, **_new_names(kwargs, stacklevel=4))

    return __init__


def _renamed_property(old: str) -> property:
    new = RENAMED_FIELDS[old]

    def get(self: AtlasConfig) -> Any:
        _warn_renamed(old, 3)
        return getattr(self, new)

    def set_(self: AtlasConfig, value: Any) -> None:
        _warn_renamed(old, 3)
        setattr(self, new, value)

    return property(get, set_, doc=f"Deprecated name of :attr:`{new}`.")


AtlasConfig.__init__ = _accept_old_names(AtlasConfig.__init__)  # type: ignore[method-assign]
for _old in RENAMED_FIELDS:
    setattr(AtlasConfig, _old, _renamed_property(_old))
del _old

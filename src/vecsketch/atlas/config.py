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

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

PRESETS = ("default", "nla")


@dataclass
class AtlasConfig:
    """All settings of :func:`vecsketch.atlas.fit_atlas` (a plain, serialisable dataclass)."""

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
    colour_kind: str = "grid"
    colour_layers: int = 8  # mlp only
    colour_hidden: int = 256  # mlp only
    colour_pe_frequencies: int = 10  # mlp only
    colour_skips: tuple[int, ...] = (4, 7)  # mlp only
    colour_grid_coarsest: int = 16  # cells across the atlas domain [-1, 1]
    colour_grid_finest: int | None = None  # None: auto, 1.7-3.4 texels per pixel
    colour_grid_levels: int = 6

    # --- optimisation -------------------------------------------------------------------
    steps: int = 6000
    max_seconds: float | None = None
    samples: int = 8192  # pixels per step, drawn as 2x2 patches (samples / 4 patches)
    foreground_fraction: float = 0.5  # share of patches drawn inside the masks (when given)
    lr_mapping: float = 2e-4
    lr_affine: float = 5e-3
    lr_alpha: float = 2e-2
    lr_colour: float = 1e-2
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
        if self.preset not in PRESETS + ("custom",):
            raise ValueError(f"preset must be one of {PRESETS} (or 'custom'), got {self.preset!r}")
        if self.affine_init not in ("flow", "identity"):
            raise ValueError(f"affine_init must be 'flow' or 'identity', got {self.affine_init!r}")
        for name in ("mapping_kind", "alpha_kind", "colour_kind"):
            if getattr(self, name) not in ("grid", "mlp"):
                raise ValueError(f"{name} must be 'grid' or 'mlp', got {getattr(self, name)!r}")
        if isinstance(self.colour_skips, list):
            self.colour_skips = tuple(self.colour_skips)
        positive = ("steps", "samples", "checkpoint_every")
        for name in positive:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if self.samples < 4:
            raise ValueError(f"samples must be >= 4 (one 2x2 patch), got {self.samples}")
        for f in fields(self):
            if f.name.endswith("_weight") or f.name.startswith("lr"):
                v = getattr(self, f.name)
                if not isinstance(v, (int, float)) or v < 0:
                    raise ValueError(f"{f.name} must be a number >= 0, got {v!r}")
        if not 0 <= self.foreground_fraction <= 1:
            raise ValueError(
                f"foreground_fraction must be in [0, 1], got {self.foreground_fraction}"
            )
        if self.max_seconds is not None and not self.max_seconds > 0:
            raise ValueError(f"max_seconds must be > 0 or None, got {self.max_seconds!r}")
        if not 0 < self.uv_scale <= 1:
            raise ValueError(f"uv_scale must be in (0, 1], got {self.uv_scale}")

    @classmethod
    def default(cls, **overrides: Any) -> AtlasConfig:
        """The CPU preset: grids + per-frame affine mappings (minutes on 2 cores)."""
        return cls(preset="default", **overrides)

    @classmethod
    def nla(cls, **overrides: Any) -> AtlasConfig:
        """NLA's published architecture and loss weights (MLPs, lr 1e-4, 10,000 samples)."""
        base = dict(
            preset="nla",
            mapping_kind="mlp",
            alpha_kind="mlp",
            colour_kind="mlp",
            steps=300_000,
            samples=10_000,
            foreground_fraction=0.0,
            lr_mapping=1e-4,
            lr_affine=1e-4,
            lr_alpha=1e-4,
            lr_colour=1e-4,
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
        base.update(overrides)
        return cls(**base)

    @classmethod
    def from_preset(cls, preset: str, **overrides: Any) -> AtlasConfig:
        if preset == "default":
            return cls.default(**overrides)
        if preset == "nla":
            return cls.nla(**overrides)
        raise ValueError(f"preset must be one of {PRESETS}, got {preset!r}")

    def replace(self, **changes: Any) -> AtlasConfig:
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["colour_skips"] = list(self.colour_skips)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> AtlasConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown AtlasConfig fields: {sorted(unknown)}")
        return cls(**d)

"""The layered neural atlas: two mappings, an alpha network and the atlas colors.

For a video point p = (x, y, t) the reconstruction is

    C(p) = alpha(p) A(M_f(p), fg) + (1 - alpha(p)) A(M_b(p), bg),

where M_f / M_b map p to the foreground / background atlas, A gives the atlas color and alpha is
the foreground opacity. Coordinates are normalised as documented in
:mod:`vecsketch.atlas.coords`; the public methods take pixels of the training clip.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from vecsketch._checks import describe, require_finite, require_float, require_tensor
from vecsketch.atlas.alpha import AlphaNetwork
from vecsketch.atlas.color import BACKGROUND, FOREGROUND, AtlasColor
from vecsketch.atlas.config import AtlasConfig
from vecsketch.atlas.coords import Normalizer
from vecsketch.atlas.export import export_atlas
from vecsketch.atlas.mapping import AtlasMapping
from vecsketch.atlas.metrics import mask_iou as _mask_iou
from vecsketch.atlas.metrics import psnr as _psnr
from vecsketch.checkpoint import load_checkpoint, save_checkpoint
from vecsketch.imaging import pixel_centres
from vecsketch.video import Clip

# Frame indices: a python number (broadcast) or a tensor broadcastable to the points.
TimeLike = int | float | torch.Tensor

FORMAT = "vecsketch.atlas/1"
_CHUNK = 65536  # points per forward pass when rendering whole frames


def resolved_grid_sizes(config: AtlasConfig, height: int, width: int) -> tuple[int, int]:
    """Finest alpha and color grid sizes (cells), filling in the automatic (None) ones.

    Alpha: about 2 px cells along the long side L (at most 256 cells); a logit that is linear in
    a cell still places the edge with sub-cell precision. Color: the power of two nearest to
    3 L cells across the atlas domain (at most 1024), i.e. 1.7-3.4 texels per frame pixel at the
    initial scale; a texture finer than the frames measurably sharpens the correspondence.
    """
    long_side = max(height, width)
    alpha = config.alpha_grid_finest or min(256, math.ceil(long_side / 2))
    color = config.color_grid_finest or min(1024, 2 ** round(math.log2(3 * long_side)))
    return int(alpha), int(color)


def upgrade_state_dict(state_dict: Mapping[str, Any]) -> dict[str, Any]:
    """A :class:`LayeredAtlas` state_dict with the keys of older versions renamed: the color
    network was ``colour`` (``colour.textures.0...`` -> ``color.textures.0...``)."""
    out = {}
    for k, v in state_dict.items():
        new = "color." + k[len("colour.") :] if k.startswith("colour.") else k
        if new in out:
            raise ValueError(f"the atlas weights hold both {k!r} and {new!r}")
        out[new] = v
    return out


class _Counts(dict):
    """The dict of :meth:`LayeredAtlas.num_parameters`: its old key ``"colour"`` still reads."""

    def __missing__(self, key: str) -> int:
        if key == "colour":
            warnings.warn(
                "num_parameters()['colour'] is deprecated; use num_parameters()['color']",
                DeprecationWarning,
                2,
            )
            return self["color"]
        raise KeyError(key)


class LayeredAtlas(nn.Module):
    """A layered neural atlas of an H x W x T clip.

    Build it with :func:`vecsketch.atlas.fit_atlas` (training) or :meth:`load`. Submodules:
    ``mapping_fg`` (M_f) and ``mapping_bg`` (M_b) (:class:`AtlasMapping`), ``alpha_net``
    (:class:`AlphaNetwork`) and ``color`` (:class:`AtlasColor`; ``colour`` is its deprecated
    name).

    Atlases saved before the US spelling (weights under ``colour.``) load as they are.
    """

    def __init__(self, config: AtlasConfig, height: int, width: int, num_frames: int) -> None:
        super().__init__()
        self.config = config
        self.norm = Normalizer(height, width, num_frames, config.uv_scale)
        c = config
        grid: dict[str, Any] = dict(
            grid_coarsest=c.mapping_grid_coarsest,
            grid_finest=c.mapping_grid_finest,
            grid_levels=c.mapping_grid_levels,
            time_nodes=c.mapping_time_nodes,
        )
        self.mapping_fg = AtlasMapping(
            self.norm,
            kind=c.mapping_kind,
            hidden=c.mapping_hidden,
            layers=c.mapping_fg_layers,
            **grid,
        )
        self.mapping_bg = AtlasMapping(
            self.norm,
            kind=c.mapping_kind,
            hidden=c.mapping_hidden,
            layers=c.mapping_bg_layers,
            **grid,
        )
        alpha_finest, color_finest = resolved_grid_sizes(c, height, width)
        self.alpha_net = AlphaNetwork(
            self.norm,
            kind=c.alpha_kind,
            hidden=c.alpha_hidden,
            layers=c.alpha_layers,
            pe_frequencies=c.alpha_pe_frequencies,
            grid_coarsest=c.alpha_grid_coarsest,
            grid_finest=alpha_finest,
            grid_levels=c.alpha_grid_levels,
            time_nodes=c.alpha_time_nodes,
        )
        self.color = AtlasColor(
            kind=c.color_kind,
            hidden=c.color_hidden,
            layers=c.color_layers,
            pe_frequencies=c.color_pe_frequencies,
            skips=c.color_skips,
            grid_coarsest=c.color_grid_coarsest,
            grid_finest=color_finest,
            grid_levels=c.color_grid_levels,
        )
        self.info: dict[str, Any] = {}  # training record filled by fit_atlas

    # ------------------------------------------------------------------ sizes
    @property
    def height(self) -> int:
        return self.norm.height

    @property
    def width(self) -> int:
        return self.norm.width

    @property
    def num_frames(self) -> int:
        return self.norm.num_frames

    def num_parameters(self) -> dict[str, int]:
        """Parameter count per part (``mapping_fg``, ``mapping_bg``, ``alpha``, ``color``) and in
        total (``total``); ``["colour"]`` still reads the color part, with a DeprecationWarning."""
        parts = {
            "mapping_fg": self.mapping_fg,
            "mapping_bg": self.mapping_bg,
            "alpha": self.alpha_net,
            "color": self.color,
        }
        out = _Counts({k: sum(p.numel() for p in m.parameters()) for k, m in parts.items()})
        out["total"] = sum(out.values())
        return out

    def load_state_dict(
        self, state_dict: Mapping[str, Any], strict: bool = True, assign: bool = False
    ):
        """:meth:`torch.nn.Module.load_state_dict`, also for weights saved before the color
        network was renamed (keys ``colour.*`` are read as ``color.*``; the numbers are the
        same)."""
        return super().load_state_dict(upgrade_state_dict(state_dict), strict=strict, assign=assign)

    def _param(self) -> torch.Tensor:
        return next(self.parameters())

    # ------------------------------------------------------------------ inputs
    def _points(self, xy: torch.Tensor, t: TimeLike) -> tuple[torch.Tensor, tuple[int, ...]]:
        """Validate pixel xy (..., 2) and frame t (..., scalar or tensor) -> xyt_n (N, 3)."""
        require_float("xy", require_tensor("xy", xy))
        if xy.dim() < 1 or xy.shape[-1] != 2:
            raise ValueError(f"xy must have shape (..., 2) (pixel x, y), got {describe(xy)}")
        p = self._param()
        if xy.device != p.device:
            raise ValueError(
                f"xy is on {xy.device} but the atlas is on {p.device}; move one of them "
                "(vecsketch never moves tensors behind your back)"
            )
        require_finite("xy", xy.detach())
        lead = tuple(xy.shape[:-1])
        if isinstance(t, torch.Tensor):
            if t.device != xy.device:
                raise ValueError(f"t is on {t.device} but xy is on {xy.device}")
            if t.dtype == torch.bool or t.is_complex():
                raise TypeError(f"t must hold frame indices (int or float), got dtype {t.dtype}")
            try:
                tt = torch.broadcast_to(t, lead)
            except RuntimeError as exc:
                raise ValueError(
                    f"t of shape {tuple(t.shape)} does not broadcast to xy's leading shape {lead}"
                ) from exc
        elif isinstance(t, (int, float)) and not isinstance(t, bool):
            tt = torch.full(lead, float(t), dtype=p.dtype, device=xy.device)
        else:
            raise TypeError(
                f"t must be an int, a float or a tensor of frame indices, got {describe(t)}"
            )
        tt = tt.to(p.dtype)
        if tt.numel() and (float(tt.min()) < 0 or float(tt.max()) > self.num_frames - 1):
            raise ValueError(
                f"t must lie in [0, {self.num_frames - 1}] (frames of the training clip), got "
                f"values in [{float(tt.min()):g}, {float(tt.max()):g}]"
            )
        xyt = self.norm.xyt(xy.reshape(-1, 2).to(p.dtype), tt.reshape(-1))
        return xyt, lead

    # ------------------------------------------------------------------ public maps
    def map_foreground(self, xy: torch.Tensor, t: TimeLike) -> torch.Tensor:
        """Foreground atlas coordinates M_f(x, y, t).

        Args:
            xy: (..., 2) float pixel coordinates of the training clip (pixel (i, j) has its
                centre at (j + 0.5, i + 0.5), x right, y down).
            t: (...) frame indices (int or float tensor, broadcast to xy's leading shape) or a
                python int/float.

        Returns:
            uv: (..., 2) atlas coordinates in the atlas domain [-1, 1]^2, in xy's dtype;
            differentiable with respect to xy.
        """
        xyt, lead = self._points(xy, t)
        return self.mapping_fg(xyt).reshape(*lead, 2).to(xy.dtype)

    def map_background(self, xy: torch.Tensor, t: TimeLike) -> torch.Tensor:
        """Background atlas coordinates M_b(x, y, t); arguments as :meth:`map_foreground`."""
        xyt, lead = self._points(xy, t)
        return self.mapping_bg(xyt).reshape(*lead, 2).to(xy.dtype)

    def alpha_at(self, xy: torch.Tensor, t: TimeLike) -> torch.Tensor:
        """Foreground opacity (...,) in (0, 1) at pixel points xy (..., 2) of frames t."""
        xyt, lead = self._points(xy, t)
        return self.alpha_net(xyt).reshape(lead).to(xy.dtype)

    @property
    def colour(self) -> AtlasColor:
        """Deprecated name of :attr:`color`."""
        warnings.warn(
            "LayeredAtlas.colour is deprecated; use LayeredAtlas.color", DeprecationWarning, 2
        )
        return self.color

    def atlas_colour(self, uv: torch.Tensor, layer: str = "foreground") -> torch.Tensor:
        """Deprecated name of :meth:`atlas_color`."""
        warnings.warn(
            "LayeredAtlas.atlas_colour is deprecated; use LayeredAtlas.atlas_color",
            DeprecationWarning,
            2,
        )
        return self.atlas_color(uv, layer)

    def atlas_color(self, uv: torch.Tensor, layer: str = "foreground") -> torch.Tensor:
        """Atlas color (..., 3) (unclamped) at atlas points uv (..., 2) of ``layer``."""
        require_float("uv", require_tensor("uv", uv))
        if uv.shape[-1] != 2:
            raise ValueError(f"uv must have shape (..., 2), got {describe(uv)}")
        if layer not in ("foreground", "background"):
            raise ValueError(f"layer must be 'foreground' or 'background', got {layer!r}")
        idx = FOREGROUND if layer == "foreground" else BACKGROUND
        p = self._param()
        out = self.color(uv.reshape(-1, 2).to(p.dtype), idx)
        return out.reshape(*uv.shape[:-1], 3).to(uv.dtype)

    def composite(self, xyt: torch.Tensor) -> dict[str, torch.Tensor]:
        """Everything at normalised points xyt (N, 3): uv_f, uv_b (N, 2), alpha (N, 1),
        rgb_f, rgb_b, rgb (N, 3) with rgb = alpha rgb_f + (1 - alpha) rgb_b."""
        uv_f = self.mapping_fg(xyt)
        uv_b = self.mapping_bg(xyt)
        alpha = self.alpha_net(xyt)
        rgb_f = self.color(uv_f, FOREGROUND)
        rgb_b = self.color(uv_b, BACKGROUND)
        rgb = alpha * rgb_f + (1 - alpha) * rgb_b
        return dict(uv_f=uv_f, uv_b=uv_b, alpha=alpha, rgb_f=rgb_f, rgb_b=rgb_b, rgb=rgb)

    # ------------------------------------------------------------------ whole frames
    def _frame_xyt(self, t: int) -> torch.Tensor:
        if isinstance(t, bool) or not isinstance(t, int):
            raise TypeError(f"t must be an int frame index, got {describe(t)}")
        if not 0 <= t < self.num_frames:
            raise ValueError(f"t must be in [0, {self.num_frames - 1}], got {t}")
        p = self._param()
        xy = pixel_centres(self.height, self.width, dtype=p.dtype, device=p.device).reshape(-1, 2)
        return self.norm.xyt(
            xy, torch.full((xy.shape[0],), float(t), dtype=p.dtype, device=p.device)
        )

    @torch.no_grad()
    def render(self, t: int) -> dict[str, torch.Tensor]:
        """Frame t of the training clip: dict of ``rgb`` (3, H, W) clamped to [0, 1], ``alpha``
        (1, H, W), ``rgb_f``/``rgb_b`` (3, H, W) layer colors, ``uv_f``/``uv_b`` (2, H, W)."""
        xyt = self._frame_xyt(t)
        parts: dict[str, list[torch.Tensor]] = {}
        for chunk in xyt.split(_CHUNK):
            for k, v in self.composite(chunk).items():
                parts.setdefault(k, []).append(v)
        out = {}
        for k, vs in parts.items():
            v = torch.cat(vs).t().reshape(-1, self.height, self.width)
            out[k] = v.clamp(0, 1) if k.startswith("rgb") else v
        return out

    def reconstruct(self, t: int) -> torch.Tensor:
        """Reconstruction of frame t: (3, H, W) in [0, 1] (no gradient)."""
        return self.render(t)["rgb"]

    def alpha(self, t: int) -> torch.Tensor:
        """Foreground alpha of frame t: (1, H, W) in (0, 1) (no gradient)."""
        with torch.no_grad():
            xyt = self._frame_xyt(t)
            a = torch.cat([self.alpha_net(c) for c in xyt.split(_CHUNK)])
        return a.t().reshape(1, self.height, self.width)

    def psnr(self, clip: Clip) -> torch.Tensor:
        """Reconstruction PSNR (dB) per frame against ``clip`` (the training clip): (T,)."""
        self._check_clip(clip)
        out = []
        for t in range(self.num_frames):
            target = clip.frames[t].to(self._param().dtype)
            out.append(_psnr(self.reconstruct(t), target))
        return torch.stack(out)

    def mask_iou(self, clip: Clip, threshold: float = 0.5) -> torch.Tensor:
        """IoU of (alpha > threshold) with ``clip.masks`` per frame: (T,)."""
        self._check_clip(clip)
        if clip.masks is None:
            raise ValueError("mask_iou needs a clip with masks")
        return torch.stack(
            [_mask_iou(self.alpha(t) > threshold, clip.masks[t]) for t in range(self.num_frames)]
        )

    def _check_clip(self, clip: Clip) -> None:
        shape = (len(clip), clip.height, clip.width)
        if shape != (self.num_frames, self.height, self.width):
            raise ValueError(
                f"clip is {shape[0]} frames of {shape[2]}x{shape[1]} but the atlas was trained on "
                f"{self.num_frames} frames of {self.width}x{self.height}"
            )
        if clip.frames.device != self._param().device:
            raise ValueError(
                f"clip is on {clip.frames.device} but the atlas on {self._param().device}"
            )

    # ------------------------------------------------------------------ files
    def state(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "config": self.config.to_dict(),
            "shape": [self.num_frames, self.height, self.width],
            "dtype": str(self._param().dtype).removeprefix("torch."),
            "model": {k: v.detach().cpu() for k, v in self.state_dict().items()},
            "info": _plain(self.info),
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write the atlas (config, clip shape, weights, training record) to ``path``."""
        return save_checkpoint(path, self.state())

    @classmethod
    def from_state(cls, state: dict[str, Any], map_location: Any = "cpu") -> LayeredAtlas:
        """Rebuild an atlas from :meth:`state` (as stored by :meth:`save`).

        Raises:
            ValueError: ``state`` is not an atlas state (not a dict, another format, missing or
                malformed fields, weights that do not fit the configuration).
        """
        if not isinstance(state, dict):
            raise ValueError(
                f"not a vecsketch atlas: it holds a {type(state).__name__}, expected a dict "
                f"with format {FORMAT!r}"
            )
        if state.get("format") != FORMAT:
            raise ValueError(
                f"not a vecsketch atlas (format {state.get('format')!r}, expected {FORMAT!r})"
            )
        missing = [k for k in ("config", "shape", "model") if k not in state]
        if missing:
            raise ValueError(f"the atlas state lacks {missing}")
        shape = state["shape"]
        if not (
            isinstance(shape, (list, tuple))
            and len(shape) == 3
            and all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in shape)
        ):
            raise ValueError(f"the atlas state's shape must be [T, H, W] >= 1, got {shape!r}")
        dtype, dtypes = state.get("dtype", "float32"), ("float32", "float64", "float16", "bfloat16")
        if dtype not in dtypes:
            raise ValueError(f"the atlas state's dtype must be one of {dtypes}, got {dtype!r}")
        config, model, info = state["config"], state["model"], state.get("info", {})
        for name, value in (("config", config), ("model", model), ("info", info)):
            if not isinstance(value, dict):
                raise ValueError(
                    f"the atlas state's {name} must be a dict, got {type(value).__name__}"
                )
        t, h, w = shape
        atlas = cls(AtlasConfig.from_dict(config), h, w, t).to(getattr(torch, dtype))
        try:
            atlas.load_state_dict(model)
        except RuntimeError as exc:  # torch's report of missing/unexpected keys or wrong shapes
            text = " ".join(str(exc).split())
            raise ValueError(f"the atlas weights do not fit its configuration: {text}") from exc
        atlas.info = dict(info)
        return atlas.to(map_location).eval()

    @classmethod
    def load(cls, path: str | os.PathLike, map_location: Any = "cpu") -> LayeredAtlas:
        """Read an atlas written by :meth:`save` (``torch.load(weights_only=True)``).

        Also reads the atlas out of a training checkpoint (:func:`vecsketch.atlas.fit_atlas`).

        Raises:
            FileNotFoundError: no such file.
            ValueError: the file is damaged or holds no atlas (one line naming the file).
        """
        state = load_checkpoint(path, map_location="cpu")
        if "atlas" in state and state.get("format") != FORMAT:  # a training checkpoint
            state = state["atlas"]
        try:
            return cls.from_state(state, map_location)
        except ValueError as exc:
            raise ValueError(f"cannot load atlas from {path}: {exc}") from exc

    def export(
        self, out_dir: str | os.PathLike, clip: Clip | None = None, **kwargs: Any
    ) -> dict[str, Path]:
        """Write the pictures people look at; see :func:`vecsketch.atlas.export.export_atlas`."""
        return export_atlas(self, out_dir, clip, **kwargs)


def _plain(x: Any) -> Any:
    """Keep only what ``torch.load(weights_only=True)`` reads back (numbers, str, lists, dicts)."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (int, float, str, bool)) or x is None:
        return x
    if isinstance(x, torch.Tensor):
        return x.detach().cpu()
    return str(x)

"""Validation and normalisation of the rasterizer's arguments (shared by fast path and reference)."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import torch

from vecsketch._checks import (
    describe,
    require_finite,
    require_float,
    require_positive_int,
    require_range,
    require_tensor,
    same_device,
)
from vecsketch.raster.binning import TILE

#: Memory assumed (bytes) where the machine's cannot be read.
FALLBACK_MEMORY_LIMIT = 64 * 2**30


@dataclass
class Scene:
    """Normalised rasterizer inputs.

    points (B, N, 4, 2), widths (B, N), colors (B, N, 4), all in the points' dtype and device.
    Exactly one of ``bg_color`` (3,) (a constant colour, possibly requiring grad) and ``bg_image``
    (B, 3, H, W) is set. ``batched`` says whether the caller passed a batch dimension.
    """

    points: torch.Tensor
    widths: torch.Tensor
    colors: torch.Tensor
    bg_color: torch.Tensor | None
    bg_image: torch.Tensor | None
    height: int
    width: int
    batched: bool

    @property
    def batch(self) -> int:
        return self.points.shape[0]

    @property
    def num_strokes(self) -> int:
        return self.points.shape[1]

    def background_image(self) -> torch.Tensor:
        """(B, 3, H, W) background (expanded view for a constant colour)."""
        if self.bg_image is not None:
            return self.bg_image
        assert self.bg_color is not None
        return self.bg_color.view(1, 3, 1, 1).expand(self.batch, 3, self.height, self.width)


def memory_limit(device: torch.device) -> int | None:
    """The most bytes one render may need on ``device``: a CUDA device's memory, else the
    machine's physical memory (``FALLBACK_MEMORY_LIMIT`` where it cannot be read); None for
    devices that hold no data ("meta")."""
    if device.type == "meta":
        return None
    if device.type == "cuda":
        return torch.cuda.get_device_properties(device).total_memory
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):  # no sysconf (Windows) or no such name
        return FALLBACK_MEMORY_LIMIT


def require_canvas_fits(batch: int, height: int, width: int, dtype, device) -> None:
    """Refuse, up front, a canvas whose output alone cannot fit in memory.

    Counts what every render allocates whatever the strokes: the (B, 3, H, W) output and the
    per-tile tables (two int64 per 4x4 tile and frame: the compiled kernels' tile offsets, the
    tensor path's tile indices are more), a lower bound on what it needs.
    """
    limit = memory_limit(device)
    if limit is None:
        return
    output = batch * 3 * height * width * torch.finfo(dtype).bits // 8
    tables = batch * math.ceil(height / TILE) * math.ceil(width / TILE) * 16
    need = output + tables
    if need > limit:
        raise ValueError(
            f"height x width = {height} x {width} ({batch} frame(s), {dtype}) needs at least "
            f"{_gb(need)} GB ({_gb(output)} GB for the (B, 3, H, W) output and {_gb(tables)} GB "
            f"for the per-tile tables), more than the {_gb(limit)} GB of memory on {device} "
            "(the limit): render a smaller canvas or fewer frames per call"
        )


def _gb(n: int) -> str:
    """Bytes as GB, 3 significant digits: 1.3e13 -> '13,000'."""
    return f"{float(f'{n / 1e9:.3g}'):,g}"


def _require_representable(name: str, value: float, dtype: torch.dtype) -> None:
    """A float argument converted to the points' dtype must not become inf."""
    top = torch.finfo(dtype).max
    if abs(value) > top:
        raise ValueError(
            f"{name} = {value:.6g} is beyond the largest {dtype} ({top:.6g}), the points' "
            "dtype; pass float64 points to use it"
        )


def prepare_scene(points, widths, colors, height, width, background) -> Scene:
    """Check every argument of ``render_strokes`` and bring it to batched canonical form (the
    renderers then check that the canvas fits: :func:`require_canvas_fits`)."""
    require_tensor("points", points)
    require_float("points", points)
    if points.dim() == 3:
        batched = False
        pts = points.unsqueeze(0)
    elif points.dim() == 4:
        batched = True
        pts = points
    else:
        raise ValueError(
            f"points must have shape (B, N, 4, 2) or (N, 4, 2), got {tuple(points.shape)}"
        )
    if pts.shape[-2:] != (4, 2):
        raise ValueError(
            f"points must have shape (B, N, 4, 2) or (N, 4, 2) (4 control points of 2 coordinates), "
            f"got {tuple(points.shape)}"
        )
    if pts.device.type == "meta":  # every check below reads values, which meta tensors lack
        raise ValueError(
            "points are on the meta device, which holds shapes but no values; render_strokes "
            "needs tensors with data (cpu or cuda)"
        )
    require_finite("points", pts)
    B, N = pts.shape[0], pts.shape[1]
    dtype, device = pts.dtype, pts.device
    height = require_positive_int("height", height)
    width = require_positive_int("width", width)

    # widths: float, (N,) or (B, N)
    if isinstance(widths, bool):
        raise TypeError(f"widths must be a float or a tensor, got {describe(widths)}")
    if isinstance(widths, (int, float)):
        _require_representable("widths", float(widths), dtype)
        w = torch.full((B, N), float(widths), dtype=dtype, device=device)
    else:
        require_tensor("widths", widths)
        if not widths.is_floating_point():
            widths = widths.to(dtype)
        require_float("widths", widths)
        same_device("widths", widths, "points", pts)
        if widths.dtype != dtype and widths.numel():
            big = widths.detach().abs().nan_to_num(0.0, 0.0, 0.0).amax()
            _require_representable("widths", float(big), dtype)
        if widths.dim() == 1 and widths.shape[0] == N:
            w = widths.to(dtype).unsqueeze(0).expand(B, N)
        elif widths.dim() == 2 and tuple(widths.shape) == (B, N) and batched:
            w = widths.to(dtype)
        elif widths.dim() == 0:
            w = widths.to(dtype).expand(B, N)
        else:
            want = f"({B}, {N}), ({N},) or a float" if batched else f"({N},) or a float"
            raise ValueError(
                f"widths must have shape {want} to match points, got {tuple(widths.shape)}"
            )
    require_finite("widths", w)
    if w.numel() and bool((w < 0).any()):
        raise ValueError(f"widths must be >= 0, got a minimum of {float(w.min()):.6g}")

    # colors: None, (N, 4) or (B, N, 4)
    if colors is None:
        c = torch.zeros((B, N, 4), dtype=dtype, device=device)
        c[..., 3] = 1.0
    else:
        require_tensor("colors", colors)
        require_float("colors", colors)
        same_device("colors", colors, "points", pts)
        if colors.dim() == 2 and tuple(colors.shape) == (N, 4):
            c = colors.to(dtype).unsqueeze(0).expand(B, N, 4)
        elif colors.dim() == 3 and tuple(colors.shape) == (B, N, 4) and batched:
            c = colors.to(dtype)
        else:
            want = f"({B}, {N}, 4) or ({N}, 4)" if batched else f"({N}, 4)"
            hint = " (straight RGBA: add an alpha column)" if colors.shape[-1] == 3 else ""
            raise ValueError(f"colors must have shape {want}{hint}, got {tuple(colors.shape)}")
        require_finite("colors", c)
        require_range("colors", c, 0.0, 1.0)

    # background: float, (3,), (3, H, W) [unbatched], or (B, 3, H, W)
    bg_color = bg_image = None
    if isinstance(background, bool):
        raise TypeError(f"background must be a float or a tensor, got {describe(background)}")
    if isinstance(background, (int, float)):
        if not 0.0 <= float(background) <= 1.0:  # also NaN
            raise ValueError(
                f"background must be a grey level in [0, 1] (0 black, 1 white), got {background!r}"
            )
        bg_color = torch.full((3,), float(background), dtype=dtype, device=device)
    else:
        require_tensor("background", background)
        if not background.is_floating_point():
            raise TypeError(f"background must be float32 or float64, got dtype {background.dtype}")
        require_float("background", background)
        same_device("background", background, "points", pts)
        bgt = background.to(dtype)
        if bgt.dim() == 0:
            bg_color = bgt.expand(3)
        elif bgt.dim() == 1 and bgt.shape[0] == 3:
            bg_color = bgt
        elif bgt.dim() == 3 and tuple(bgt.shape) == (3, height, width):
            bg_image = bgt.unsqueeze(0).expand(B, 3, height, width)
        elif (
            bgt.dim() == 4 and tuple(bgt.shape[1:]) == (3, height, width) and bgt.shape[0] in (1, B)
        ):
            bg_image = bgt.expand(B, 3, height, width)
        else:
            raise ValueError(
                f"background must be a float, shape (3,), (3, {height}, {width}) or "
                f"({B}, 3, {height}, {width}), got {tuple(background.shape)}"
            )
        require_finite("background", bgt)
        if bg_color is not None:  # a colour is a level per channel; images are taken as given
            require_range("background", bg_color.detach(), 0.0, 1.0)
    return Scene(pts, w, c, bg_color, bg_image, height, width, batched)

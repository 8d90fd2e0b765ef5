"""Public entry point of the rasterizer."""

from __future__ import annotations

import logging
import os
from typing import Any

import torch

from vecsketch.raster.fast import RenderStrokesFunction, needs_float64
from vecsketch.raster.inputs import prepare_scene, require_canvas_fits

BACKENDS = ("auto", "numba", "torch")
_log = logging.getLogger("vecsketch")
_state: dict[str, Any] = {"backend": os.environ.get("VECSKETCH_RASTER_BACKEND", "auto"), "told": False}


def set_backend(name: str) -> str:
    """Choose how :func:`render_strokes` runs; returns the previous choice.

    - ``"auto"`` (default): the compiled kernels (:mod:`vecsketch.raster.cpu_kernels`) for CPU
      tensors when numba is installed (``pip install "vecsketch[fast]"``), else the tensor path;
    - ``"numba"``: the compiled kernels, an error if numba is missing or tensors are not on CPU;
    - ``"torch"``: the tensor path (:mod:`vecsketch.raster.fast`) everywhere (CUDA always uses it).

    Both compute the same maths (the tests hold each to the reference). The environment
    variable ``VECSKETCH_RASTER_BACKEND`` sets the initial choice.

    Example:
        >>> import vecsketch.raster as vr
        >>> previous = vr.set_backend("torch")
        >>> vr.get_backend()
        'torch'
        >>> _ = vr.set_backend(previous)
    """
    if name not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {name!r}")
    previous = _state["backend"]
    _state["backend"] = name
    return previous


def get_backend() -> str:
    """The current :func:`set_backend` choice."""
    return _state["backend"]


def _function(device: torch.device):
    choice = _state["backend"]
    if choice not in BACKENDS:
        raise ValueError(
            f"VECSKETCH_RASTER_BACKEND must be one of {BACKENDS}, got {choice!r}"
        )
    if choice == "torch" or (choice == "auto" and device.type != "cpu"):
        return RenderStrokesFunction
    if device.type != "cpu":
        raise ValueError(
            f"backend 'numba' renders CPU tensors only, got points on {device}; "
            "use set_backend('auto') or 'torch' for this device"
        )
    try:
        from vecsketch.raster.cpu_kernels import CompiledRenderStrokesFunction
    except ImportError as err:
        if choice == "numba":
            raise ImportError(
                "backend 'numba' needs numba: pip install 'vecsketch[fast]' (or pip install numba)"
            ) from err
        if not _state["told"]:
            _state["told"] = True
            _log.info("vecsketch: rasterizing on the tensor path (numba unavailable: %s)", err)
        return RenderStrokesFunction
    if not _state["told"]:
        _state["told"] = True
        _log.info(
            "vecsketch: rasterizing with the compiled CPU kernels; the first render after an "
            "install or upgrade compiles them (about a minute), later ones load numba's cache"
        )
    return CompiledRenderStrokesFunction


def render_strokes(
    points: torch.Tensor,
    widths: torch.Tensor | float,
    colors: torch.Tensor | None = None,
    *,
    height: int,
    width: int,
    background: float | torch.Tensor = 1.0,
) -> torch.Tensor:
    """Render cubic Bézier strokes, differentiably, for a batch of frames in one call.

    Args:
        points: (B, N, 4, 2) or (N, 4, 2) float32/float64 control points in pixels; x right,
            y down; pixel (i, j) has its centre at (j + 0.5, i + 0.5).
        widths: (B, N), (N,) or a float: full stroke width in pixels (= SVG ``stroke-width``).
        colors: (B, N, 4), (N, 4) or None: straight RGBA in [0, 1]; None = opaque black.
        height, width: canvas size in pixels (>= 1).
        background: a float (grey level), (3,) RGB, (3, H, W) or (B, 3, H, W): what the strokes
            are composited over, in index order, with "over". A grey level or RGB colour must
            lie in [0, 1] (a ValueError otherwise); images are composited over as given.
    Returns:
        (B, 3, H, W), or (3, H, W) for unbatched points; same dtype and device as ``points``.

    Strokes follow SVG's model (points within width/2 of the curve, round caps) prefiltered by a
    fixed 2.15-px kernel (docs/rasterizer.md). Control points and widths may be huge (strokes are
    clipped to the canvas' neighbourhood; float32 points beyond 8192 px are computed in float64
    on the tensor path); a canvas whose output cannot fit in memory is a ValueError. CPU tensors go through compiled kernels when
    numba is installed, others through tensor operations (:func:`set_backend`). Differentiable w.r.t. points, widths, colors and a
    tensor background, through a hand-written backward; cost grows with the area the strokes
    touch, not with H x W x N.

    Example:
        >>> import torch
        >>> from vecsketch import render_strokes
        >>> pts = torch.tensor([[[8.0, 24.0], [16.0, 4.0], [24.0, 44.0], [40.0, 24.0]]])
        >>> img = render_strokes(pts, 3.0, height=48, width=48)
        >>> img.shape, float(img.min()) < 0.01, float(img[:, 0, 0].min()) == 1.0
        (torch.Size([3, 48, 48]), True, True)
    """
    scene = prepare_scene(points, widths, colors, height, width, background)
    require_canvas_fits(
        scene.batch, scene.height, scene.width, scene.points.dtype, scene.points.device
    )
    if scene.num_strokes == 0:
        out = scene.background_image().clone()
    else:
        fn = _function(scene.points.device)
        args: tuple[torch.Tensor | None, ...] = (scene.points, scene.widths, scene.colors, scene.bg_color, scene.bg_image)
        # far-flung float32 points: the tensor path computes in float64 (autograd casts back)
        upcast = fn is RenderStrokesFunction and needs_float64(scene.points)
        if upcast:
            args = tuple(None if x is None else x.double() for x in args)
        out = fn.apply(*args, scene.height, scene.width)
        if upcast:
            out = out.float()
    return out if scene.batched else out[0]

"""Coordinate normalisation, defined once for the whole atlas.

Video points are given in pixels of the training clip: pixel (i, j) of frame t has its centre at
(x, y) = (j + 0.5, i + 0.5), x right, y down, t the frame index (0 .. T-1, fractional allowed).
The networks see normalised coordinates

    x_n = (2 x - W) / L,   y_n = (2 y - H) / L,   t_n = 2 t / (T - 1) - 1   (t_n = 0 when T = 1),

with L = max(H, W): one scale for both axes (no distortion of non-square frames), the frame's
longer side spanning [-1, 1]. Atlas coordinates (u, v) live in the atlas domain [-1, 1]^2; the
mappings start as the scaled identity (u, v) = s (x_n, y_n) with s = ``uv_scale`` (0.8, as in
NLA), so one pixel is ``2 s / L`` atlas units at the start; losses that speak of pixels (flow,
rigidity) divide atlas distances by that unit.
"""

from __future__ import annotations

import torch


class Normalizer:
    """Pixel/frame coordinates <-> normalised network inputs for an H x W x T clip."""

    def __init__(self, height: int, width: int, num_frames: int, uv_scale: float) -> None:
        self.height = int(height)
        self.width = int(width)
        self.num_frames = int(num_frames)
        self.uv_scale = float(uv_scale)
        self.long_side = max(self.height, self.width)

    @property
    def uv_per_pixel(self) -> float:
        """Atlas units per pixel of the scaled identity mapping: 2 s / L."""
        return 2.0 * self.uv_scale / self.long_side

    @property
    def extent(self) -> tuple[float, float]:
        """Half-extent of the frame in normalised units: (W / L, H / L)."""
        return self.width / self.long_side, self.height / self.long_side

    def xyt(self, xy: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Pixels xy (N, 2) and frame indices t (N,) -> normalised (N, 3)."""
        s = 2.0 / self.long_side
        xn = xy[..., 0] * s - self.width / self.long_side
        yn = xy[..., 1] * s - self.height / self.long_side
        tn = self.tn(t)
        return torch.stack((xn, yn, tn.to(xn.dtype)), dim=-1)

    def tn(self, t: torch.Tensor) -> torch.Tensor:
        if self.num_frames <= 1:
            return torch.zeros_like(
                t, dtype=torch.get_default_dtype() if not t.is_floating_point() else t.dtype
            )
        return t * (2.0 / (self.num_frames - 1)) - 1.0

    def frame_index(self, tn: torch.Tensor) -> torch.Tensor:
        """Normalised t_n (N,) -> fractional frame index in [0, T-1]."""
        if self.num_frames <= 1:
            return torch.zeros_like(tn)
        return ((tn + 1.0) * (0.5 * (self.num_frames - 1))).clamp(0, self.num_frames - 1)

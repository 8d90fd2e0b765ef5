"""Random perspective + random resized crop, as one differentiable resampling.

The reference semantic loss (CLIPasso) augments each (sketch, target) pair with torchvision's
``RandomPerspective(distortion_scale=0.5, p=1, fill=0)`` followed by
``RandomResizedCrop(224, scale=(0.8, 0.8), ratio=(1.0, 1.0))``, one random draw per pair, applied
to both images. torchvision is not a dependency here, so the same geometry is rebuilt in torch:

1. Perspective: each image corner moves inwards by ``U(0, distortion * W / 2)`` horizontally and
   ``U(0, distortion * H / 2)`` vertically (torchvision draws integers; we draw reals). The image
   is mapped onto the moved corners; outside it the output is ``fill``. The output -> input map is
   the homography ``P`` that sends the moved corners to the original ones.
2. Crop: a box of area ``scale * H * W`` and aspect ratio ``ratio`` (each drawn uniformly, the
   ratio log-uniformly, from the given ranges), placed uniformly inside the warped image, resized
   to ``out_size``. Its output -> warped map is an affine ``A``.

Both maps compose into one 3x3 matrix ``M = P @ A`` per view, so each view costs a single
bilinear ``grid_sample`` (torchvision resamples twice); it is differentiable with respect to the
images. Coordinates are pixels with pixel (i, j)'s centre at (j + 0.5, i + 0.5). With
``distortion=0``, ``scale=1`` and ``ratio=1`` at the same size the augmentation is the identity.

Draws are made on the CPU in float64 from an optional ``torch.Generator`` (they are a few numbers
per view); the sampling grid is built on the images' device in their dtype.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from vecsketch._checks import describe, require_float, require_positive_int, require_tensor
from vecsketch.imaging import pixel_centres

__all__ = ["AugmentParams", "draw_augment_params", "apply_augment", "homography_from_points"]


@dataclass(frozen=True)
class AugmentParams:
    """A batch of V augmentation draws.

    Attributes:
        matrices: (V, 3, 3) float64 on the CPU; row-vector-free convention ``q ~ M @ (x, y, 1)``
            maps an output pixel position (x, y) to the source position ``(q0 / q2, q1 / q2)``.
        source_size: (H, W) of the images the draws were made for.
        out_size: (h, w) of the augmented images.
    """

    matrices: torch.Tensor
    source_size: tuple[int, int]
    out_size: tuple[int, int]

    def __len__(self) -> int:
        return int(self.matrices.shape[0])

    def select(self, index: torch.Tensor | Sequence[int]) -> AugmentParams:
        """The draws at ``index`` (a (K,) int tensor or list), in that order."""
        idx = torch.as_tensor(index, dtype=torch.long)
        return AugmentParams(self.matrices[idx], self.source_size, self.out_size)

    def repeat_interleave(self, repeats: int) -> AugmentParams:
        """Each draw repeated ``repeats`` times in a row (for several images per draw)."""
        return AugmentParams(
            self.matrices.repeat_interleave(repeats, dim=0), self.source_size, self.out_size
        )


def homography_from_points(src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
    """The projective map sending four points ``src`` to ``dst``.

    Args:
        src: (4, 2) or (B, 4, 2) float, no three collinear.
        dst: same shape.
    Returns:
        (3, 3) or (B, 3, 3) float64 ``H`` with ``H[2, 2] = 1`` and ``dst ~ H @ (src, 1)``.
    """
    src = torch.as_tensor(src, dtype=torch.float64)
    dst = torch.as_tensor(dst, dtype=torch.float64, device=src.device)
    single = src.dim() == 2
    if single:
        src, dst = src[None], dst[None]
    if src.shape[-2:] != (4, 2) or dst.shape != src.shape:
        raise ValueError(
            f"src and dst must both have shape (4, 2) or (B, 4, 2), got {tuple(src.shape)} "
            f"and {tuple(dst.shape)}"
        )
    x, y = src[..., 0], src[..., 1]
    u, v = dst[..., 0], dst[..., 1]
    zero, one = torch.zeros_like(x), torch.ones_like(x)
    # u = (h0 x + h1 y + h2) / (h6 x + h7 y + 1), v likewise with h3..h5: two linear rows per point.
    rows_u = torch.stack([x, y, one, zero, zero, zero, -u * x, -u * y], dim=-1)
    rows_v = torch.stack([zero, zero, zero, x, y, one, -v * x, -v * y], dim=-1)
    a = torch.cat([rows_u, rows_v], dim=-2)
    b = torch.cat([u, v], dim=-1)
    h = torch.linalg.solve(a, b)
    h = torch.cat([h, torch.ones_like(h[..., :1])], dim=-1).reshape(-1, 3, 3)
    return h[0] if single else h


def _as_range(name: str, value: float | tuple[float, float], lo: float, hi: float) -> tuple:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = (float(value), float(value))
    if (
        not isinstance(value, (tuple, list))
        or len(value) != 2
        or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in value)
    ):
        raise TypeError(f"{name} must be a number or a (low, high) pair, got {describe(value)}")
    a, b = float(value[0]), float(value[1])
    if not (lo <= a <= b <= hi):
        raise ValueError(f"{name} must satisfy {lo} <= low <= high <= {hi}, got ({a}, {b})")
    return a, b


def _uniform(n: int, generator: torch.Generator | None) -> torch.Tensor:
    return torch.rand(n, dtype=torch.float64, generator=generator)


def draw_augment_params(
    n: int,
    *,
    size: tuple[int, int],
    out_size: tuple[int, int] | None = None,
    distortion: float = 0.5,
    scale: float | tuple[float, float] = 0.8,
    ratio: float | tuple[float, float] = 1.0,
    generator: torch.Generator | None = None,
) -> AugmentParams:
    """Draw ``n`` perspective + crop augmentations for images of ``size`` (see the module doc).

    Args:
        n: number of draws V.
        size: (H, W) of the source images.
        out_size: (h, w) of the output; default ``size``.
        distortion: in [0, 1], torchvision's ``distortion_scale`` (0 = no perspective).
        scale: crop area as a fraction of the image, a number or a (low, high) range in (0, 1].
        ratio: crop aspect ratio w / h, a number or a (low, high) range (> 0).
        generator: a CPU ``torch.Generator`` for reproducible draws (default: global RNG).
    Returns:
        :class:`AugmentParams` with (n, 3, 3) matrices.
    """
    require_positive_int("n", n)
    if generator is not None and torch.device(generator.device).type != "cpu":
        raise ValueError(f"generator must be a CPU generator, got one on {generator.device}")
    h_src, w_src = _check_size("size", size)
    h_out, w_out = _check_size("out_size", out_size) if out_size is not None else (h_src, w_src)
    if not (isinstance(distortion, (int, float)) and 0.0 <= distortion <= 1.0):
        raise ValueError(f"distortion must be a number in [0, 1], got {distortion!r}")
    s_lo, s_hi = _as_range("scale", scale, 1e-6, 1.0)
    r_lo, r_hi = _as_range("ratio", ratio, 1e-6, 1e6)

    W, H = float(w_src), float(h_src)
    corners = torch.tensor([[0.0, 0.0], [W, 0.0], [W, H], [0.0, H]], dtype=torch.float64)
    dx, dy = distortion * W / 2.0, distortion * H / 2.0
    # Inward offsets of each corner (sign pattern per corner), torchvision's rule.
    sign = torch.tensor([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]], dtype=torch.float64)
    off = _uniform(n * 8, generator).view(n, 4, 2) * torch.tensor([dx, dy], dtype=torch.float64)
    moved = corners[None] + sign[None] * off
    # Output -> input: send the moved corners back to the image corners.
    persp = homography_from_points(moved, corners[None].expand(n, 4, 2))

    u = _uniform(n * 4, generator).view(n, 4)
    area = (s_lo + (s_hi - s_lo) * u[:, 0]) * (H * W)
    aspect = torch.exp(math.log(r_lo) + (math.log(r_hi) - math.log(r_lo)) * u[:, 1])
    cw = torch.sqrt(area * aspect).clamp(max=W)
    ch = torch.sqrt(area / aspect).clamp(max=H)
    x0 = (W - cw) * u[:, 2]
    y0 = (H - ch) * u[:, 3]
    crop = torch.zeros(n, 3, 3, dtype=torch.float64)
    crop[:, 0, 0] = cw / w_out
    crop[:, 1, 1] = ch / h_out
    crop[:, 0, 2] = x0
    crop[:, 1, 2] = y0
    crop[:, 2, 2] = 1.0
    return AugmentParams(persp @ crop, (h_src, w_src), (h_out, w_out))


def _check_size(name: str, size: object) -> tuple[int, int]:
    if (
        not isinstance(size, (tuple, list, torch.Size))
        or len(size) != 2
        or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in size)
    ):
        raise TypeError(f"{name} must be a pair of positive ints (H, W), got {describe(size)}")
    return int(size[0]), int(size[1])


def apply_augment(
    images: torch.Tensor, params: AugmentParams, *, fill: float = 0.0
) -> torch.Tensor:
    """Resample each image with its draw: ``out[v] = images[v]`` seen through ``params[v]``.

    Args:
        images: (V, C, H, W) float32/float64, ``(H, W) == params.source_size``; apply the same
            ``params`` to a sketch batch and a target batch to augment them identically.
        params: V draws from :func:`draw_augment_params`.
        fill: value outside the warped image (the reference uses 0).
    Returns:
        (V, C, h, w) with ``(h, w) == params.out_size``; differentiable w.r.t. ``images``.
    """
    require_tensor("images", images)
    require_float("images", images)
    if not isinstance(params, AugmentParams):
        raise TypeError(f"params must be AugmentParams, got {describe(params)}")
    if images.dim() != 4 or images.shape[0] != len(params):
        raise ValueError(
            f"images must have shape (V={len(params)}, C, H, W) to match params, "
            f"got {tuple(images.shape)}"
        )
    if tuple(images.shape[-2:]) != params.source_size:
        raise ValueError(
            f"images are {tuple(images.shape[-2:])} but params were drawn for {params.source_size}"
        )
    h_src, w_src = params.source_size
    h_out, w_out = params.out_size
    xy = pixel_centres(h_out, w_out, dtype=torch.float64).reshape(-1, 2)
    pix = torch.cat([xy.t(), torch.ones(1, len(xy), dtype=torch.float64)], dim=0)  # (3, P)
    q = params.matrices @ pix  # (V, 3, P), float64 on the CPU: a few hundred KB
    x = q[:, 0] / q[:, 2]
    y = q[:, 1] / q[:, 2]
    # grid_sample with align_corners=False: -1 is the left edge of pixel 0, +1 the right edge.
    grid = torch.stack([2.0 * x / w_src - 1.0, 2.0 * y / h_src - 1.0], dim=-1)
    grid = grid.view(len(params), h_out, w_out, 2).to(device=images.device, dtype=images.dtype)
    # Zero padding on (image - fill) then + fill gives `fill` outside and a clean blend at the rim.
    out = F.grid_sample(
        images - fill, grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )
    return out + fill

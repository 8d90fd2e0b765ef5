"""Dense optical flow between consecutive frames, with forward-backward consistency masks.

Flow comes from OpenCV (DIS by default, or Farneback) on 8-bit grey frames. ``forward[t]`` is the
flow from frame t to frame t+1 sampled at the pixel centres of frame t, ``backward[t]`` the flow
from frame t+1 back to frame t sampled at the pixel centres of frame t+1, both (dx, dy) in pixels.
A pixel x of frame a is kept (``forward_mask`` / ``backward_mask``) when the round trip closes:
``|f_ab(x) + f_ba(x + f_ab(x))| < threshold`` (1 px by default), with f_ba read bilinearly, and
``x + f_ab(x)`` lies inside the frame.

Results are cached on disk (``$VECSKETCH_CACHE`` or ``~/.cache/vecsketch``, folder ``flow``),
keyed by a SHA-256 of the 8-bit frames and every parameter, so a second run on the same clip
loads them.
"""

from __future__ import annotations

import hashlib
import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from vecsketch._checks import describe, require_float, require_tensor
from vecsketch._opencv import require_cv2
from vecsketch.atomic import atomic_target
from vecsketch.imaging import luma, pixel_centres
from vecsketch.video import Clip

__all__ = [
    "METHODS", "CACHE_ENV", "FlowField", "compute_flow", "compute_pair_flows", "consistency_mask",
    "sample_bilinear", "default_cache_dir",
]  # fmt: skip

METHODS = ("dis", "farneback")
CACHE_ENV = "VECSKETCH_CACHE"
_CACHE_VERSION = "flow-v1"


@dataclass
class FlowField:
    """Forward/backward flow of a T-frame clip (float32 tensors on the CPU).

    - ``forward``: (T-1, 2, H, W) flow t -> t+1 at the pixels of frame t, (dx, dy) pixels.
    - ``backward``: (T-1, 2, H, W) flow t+1 -> t at the pixels of frame t+1.
    - ``forward_mask``, ``backward_mask``: (T-1, 1, H, W) bool, forward-backward consistent.
    """

    forward: torch.Tensor
    backward: torch.Tensor
    forward_mask: torch.Tensor
    backward_mask: torch.Tensor

    @property
    def num_pairs(self) -> int:
        return int(self.forward.shape[0])


def default_cache_dir() -> Path:
    """``$VECSKETCH_CACHE/flow`` if set, else ``~/.cache/vecsketch/flow``."""
    base = os.environ.get(CACHE_ENV)
    return (Path(base) if base else Path.home() / ".cache" / "vecsketch") / "flow"


def _to_gray_u8(frames: torch.Tensor) -> np.ndarray:
    """(T, 3, H, W) float in [0, 1] -> (T, H, W) uint8 luma (:func:`vecsketch.imaging.luma`)."""
    y = luma(frames.detach().to("cpu", torch.float64).clamp(0, 1))[:, 0]
    return (y * 255.0 + 0.5).floor().to(torch.uint8).numpy()


def _pair_flow(a: np.ndarray, b: np.ndarray, method: str) -> np.ndarray:
    """Flow (H, W, 2) float32 from grey frame ``a`` to ``b`` (both (H, W) uint8)."""
    cv2 = require_cv2("optical flow")
    if method == "dis":
        dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        # Finer patches and more refinement than the preset: these clips are small, and the
        # atlas needs sub-pixel flow more than speed here.
        dis.setPatchSize(8)
        dis.setPatchStride(3)
        dis.setVariationalRefinementIterations(10)
        return dis.calc(a, b, None)
    return cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 4, 15, 5, 5, 1.1, 0)


def compute_pair_flows(
    gray: np.ndarray, method: str, *, progress: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Raw flows for consecutive grey frames (T, H, W) uint8: forward, backward (T-1, H, W, 2).

    ``method`` is one of :data:`METHODS`; anything else is a ``ValueError``. ``progress``: a
    tqdm bar over the frame pairs."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    pairs = range(len(gray) - 1)
    if progress:
        from tqdm.auto import tqdm

        pairs = tqdm(pairs, desc=f"optical flow ({method})", unit="pair", leave=False)
    fwd, bwd = [], []
    for t in pairs:
        fwd.append(_pair_flow(gray[t], gray[t + 1], method))
        bwd.append(_pair_flow(gray[t + 1], gray[t], method))
    return np.stack(fwd).astype(np.float32), np.stack(bwd).astype(np.float32)


def sample_bilinear(field: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Bilinearly sample ``field`` (B, C, H, W) at pixel positions ``xy`` (B, N, 2) -> (B, N, C).

    Pixel (i, j) has its centre at (x, y) = (j + 0.5, i + 0.5); outside the frame the border
    value is used.
    """
    b, c, h, w = field.shape
    gx = xy[..., 0] * (2.0 / w) - 1.0
    gy = xy[..., 1] * (2.0 / h) - 1.0
    grid = torch.stack((gx, gy), dim=-1)[:, None]  # (B, 1, N, 2)
    out = torch.nn.functional.grid_sample(
        field, grid.to(field.dtype), mode="bilinear", padding_mode="border", align_corners=False
    )
    return out[:, :, 0].transpose(1, 2)


def consistency_mask(
    f_ab: torch.Tensor, f_ba: torch.Tensor, threshold: float = 1.0
) -> torch.Tensor:
    """Forward-backward check: keep x where ``|f_ab(x) + f_ba(x + f_ab(x))| < threshold``.

    Args:
        f_ab: (B, 2, H, W) flow from frame a to b at the pixels of a, (dx, dy) pixels.
        f_ba: (B, 2, H, W) flow from b to a at the pixels of b.
        threshold: round-trip error in pixels below which a pixel is kept.

    Returns:
        (B, 1, H, W) bool; False also where ``x + f_ab(x)`` leaves the frame.
    """
    require_float("f_ab", require_tensor("f_ab", f_ab))
    require_float("f_ba", require_tensor("f_ba", f_ba))
    if f_ab.dim() != 4 or f_ab.shape[1] != 2 or f_ab.shape != f_ba.shape:
        raise ValueError(
            "f_ab and f_ba must both have shape (B, 2, H, W), got "
            f"{describe(f_ab)} and {describe(f_ba)}"
        )
    b, _, h, w = f_ab.shape
    centres = pixel_centres(h, w, dtype=f_ab.dtype, device=f_ab.device).permute(2, 0, 1)
    target = centres[None] + f_ab  # (B, 2, H, W)
    pts = target.flatten(2).transpose(1, 2)  # (B, HW, 2)
    back = sample_bilinear(f_ba, pts).transpose(1, 2).reshape(b, 2, h, w)
    err = (f_ab + back).norm(dim=1, keepdim=True)
    inside = (
        (target[:, :1] >= 0) & (target[:, :1] <= w) & (target[:, 1:] >= 0) & (target[:, 1:] <= h)
    )
    return (err < threshold) & inside


def _cache_key(gray: np.ndarray, method: str, threshold: float) -> str:
    h = hashlib.sha256()
    h.update(f"{_CACHE_VERSION}|{method}|{threshold!r}|{gray.shape}".encode())
    h.update(np.ascontiguousarray(gray).tobytes())
    return h.hexdigest()[:32]


def _read_cache(path: Path, gray_shape: tuple[int, ...]) -> FlowField | None:
    """The cached flow of (T, H, W) frames at ``path``; None when absent, damaged or not fitting.

    A damaged entry (truncated, zero bytes, flipped bits, not a zip, missing arrays, wrong shapes
    or dtypes, non-finite flow) is never an error: the caller recomputes and overwrites it.
    """
    t, h, w = gray_shape
    expected = {
        "f": ((t - 1, 2, h, w), np.float32),
        "b": ((t - 1, 2, h, w), np.float32),
        "fm": ((t - 1, 1, h, w), np.bool_),
        "bm": ((t - 1, 1, h, w), np.bool_),
    }
    try:
        with open(path, "rb") as f:
            if f.read(4) != b"PK\x03\x04":  # not an .npz (np.load would try it as .npy/pickle)
                return None
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in expected}
    except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile, zlib.error):
        # What numpy and zipfile raise for damaged entries (a bad CRC, a cut-off member...).
        return None
    for k, (shape, dtype) in expected.items():
        if arrays[k].shape != shape or arrays[k].dtype != dtype:
            return None
    if not (np.isfinite(arrays["f"]).all() and np.isfinite(arrays["b"]).all()):
        return None
    return FlowField(*(torch.from_numpy(arrays[k]) for k in expected))


def compute_flow(
    frames: torch.Tensor | Clip,
    *,
    method: str = "dis",
    threshold: float = 1.0,
    cache: bool = True,
    cache_dir: str | os.PathLike | None = None,
    progress: bool = False,
) -> FlowField:
    """Forward and backward flow between consecutive frames, with consistency masks.

    Args:
        frames: a :class:`~vecsketch.video.Clip` or frames (T, 3, H, W) float in [0, 1], T >= 2.
        method: ``"dis"`` (OpenCV DIS, default) or ``"farneback"``.
        threshold: forward-backward round-trip tolerance in pixels (see :func:`consistency_mask`).
        cache: read/write the on-disk cache.
        cache_dir: cache folder; default :func:`default_cache_dir`.
        progress: a progress bar over the frame pairs (when the flow is not cached).

    Returns:
        a :class:`FlowField` of float32 CPU tensors (forward/backward (T-1, 2, H, W), masks
        (T-1, 1, H, W) bool).
    """
    frames = require_float("frames", require_tensor("frames", getattr(frames, "frames", frames)))
    if frames.dim() != 4 or frames.shape[1] != 3 or frames.shape[0] < 2:
        raise ValueError(f"frames must have shape (T, 3, H, W) with T >= 2, got {describe(frames)}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if not threshold > 0:
        raise ValueError(f"threshold must be > 0 pixels, got {threshold}")
    require_cv2("optical flow")  # fail early with the install hint
    gray = _to_gray_u8(frames)
    path = None
    if cache:
        folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        path = folder / f"{_cache_key(gray, method, threshold)}.npz"
        cached = _read_cache(path, gray.shape)
        if cached is not None:
            return cached
    fwd_np, bwd_np = compute_pair_flows(gray, method, progress=progress)
    fwd = torch.from_numpy(fwd_np).permute(0, 3, 1, 2).contiguous()
    bwd = torch.from_numpy(bwd_np).permute(0, 3, 1, 2).contiguous()
    fm = consistency_mask(fwd, bwd, threshold)
    bm = consistency_mask(bwd, fwd, threshold)
    if path is not None:
        with atomic_target(path) as tmp:  # a concurrent reader never sees half a file
            np.savez(tmp, f=fwd.numpy(), b=bwd.numpy(), fm=fm.numpy(), bm=bm.numpy())
    return FlowField(fwd, bwd, fm, bm)

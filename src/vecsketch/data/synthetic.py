"""A synthetic clip with known motion: the library's own ground truth and default demo input.

A textured foreground object (a wobbly disc with an outline, inner strokes, a ring and dots over a
smooth colour field) translates, rotates and scales over a textured background (soft colour field,
grid lines and dots), optionally seen by a panning camera. Every frame is rendered analytically
with ``supersample`` x ``supersample`` samples per pixel (anti-aliased), so nothing is downloaded
and the clip is a deterministic function of its arguments.

Ground truth: ``clip.foreground_affine[t]`` (2, 3) maps the object's own coordinates (the shape
fits in the unit disc) to pixel coordinates of frame t (pixel (i, j) has its centre at
(j + 0.5, i + 0.5)); a foreground point seen at pixel x in frame t is at ``A_t' A_t^-1 x`` in frame
t'. ``clip.background_affine[t]`` does the same for the background's world coordinates.
``clip.masks`` are pixels whose area is at least half covered by the object.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from vecsketch._checks import require_positive_int
from vecsketch.video import Clip


class _SmoothField:
    """A random band-limited scalar field: a sum of plane waves, values roughly in [-1, 1]."""

    def __init__(self, rng: np.random.Generator, n: int, freq: tuple[float, float]) -> None:
        angles = rng.uniform(0, 2 * math.pi, n)
        freqs = rng.uniform(*freq, n)
        self.kx = 2 * math.pi * np.cos(angles) * freqs
        self.ky = 2 * math.pi * np.sin(angles) * freqs
        self.phase = rng.uniform(0, 2 * math.pi, n)
        self.amp = 1.0 / math.sqrt(n / 2)

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        out = np.zeros_like(x)
        for kx, ky, ph in zip(self.kx, self.ky, self.phase, strict=True):
            out += np.sin(kx * x + ky * y + ph)
        return out * self.amp

    def grid(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Values (Ny, Nx) on the grid x (Nx,) times y (Ny,): plane waves are separable."""
        out = np.zeros((y.size, x.size))
        for kx, ky, ph in zip(self.kx, self.ky, self.phase, strict=True):
            a, b = kx * x, ky * y + ph
            out += np.outer(np.cos(b), np.sin(a)) + np.outer(np.sin(b), np.cos(a))
        return out * self.amp


def _line_ink(d: np.ndarray, half_width: float) -> np.ndarray:
    """1 on a stroke of the given half width (distance ``d`` to its centre line), else 0."""
    return (np.abs(d) <= half_width).astype(np.float64)


class _Scene:
    """The object and background textures, drawn from one seeded generator."""

    def __init__(self, rng: np.random.Generator, object_px: float, h: int, w: int) -> None:
        # Object outline: r(theta) = 1 + sum_k a_k cos(k theta + phi_k), scaled to fit the disc.
        self.harmonics = [
            (k, rng.uniform(lo, hi), rng.uniform(0, 2 * math.pi))
            for k, lo, hi in ((2, 0.06, 0.12), (3, 0.05, 0.10), (5, 0.02, 0.04))
        ]
        self.r_scale = 1.0 / (1.0 + sum(a for _, a, _ in self.harmonics))
        # Stroke widths are given in pixels of the object at its reference size, so the lines stay
        # about 1.5 px wide whatever the clip size.
        self.stroke = 0.8 / object_px
        self.obj_field = _SmoothField(rng, 6, (0.4, 1.2))
        self.obj_detail = _SmoothField(rng, 6, (1.5, 2.5))
        # Inner strokes: three chords (normal angle, offset) and a ring around a random centre.
        self.chords = [(rng.uniform(0, math.pi), rng.uniform(-0.45, 0.45)) for _ in range(3)]
        self.ring_c = rng.uniform(-0.3, 0.3, 2)
        self.ring_r = rng.uniform(0.18, 0.28)
        self.dots = rng.uniform(-0.6, 0.6, (6, 2))
        self.dot_r = 2.2 / object_px
        hue = rng.uniform(0.0, 0.12)  # warm palette for the object
        self.obj_a = np.array(_hsv(hue, 0.75, 0.95))
        self.obj_b = np.array(_hsv(hue + 0.08, 0.85, 0.65))
        self.ink = np.array([0.12, 0.08, 0.10])
        # Background (world coordinates in pixels): cool palette, soft field, grid lines, dots.
        self.bg_field = _SmoothField(rng, 8, (1 / 60, 1 / 20))
        self.bg_detail = _SmoothField(rng, 8, (1 / 14, 1 / 8))
        bh = rng.uniform(0.45, 0.6)
        self.bg_a = np.array(_hsv(bh, 0.25, 0.92))
        self.bg_b = np.array(_hsv(bh + 0.06, 0.5, 0.68))
        self.grid_step = rng.uniform(14, 20)
        self.grid_phase = rng.uniform(0, self.grid_step, 2)
        self.dot_cell = 20.0
        self.dot_jitter = rng.uniform(0.2, 0.8, (16, 16, 2))
        self.dot_on = rng.uniform(size=(16, 16)) < 0.6

    def radius(self, theta: np.ndarray) -> np.ndarray:
        r = np.ones_like(theta)
        for k, a, phi in self.harmonics:
            r += a * np.cos(k * theta + phi)
        return r * self.r_scale

    def object_colour(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(inside (N,) bool, colour (N, 3)) at object coordinates (u, v)."""
        rho = np.hypot(u, v)
        theta = np.arctan2(v, u)
        edge = self.radius(theta)
        inside = rho <= edge
        w = 0.5 + 0.35 * self.obj_field(u, v) + 0.15 * self.obj_detail(u, v)
        w = np.clip(w, 0, 1)[:, None]
        col = self.obj_a * (1 - w) + self.obj_b * w
        ink = np.zeros_like(u)
        ink = np.maximum(ink, (rho >= edge - 2 * self.stroke).astype(np.float64))  # outline
        for ang, off in self.chords:
            d = u * math.cos(ang) + v * math.sin(ang) - off
            ink = np.maximum(ink, _line_ink(d, self.stroke) * (rho <= edge * 0.8))
        dr = np.hypot(u - self.ring_c[0], v - self.ring_c[1]) - self.ring_r
        ink = np.maximum(ink, _line_ink(dr, self.stroke))
        for cx, cy in self.dots:
            ink = np.maximum(ink, (np.hypot(u - cx, v - cy) <= self.dot_r).astype(np.float64))
        col = col * (1 - ink[:, None]) + self.ink * ink[:, None]
        return inside, col

    def background_colour(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Colour (Ny, Nx, 3) on the sample grid x (Nx,) times y (Ny,) of world coordinates."""
        X, Y = x[None, :], y[:, None]
        w = 0.5 + 0.35 * self.bg_field.grid(x, y) + 0.15 * self.bg_detail.grid(x, y)
        w = np.clip(w, 0, 1)[..., None]
        col = self.bg_a * (1 - w) + self.bg_b * w
        gx = np.abs(((X - self.grid_phase[0]) % self.grid_step) - self.grid_step / 2)
        gy = np.abs(((Y - self.grid_phase[1]) % self.grid_step) - self.grid_step / 2)
        line = ((gx >= self.grid_step / 2 - 0.5) | (gy >= self.grid_step / 2 - 0.5)).astype(float)
        col = col * (1 - 0.3 * line[..., None]) + 0.3 * line[..., None]
        # Dots on a jittered lattice: each cell holds one dot, so the nearest one is found by
        # looking up the sample's own cell (neighbouring cells' dots never reach across).
        cell = self.dot_cell
        ci = np.floor(Y / cell).astype(np.int64) % self.dot_jitter.shape[0]
        cj = np.floor(X / cell).astype(np.int64) % self.dot_jitter.shape[1]
        jit = self.dot_jitter[ci, cj]
        cy = (np.floor(Y / cell) + jit[..., 1]) * cell
        cx = (np.floor(X / cell) + jit[..., 0]) * cell
        dot = (np.hypot(X - cx, Y - cy) <= 1.6) & self.dot_on[ci, cj]
        return col * (1 - 0.6 * dot[..., None])


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    import colorsys

    return colorsys.hsv_to_rgb(h % 1.0, s, v)


def synthetic_clip(
    frames: int = 24,
    size: int | tuple[int, int] = 128,
    seed: int = 0,
    *,
    camera_motion: bool = False,
    supersample: int = 4,
    object_size: float = 0.3,
    rotation_deg: float = 40.0,
    scale_change: float = 0.15,
    travel: float = 0.3,
    fps: float = 12.0,
    dtype: torch.dtype = torch.float32,
) -> Clip:
    """Render a clip with a moving textured object over a textured background.

    Args:
        frames: number of frames T.
        size: an int (square frames) or (height, width).
        seed: all random choices (shape, textures, motion) come from this seed.
        camera_motion: also pan the camera (the background moves by about a tenth of the frame).
        supersample: samples per pixel along each axis (anti-aliasing).
        object_size: the object's radius as a fraction of the shorter frame side.
        rotation_deg: total rotation of the object over the clip, degrees.
        scale_change: the object's size varies by up to this fraction.
        travel: distance the object's centre travels, as a fraction of the frame.
        fps: frames per second recorded in the clip.
        dtype: float32 or float64 frames.

    Returns:
        a :class:`~vecsketch.video.Clip` with frames (T, 3, H, W) in [0, 1], masks (T, 1, H, W)
        bool, ``foreground_affine`` (T, 2, 3) float64 (object coordinates -> pixels of frame t) and
        ``background_affine`` (T, 2, 3) float64 (background world coordinates -> pixels).
    """
    frames = require_positive_int("frames", frames)
    supersample = require_positive_int("supersample", supersample)
    if isinstance(size, int) and not isinstance(size, bool):
        h = w = require_positive_int("size", size, minimum=16)
    elif isinstance(size, (tuple, list)) and len(size) == 2:
        h = require_positive_int("size[0]", size[0], minimum=16)
        w = require_positive_int("size[1]", size[1], minimum=16)
    else:
        raise TypeError(f"size must be an int or (height, width), got {size!r}")
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
    if not 0 < object_size < 0.5:
        raise ValueError(f"object_size must be in (0, 0.5), got {object_size}")

    rng = np.random.default_rng(seed)
    side = min(h, w)
    radius_px = object_size * side
    scene = _Scene(rng, radius_px, h, w)

    # Motion: the centre travels along a gently curved path inside the frame, the object turns by
    # rotation_deg and breathes in size by scale_change; the camera pans along a random direction.
    direction = rng.uniform(0, 2 * math.pi)
    start = np.array([w / 2, h / 2]) - 0.5 * travel * side * np.array(
        [math.cos(direction), math.sin(direction)]
    )
    end = np.array([w / 2, h / 2]) + 0.5 * travel * side * np.array(
        [math.cos(direction), math.sin(direction)]
    )
    bend = rng.uniform(-0.06, 0.06) * side * np.array([-math.sin(direction), math.cos(direction)])
    theta0 = rng.uniform(0, 2 * math.pi)
    spin = math.radians(rotation_deg) * (1 if rng.uniform() < 0.5 else -1)
    scale_phase = rng.uniform(0, math.pi)
    pan_dir = rng.uniform(0, 2 * math.pi)
    pan = 0.1 * side * np.array([math.cos(pan_dir), math.sin(pan_dir)]) if camera_motion else 0

    fg_affine = np.zeros((frames, 2, 3))
    bg_affine = np.zeros((frames, 2, 3))
    ss = supersample
    # Sample positions: every pixel's ss x ss stratified sub-samples, in pixel coordinates.
    offs = (np.arange(ss) + 0.5) / ss
    xs = (np.arange(w)[:, None] + offs[None, :]).reshape(-1)
    ys = (np.arange(h)[:, None] + offs[None, :]).reshape(-1)
    PX, PY = np.meshgrid(xs, ys)
    static_bg = None if camera_motion else scene.background_colour(xs, ys)
    out = np.zeros((frames, h, w, 3))
    cover = np.zeros((frames, h, w))
    for t in range(frames):
        tau = t / max(frames - 1, 1)
        centre = start + (end - start) * tau + bend * math.sin(math.pi * tau)
        ang = theta0 + spin * tau
        scale = radius_px * (1 + scale_change * math.sin(math.pi * tau + scale_phase))
        rot = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
        fg_affine[t, :, :2] = scale * rot
        fg_affine[t, :, 2] = centre
        cam = np.asarray(pan * (tau - 0.5)) if camera_motion else np.zeros(2)
        bg_affine[t, :, :2] = np.eye(2)
        bg_affine[t, :, 2] = -cam
        col = (
            static_bg.copy()
            if static_bg is not None
            else scene.background_colour(xs + cam[0], ys + cam[1])
        )
        # Object coordinates A_t^-1 p, evaluated only for samples inside the unit disc.
        inv = np.linalg.inv(fg_affine[t, :, :2])
        dx, dy = PX - centre[0], PY - centre[1]
        u = inv[0, 0] * dx + inv[0, 1] * dy
        v = inv[1, 0] * dx + inv[1, 1] * dy
        near = u * u + v * v <= 1.0
        inside, obj_col = scene.object_colour(u[near], v[near])
        hit = np.zeros_like(near)
        hit[near] = inside
        col[hit] = obj_col[inside]
        out[t] = col.reshape(h, ss, w, ss, 3).mean(axis=(1, 3))
        cover[t] = hit.reshape(h, ss, w, ss).mean(axis=(1, 3))

    frames_t = torch.from_numpy(np.clip(out, 0, 1)).permute(0, 3, 1, 2).to(dtype).contiguous()
    masks_t = torch.from_numpy(cover >= 0.5)[:, None].contiguous()
    name = f"synthetic(frames={frames}, size={size}, seed={seed}, camera_motion={camera_motion})"
    return Clip(
        frames=frames_t,
        masks=masks_t,
        fps=fps,
        source=name,
        foreground_affine=torch.from_numpy(fg_affine),
        background_affine=torch.from_numpy(bg_affine),
    )

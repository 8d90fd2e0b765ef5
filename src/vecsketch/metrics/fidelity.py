"""Does the sketch depict the object: chamfer distance to its edges, and CLIP similarity.

Chamfer fidelity, per frame t, with S_t the sketch's ink pixels (ink > ``ink_threshold``), E_t
OpenCV Canny edges of the input frame inside dilate(mask_t), d_X(p) the Euclidean distance from
pixel centre p to the nearest pixel of X (``scipy.ndimage.distance_transform_edt``) truncated at
``max_distance``:

    s2e_t = mean_{p in S_t} d_E(p)       (precision: is every stroke on an edge?)
    e2s_t = mean_{q in E_t} d_S(q)       (recall: is every edge drawn?)
    chamfer_t = (s2e_t + e2s_t) / 2      (pixels)

CLIP similarity: cosine of the CLIP image embeddings of sketch frame t and input frame t.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from vecsketch._checks import describe, require_tensor, same_device
from vecsketch._opencv import require_cv2
from vecsketch.metrics.region import (
    DEFAULT_DILATE,
    check_frames,
    dilate_masks,
    ink,
    require_dilate,
)
from vecsketch.video import Clip

#: Canny hysteresis thresholds on 8-bit grey frames (OpenCV's usual pair).
DEFAULT_CANNY = (100, 200)


def _check_canny(canny: object) -> tuple[float, float]:
    if (
        not isinstance(canny, tuple | list)
        or len(canny) != 2
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in canny)
    ):
        raise TypeError(f"canny must be a pair (low, high) of numbers, got {describe(canny)}")
    low, high = float(canny[0]), float(canny[1])
    if not 0 <= low <= high:
        raise ValueError(f"canny must satisfy 0 <= low <= high, got {tuple(canny)}")
    return low, high


def _clip_parts(clip: object, name: str = "clip") -> tuple[torch.Tensor, torch.Tensor | None]:
    if isinstance(clip, Clip):
        return clip.frames, clip.masks
    if isinstance(clip, torch.Tensor):
        return check_frames(name, clip), None
    raise TypeError(f"{name} must be a vecsketch.video.Clip or frames (T, 3, H, W), got "
                    f"{describe(clip)}")  # fmt: skip


def canny_edges(
    frames: torch.Tensor | Clip,
    *,
    canny: tuple[float, float] = DEFAULT_CANNY,
    masks: torch.Tensor | None = None,
    dilate: int = DEFAULT_DILATE,
    blur: float = 0.0,
) -> torch.Tensor:
    """OpenCV Canny edges of every frame, optionally kept only inside dilated masks.

    Args:
        frames: a :class:`~vecsketch.video.Clip` (its masks are used unless ``masks`` is given)
            or (T, 3, H, W) float in [0, 1].
        canny: (low, high) hysteresis thresholds on the 8-bit luma (:func:`vecsketch.imaging.luma`).
        masks: (T, 1, H, W) bool; None (and no clip masks): edges everywhere.
        dilate: grow the masks by this many pixels, so the silhouette's own edge is kept.
        blur: Gaussian sigma in pixels applied before Canny (0: none).

    Returns:
        (T, 1, H, W) bool on the device of the frames.
    """
    cv2 = require_cv2("edge detection")
    x, clip_masks = _clip_parts(frames, "frames")
    x = check_frames("frames", x)
    low, high = _check_canny(canny)
    dilate = require_dilate("dilate", dilate)
    if isinstance(blur, bool) or not (isinstance(blur, int | float) and blur >= 0):
        raise ValueError(f"blur must be a Gaussian sigma >= 0 pixels, got {blur!r}")
    masks = clip_masks if masks is None else masks
    grey = (1.0 - ink(x.detach())).to("cpu", torch.float64)  # OpenCV needs host memory
    grey_u8 = (grey[:, 0] * 255.0 + 0.5).floor().clamp(0, 255).to(torch.uint8).numpy()
    out = np.zeros(grey_u8.shape, dtype=bool)
    for t, g in enumerate(grey_u8):
        if blur > 0:
            g = cv2.GaussianBlur(g, (0, 0), float(blur))
        out[t] = cv2.Canny(g, low, high) > 0
    edges = torch.from_numpy(out)[:, None].to(x.device)
    if masks is not None:
        if masks.dtype != torch.bool or tuple(masks.shape) != tuple(edges.shape):
            raise ValueError(
                f"masks must be a {tuple(edges.shape)} bool tensor, got {describe(masks)}"
            )
        same_device("masks", masks, "frames", x)
        edges = edges & dilate_masks(masks, dilate)
    return edges


@dataclass
class FidelityResult:
    """Chamfer fidelity in pixels (see the module docstring); lower is better.

    - ``mean``: mean of ``per_frame``.
    - ``per_frame``: (T,) float64 symmetric chamfer distance.
    - ``sketch_to_edge``, ``edge_to_sketch``: (T,) float64 the two one-sided terms.
    - ``mean_sketch_to_edge``, ``mean_edge_to_sketch``: their means.
    - ``edge_recall``: (T,) float64 fraction of the object's edge pixels within
      ``recall_radius`` pixels of ink (1 where a frame has no edge pixel); higher is better.
    - ``mean_edge_recall``: its mean.
    - ``worst_edge_recall``: its minimum over frames (issue 16: the worst frame counts as much
      as the mean).
    """

    mean: float
    per_frame: torch.Tensor
    sketch_to_edge: torch.Tensor
    edge_to_sketch: torch.Tensor
    mean_sketch_to_edge: float
    mean_edge_to_sketch: float
    edge_recall: torch.Tensor | None = None
    mean_edge_recall: float = float("nan")
    worst_edge_recall: float = float("nan")


def _distance_to(mask: np.ndarray, cap: float) -> np.ndarray:
    """Distance from every pixel centre to the nearest True pixel of ``mask`` (H, W), capped."""
    from scipy.ndimage import distance_transform_edt

    if not mask.any():
        return np.full(mask.shape, cap)
    return np.minimum(distance_transform_edt(~mask), cap)


def edge_recall_from_masks(
    sketch: torch.Tensor, edges: torch.Tensor, *, radius: float = 3.0
) -> torch.Tensor:
    """Fraction of ``edges`` pixels within ``radius`` pixels (centre to centre) of a ``sketch``
    pixel, per frame, for bool (T, 1, H, W) sets: (T,) CPU float64; 1 where a frame has no edge
    pixel (nothing to recall), 0 where it has edges but no ink."""
    if sketch.shape != edges.shape or sketch.dim() != 4:
        raise ValueError(
            f"sketch and edges must be bool (T, 1, H, W) of one shape, got {describe(sketch)} "
            f"and {describe(edges)}"
        )
    if isinstance(radius, bool) or not isinstance(radius, (int, float)) or not radius >= 0:
        raise ValueError(f"radius must be a number of pixels >= 0, got {radius!r}")
    out = []
    for s, e in zip(sketch[:, 0].cpu().numpy(), edges[:, 0].cpu().numpy(), strict=True):
        if not e.any():
            out.append(1.0)
        elif not s.any():
            out.append(0.0)
        else:
            out.append(float((_distance_to(s, math.inf)[e] <= radius + 1e-9).mean()))
    return torch.tensor(out, dtype=torch.float64)


def chamfer_from_masks(
    sketch: torch.Tensor, edges: torch.Tensor, *, max_distance: float | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """One-sided chamfer terms between bool pixel sets (T, 1, H, W): ``(s2e (T,), e2s (T,))``.

    Both are ``max_distance`` (default: the image diagonal) in a frame where exactly one of the
    sets is empty, and 0 where both are. CPU float64 results (SciPy).
    """
    if sketch.shape != edges.shape or sketch.dim() != 4:
        raise ValueError(
            f"sketch and edges must be bool (T, 1, H, W) of one shape, got {describe(sketch)} "
            f"and {describe(edges)}"
        )
    h, w = sketch.shape[-2:]
    cap = math.hypot(h, w) if max_distance is None else float(max_distance)
    if not cap > 0:
        raise ValueError(f"max_distance must be > 0 pixels, got {max_distance!r}")
    s_np = sketch[:, 0].cpu().numpy()
    e_np = edges[:, 0].cpu().numpy()
    s2e, e2s = [], []
    for s, e in zip(s_np, e_np, strict=True):
        if not s.any() and not e.any():
            s2e.append(0.0)
            e2s.append(0.0)
        elif not s.any() or not e.any():
            # One set is empty: nothing drawn, or drawing where the object has no edge at all;
            # the worst score, not an undefined mean.
            s2e.append(cap)
            e2s.append(cap)
        else:
            s2e.append(float(_distance_to(e, cap)[s].mean()))
            e2s.append(float(_distance_to(s, cap)[e].mean()))
    return torch.tensor(s2e, dtype=torch.float64), torch.tensor(e2s, dtype=torch.float64)


def chamfer_fidelity(
    sketch_frames: torch.Tensor,
    clip: Clip | torch.Tensor,
    *,
    canny: tuple[float, float] = DEFAULT_CANNY,
    dilate: int = DEFAULT_DILATE,
    ink_threshold: float = 0.5,
    blur: float = 0.0,
    max_distance: float | None = None,
    masks: torch.Tensor | None = None,
    recall_radius: float = 3.0,
) -> FidelityResult:
    """Symmetric chamfer distance (pixels) between the sketch's ink and the object's edges.

    Args:
        sketch_frames: (T, 3, H, W) or (T, 1, H, W) float in [0, 1].
        clip: the input :class:`~vecsketch.video.Clip` (its masks restrict the edges), or its
            frames (T, 3, H, W) (then ``masks`` or the whole frame).
        canny: (low, high) Canny thresholds (see :func:`canny_edges`).
        dilate: grow the masks by this many pixels before keeping edges.
        ink_threshold: a sketch pixel is ink when ``1 - luma > ink_threshold``.
        blur: Gaussian sigma before Canny.
        max_distance: truncate distances here (robust to a few far outliers); default the
            image diagonal (no truncation).
        masks: (T, 1, H, W) bool, overriding the clip's.
        recall_radius: an edge pixel is recalled when ink lies within this many pixels.

    Returns:
        a :class:`FidelityResult` of CPU float64 tensors (with the mean and the worst-frame
        edge recall). 0 when the sketch's ink is exactly the
        edge set; a sketch shifted by d px from straight edges perpendicular to the shift scores
        d.
    """
    frames = check_frames("sketch_frames", sketch_frames)
    video, clip_masks = _clip_parts(clip)
    if tuple(video.shape[-2:]) != tuple(frames.shape[-2:]) or video.shape[0] != frames.shape[0]:
        raise ValueError(
            f"sketch_frames {tuple(frames.shape)} and the clip's frames {tuple(video.shape)} must "
            "have the same number of frames and size"
        )
    if not (isinstance(ink_threshold, int | float) and 0 <= ink_threshold < 1):
        raise ValueError(f"ink_threshold must be in [0, 1), got {ink_threshold!r}")
    same_device("sketch_frames", frames, "clip.frames", video)
    edges = canny_edges(video, canny=canny, masks=masks if masks is not None else clip_masks,
                        dilate=dilate, blur=blur)  # fmt: skip
    drawn = ink(frames.detach()) > ink_threshold
    s2e, e2s = chamfer_from_masks(drawn, edges, max_distance=max_distance)
    recall = edge_recall_from_masks(drawn, edges, radius=recall_radius)
    per = 0.5 * (s2e + e2s)
    return FidelityResult(
        mean=float(per.mean()),
        per_frame=per,
        sketch_to_edge=s2e,
        edge_to_sketch=e2s,
        mean_sketch_to_edge=float(s2e.mean()),
        mean_edge_to_sketch=float(e2s.mean()),
        edge_recall=recall,
        mean_edge_recall=float(recall.mean()),
        worst_edge_recall=float(recall.min()),
    )


_INK_FLOOR = 1e-4

#: The on-object region's growth in pixels (#10: 97 % of the ink within the mask grown by 8 px).
DEFAULT_ON_OBJECT_DILATE = 8


@dataclass
class OnObjectResult:
    """Share of the sketch's ink on the object (higher is better).

    - ``per_frame``: (T,) float64 ink inside the grown mask / all ink (1 for a frame with no ink).
    - ``mean``, ``worst``: its mean and minimum over frames; ``worst_frame`` the index of the
      minimum.
    """

    per_frame: torch.Tensor
    mean: float
    worst: float
    worst_frame: int


def on_object(
    sketch_frames: torch.Tensor,
    masks: torch.Tensor | Clip,
    *,
    dilate: int = DEFAULT_ON_OBJECT_DILATE,
) -> OnObjectResult:
    """How much of the sketch's ink lies on the object: ink mass inside the masks grown by
    ``dilate`` pixels over the whole ink mass, per frame.

    Args:
        sketch_frames: (T, 3, H, W) or (T, 1, H, W) float in [0, 1].
        masks: (T, 1, H, W) bool foreground masks, or a :class:`~vecsketch.video.Clip` with masks.
        dilate: pixels the masks grow by (outline strokes sit on the silhouette and spill past).
    Returns:
        an :class:`OnObjectResult`. A stroke left behind on empty paper when the object moves
        away lowers its frame's share by its ink.
    """
    frames = check_frames("sketch_frames", sketch_frames)
    if isinstance(masks, Clip):
        if masks.masks is None:
            raise ValueError("on_object needs masks: the clip has none")
        masks = masks.masks
    require_tensor("masks", masks)
    want = (frames.shape[0], 1, frames.shape[2], frames.shape[3])
    if masks.dtype != torch.bool or tuple(masks.shape) != want:
        raise ValueError(f"masks must be a {want} bool tensor, got {describe(masks)}")
    same_device("masks", masks, "sketch_frames", frames)
    dilate = require_dilate("dilate", dilate)
    region = dilate_masks(masks, dilate).to(torch.float64)
    mass = ink(frames.detach()).to(torch.float64)
    # White paper's luma rounds to 1 +- 1e-7 (float32): that is not ink. 1e-4 is far below
    # the faintest visible ink (1/255).
    mass = torch.where(mass > _INK_FLOOR, mass, torch.zeros_like(mass))
    total = mass.flatten(1).sum(1)
    inside = (mass * region).flatten(1).sum(1)
    share = torch.where(total > 0, inside / total.clamp(min=1e-300), torch.ones_like(total)).cpu()
    worst = int(share.argmin())
    return OnObjectResult(share, float(share.mean()), float(share[worst]), worst)


def _to_tower_input(images: torch.Tensor, resolution: int) -> torch.Tensor:
    if images.shape[1] == 1:
        images = images.expand(-1, 3, -1, -1)
    if tuple(images.shape[-2:]) != (resolution, resolution):
        down = images.shape[-1] > resolution or images.shape[-2] > resolution
        # Antialiased when shrinking: 1-px lines must not alias away.
        images = F.interpolate(images, size=(resolution, resolution), mode="bilinear",
                               align_corners=False, antialias=down)  # fmt: skip
    from vecsketch.clip import normalize

    return normalize(images.clamp(0.0, 1.0))


def clip_similarity(
    sketch_frames: torch.Tensor,
    frames: torch.Tensor | Clip,
    tower: torch.nn.Module,
    *,
    batch: int = 16,
) -> torch.Tensor:
    """Cosine similarity of CLIP image embeddings of each sketch frame and its input frame.

    Args:
        sketch_frames: (T, 3, H, W) or (T, 1, H, W) float in [0, 1].
        frames: (T, 3, H, W) float in [0, 1] or a :class:`~vecsketch.video.Clip` (any H x W:
            both are resized, bilinearly and antialiased, to the tower's ``input_resolution``
            square, then :func:`vecsketch.clip.normalize`-d).
        tower: a CLIP visual tower (``vecsketch.clip.load_visual`` for meaningful numbers;
            a random-init tower only exercises the plumbing), on the images' device.
        batch: frames per tower call.

    Returns:
        (T,) cosine similarities in [-1, 1], dtype of ``sketch_frames``, on its device.
    """
    sk = check_frames("sketch_frames", sketch_frames)
    video, _ = _clip_parts(frames, "frames")
    video = check_frames("frames", video)
    if video.shape[0] != sk.shape[0]:
        raise ValueError(f"sketch_frames has {sk.shape[0]} frames but frames has {video.shape[0]}")
    if not isinstance(tower, torch.nn.Module) or not hasattr(tower, "input_resolution"):
        raise TypeError(
            f"tower must be a CLIP visual tower (vecsketch.clip.create_visual / load_visual), "
            f"got {describe(tower)}"
        )
    same_device("frames", video, "sketch_frames", sk)
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be an int >= 1, got {batch!r}")
    r = int(getattr(tower, "input_resolution"))  # noqa: B009 - checked above; typed as any Module
    out = []
    with torch.no_grad():
        for i in range(0, sk.shape[0], batch):
            a = tower(_to_tower_input(sk[i : i + batch], r))
            b = tower(_to_tower_input(video[i : i + batch], r))
            out.append(F.cosine_similarity(a, b, dim=-1, eps=1e-12).clamp(-1.0, 1.0))
    return torch.cat(out).to(sk.dtype)

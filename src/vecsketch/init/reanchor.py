"""Re-anchoring: move strokes that no longer draw anything useful to contours nobody draws.

Strokes are tied to the object's surface from frame to frame, but what a sketch shows is its
contours, and those slide over the surface as the object turns: after a half turn, strokes that
traced the near side's outline sit inside the body, while the far side's outline, now in view,
has no stroke. The optimisation cannot fix that locally (every move of such a stroke fights the
temporal terms in all frames at once). Re-anchoring fixes it globally, between steps: a stroke
whose samples lie far from every contour in most frames is replaced by a new stroke on an
uncovered contour, tracked to every frame along the motion (:func:`~vecsketch.init.track_strokes`)
- the same stroke index in every frame, so the replacement itself never flickers.

With ``T`` frames, contour maps ``C_t``, their distance fields ``D_t`` and the sketch's ink:

- the *usefulness* of stroke n is ``u_n = median_t mean_j D_t(c_n^t(s_j))`` (pixels from the
  nearest contour, J samples along the stroke);
- strokes with ``u_n > threshold`` are candidates, the worst ``max_fraction`` of N at most;
- each is re-seeded at an uncovered contour pixel (contour pixels farther than ``radius`` from
  ink): a frame drawn with probability proportional to its uncovered contour pixels, then one
  of them uniformly, both from the caller's generator; a straight stroke along the contour's
  tangent there (the neighbourhood it will draw is then taken off the uncovered set).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from vecsketch._checks import describe, require_float, require_shape, require_tensor
from vecsketch.bezier import evaluate
from vecsketch.contours import contour_map, distance_to_region
from vecsketch.flow import sample_bilinear

__all__ = [
    "ReanchorResult",
    "stroke_usefulness",
    "uncovered_contours",
    "reanchor_strokes",
    "Contours",
    "ReanchorPolicy",
]


def stroke_usefulness(points: torch.Tensor, distance: torch.Tensor, *, samples: int = 8) -> torch.Tensor:
    """Median over frames of each stroke's mean distance (pixels) to the nearest contour.

    Args:
        points: (T, N, 4, 2) control points, pixels.
        distance: (T, 1, H, W) distance to the contours (e.g.
            :func:`~vecsketch.contours.distance_to_region` of the contour maps).
        samples: samples per stroke, ends included.
    Returns:
        (N,) pixels (lower is more useful), in points' dtype.
    """
    points = require_float("points", require_tensor("points", points))
    require_shape("points", points, (None, None, 4, 2), "(T, N, 4, 2)")
    t_count, n = points.shape[:2]
    if distance.shape[0] != t_count:
        raise ValueError(f"distance has {distance.shape[0]} frames, points {t_count}")
    s = torch.linspace(0, 1, samples, dtype=points.dtype, device=points.device)
    xy = evaluate(points.detach(), s).reshape(t_count, -1, 2)
    d = sample_bilinear(distance.to(points.dtype), xy)[..., 0].reshape(t_count, n, samples)
    return d.mean(-1).median(dim=0).values


def uncovered_contours(contours: torch.Tensor, ink: torch.Tensor, *, radius: float = 3.0) -> torch.Tensor:
    """Contour pixels farther than ``radius`` pixels from any ink pixel (ink > 0.5).

    Args:
        contours: (T, 1, H, W) in {0, 1}.
        ink: (T, 1, H, W) in [0, 1] (1 - luma of the rendered sketch).
    Returns:
        (T, 1, H, W) bool.
    """
    near = distance_to_region(ink > 0.5) <= radius
    empty = ~(ink > 0.5).flatten(1).any(1)  # a frame without ink covers nothing
    near[empty] = False
    return (contours > 0.5) & ~near.to(contours.device)


@dataclass
class ReanchorResult:
    """What :func:`reanchor_strokes` did: the new points and which strokes moved (and why)."""

    points: torch.Tensor  # (T, N, 4, 2)
    replaced: torch.Tensor  # (K,) int64 stroke indices
    usefulness: torch.Tensor  # (N,) before re-anchoring, pixels
    source_frames: torch.Tensor  # (K,) frame each new stroke was seeded in


def reanchor_strokes(
    points: torch.Tensor,
    *,
    contours: torch.Tensor,
    distance: torch.Tensor,
    ink: torch.Tensor,
    motion: object,
    length: float,
    threshold: float = 3.0,
    max_fraction: float = 0.25,
    radius: float = 3.0,
    generator: torch.Generator | None = None,
) -> ReanchorResult:
    """Replace the least useful strokes by strokes on uncovered contours (module docstring).

    Args:
        points: (T, N, 4, 2) control points, pixels.
        contours: (T, 1, H, W) contour maps in {0, 1} (:func:`~vecsketch.contours.contour_map`).
        distance: (T, 1, H, W) distance to those contours.
        ink: (T, 1, H, W) ink of the current sketch.
        motion: the :class:`~vecsketch.motion.Motion` that carries a new stroke from its seed
            frame to every other frame (:func:`~vecsketch.init.track_strokes`).
        length: new strokes' length in pixels.
        threshold: strokes farther than this from the contours (median over frames) move.
        max_fraction: at most this share of the strokes move per call.
        radius: ink within this distance covers a contour pixel.
        generator: a CPU ``torch.Generator`` for the choice of frames and pixels.
    Returns:
        a :class:`ReanchorResult` (points is a new tensor; the input is not modified).
    """
    from vecsketch.init.strokes import contour_tangents, tangent_strokes
    from vecsketch.init.tracking import track_strokes

    points = require_float("points", require_tensor("points", points))
    require_shape("points", points, (None, None, 4, 2), "(T, N, 4, 2)")
    if not (0.0 <= max_fraction <= 1.0):
        raise ValueError(f"max_fraction must be in [0, 1], got {max_fraction!r}")
    if not (isinstance(length, (int, float)) and math.isfinite(length) and length > 0):
        raise ValueError(f"length must be a positive number of pixels, got {describe(length)}")
    t_count, n = points.shape[:2]
    useful = stroke_usefulness(points, distance)
    out = points.detach().clone()
    limit = int(max_fraction * n)
    order = torch.argsort(useful, descending=True)
    bad = order[useful[order] > threshold][:limit]
    if bad.numel() == 0:
        empty = torch.zeros(0, dtype=torch.long)
        return ReanchorResult(out, empty, useful, empty)
    todo = uncovered_contours(contours, ink, radius=radius).cpu()
    per_frame = todo.flatten(1).sum(1).to(torch.float64)
    if float(per_frame.sum()) == 0:  # every contour is drawn: nowhere better to go
        empty = torch.zeros(0, dtype=torch.long)
        return ReanchorResult(out, empty, useful, empty)
    h, w = contours.shape[-2:]
    chosen_frames, starts = [], []
    for _ in range(bad.numel()):
        t = int(torch.multinomial(per_frame, 1, generator=generator))
        pix = todo[t, 0].flatten().nonzero().flatten()
        k = int(pix[torch.randint(0, pix.numel(), (1,), generator=generator)])
        chosen_frames.append(t)
        starts.append(((k % w) + 0.5, (k // w) + 0.5))
        # what this stroke will draw no longer needs another: clear its neighbourhood
        y0, x0 = k // w, k % w
        r = max(int(length / 2), 1)
        todo[t, 0, max(y0 - r, 0) : y0 + r + 1, max(x0 - r, 0) : x0 + r + 1] = False
        per_frame[t] = float(todo[t].sum())
        if float(per_frame.sum()) == 0:
            break
    bad = bad[: len(starts)]
    frames = torch.tensor(chosen_frames, dtype=torch.long, device=points.device)
    xy = torch.tensor(starts, dtype=points.dtype, device=points.device)
    tangents = contour_tangents(contours.to(points.device), frames, xy)
    new = tangent_strokes(xy, tangents, length)  # (K, 4, 2) in their source frames
    tracked, _ = track_strokes(new, frames, motion)
    out[:, bad.to(points.device)] = tracked.to(out.dtype)
    return ReanchorResult(out, bad.cpu(), useful, frames.cpu())


@dataclass
class Contours:
    """The targets' contour maps and their distance fields, computed once per run (the
    initialisation, the re-anchoring, the visibility fade and the weights-free edge loss read
    them).

    Attributes:
        maps: (T, 1, H, W) float contour maps in {0, 1}.
        distance: (T, 1, H, W) float pixels from the nearest contour pixel.
        target: what the maps are (``SketchConfig.contour_target``): ``"contours"``, ``"hed"``
            or ``"hed_soft"``.
        soft: (T, 1, H, W) HED's soft edge map (the HED targets), else None.
    """

    maps: torch.Tensor
    distance: torch.Tensor
    target: str = "contours"
    soft: torch.Tensor | None = None

    @classmethod
    def of(
        cls,
        targets: torch.Tensor,
        masks: torch.Tensor | None = None,
        *,
        target: str = "contours",
        model=None,
    ) -> Contours:
        """The contours of ``targets`` (T, 3, H, W) in [0, 1] (the object's silhouette and main
        edges; ``masks`` (T, 1, H, W) bool or None): the one place a run decides which map
        its consumers read.

        Args:
            target: ``"contours"`` (:func:`~vecsketch.contours.contour_map`, Canny) or
                ``"hed"`` / ``"hed_soft"`` (:func:`~vecsketch.contours.hed_maps`: HED's 1-px
                contours plus the silhouette, and the soft map in ``soft``).
            model: an :class:`~vecsketch.edges.HED` on the targets' device and dtype for the
                HED targets (None: :func:`~vecsketch.edges.load_hed`).

        Example:
            >>> from vecsketch.data import synthetic_clip
            >>> from vecsketch.init.reanchor import Contours
            >>> clip = synthetic_clip(frames=2, size=32)
            >>> c = Contours.of(clip.frames, clip.masks)
            >>> tuple(c.maps.shape), bool((c.distance[c.maps > 0.5] == 0).all())
            ((2, 1, 32, 32), True)
        """
        from vecsketch.contours import CONTOUR_TARGETS, hed_maps

        if target not in CONTOUR_TARGETS:
            raise ValueError(f"target must be one of {list(CONTOUR_TARGETS)}, got {target!r}")
        soft = None
        if target == "contours":
            maps = contour_map(targets, masks)
        else:
            maps, soft = hed_maps(targets, masks, model=model)
        return cls(maps, distance_to_region(maps > 0.5).to(targets.device), target, soft)


class ReanchorPolicy:
    """When and how a run re-anchors its strokes: every ``reanchor_every`` main steps until
    ``reanchor_until`` of them, at most ``reanchor_fraction`` of the strokes
    (:func:`reanchor_strokes`), with the sketch's ink rendered when it is due.

    Args:
        config: a :class:`~vecsketch.SketchConfig` (the ``reanchor_*`` settings, the stroke
            length of a new stroke).
        contours: the run's :class:`Contours`.
        motion: the clip's :class:`~vecsketch.motion.Motion` (new strokes are tracked along it).
        widths: (T, N) widths to render the ink with; colors: (N, 4) RGBA.
        process_group: distributed, every process continues from rank 0's choice.

    Calling it, ``policy(points, optimizer, step, total, generator)``, moves the strokes in
    place when it is due, clears their Adam moments and returns how many moved;
    ``policy.log`` lists every move (``{"step": s, "moved": [indices]}``).

    Example:
        >>> from vecsketch import SketchConfig
        >>> from vecsketch.init.reanchor import ReanchorPolicy
        >>> ReanchorPolicy.is_due(SketchConfig(reanchor_every=50), 100, 500)
        True
    """

    def __init__(self, config, contours: Contours, motion, widths, colors, process_group=None):
        self.config, self.group = config, process_group
        self.motion, self.widths, self.colors = motion, widths, colors
        self.contours = contours
        self.size = contours.maps.shape[-2:]
        self.log: list[dict] = []

    @staticmethod
    def is_due(config, step: int, total: int) -> bool:
        """Whether the policy acts before main step ``step`` of ``total``."""
        c = config
        return step > 0 and step % c.reanchor_every == 0 and step <= c.reanchor_until * total

    def __call__(self, points, opt, step: int, total: int, g: torch.Generator) -> int:
        from vecsketch.config import new_stroke_length
        from vecsketch.imaging import ink
        from vecsketch.raster import render_strokes

        if not self.is_due(self.config, step, total):
            return 0
        c = self.config
        h, w = self.size
        with torch.no_grad():
            drawn = render_strokes(points.detach(), self.widths,
                                   self.colors.expand(points.shape[0], -1, -1), height=h, width=w)
            res = reanchor_strokes(points.detach(), contours=self.contours.maps,
                                   distance=self.contours.distance, ink=ink(drawn),
                                   motion=self.motion, length=new_stroke_length(c, h, w),
                                   max_fraction=c.reanchor_fraction, generator=g)  # fmt: skip
            new = res.points
            if self.group is not None:  # every process continues from rank 0's choice
                from vecsketch.distributed import broadcast_tensors

                new = new.contiguous().clone()
                broadcast_tensors([new], self.group)
            points.copy_(new)
            idx = res.replaced.to(points.device)
            if idx.numel():
                # the moved strokes start afresh: no momentum from where they were
                for key in ("exp_avg", "exp_avg_sq"):
                    buf = opt.state.get(points, {}).get(key)
                    if buf is not None:
                        buf[:, idx] = 0
        self.log.append(dict(step=step, moved=res.replaced.tolist()))
        return int(res.replaced.numel())

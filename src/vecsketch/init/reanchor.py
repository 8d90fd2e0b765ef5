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

Strokes with lifetimes (:func:`renew_strokes`, ``SketchConfig.lifetimes``) do the same within
the clip instead of across it: where stroke n draws no contour (mean distance above
``threshold``) for at least ``min_frames`` frames in a row, frames a..b, those frames become a
new life of the index - a straight stroke on an uncovered contour of one of them, tracked along
the motion over a..b only - and the run's ``same_life`` (T, N) bool mask records the breaks
(False at a and at b + 1): the temporal terms are cut there and the visibility hides the index
at both frames of each break (:func:`~vecsketch.visibility.stroke_visibility`). The frames
outside a..b keep their marks, so a contour that appears in the middle of the clip gets strokes
from marks whose contours have gone, and the number of strokes drawn per frame stays about N.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch

from vecsketch._checks import describe, require_float, require_shape, require_tensor
from vecsketch.bezier import evaluate
from vecsketch.contours import contour_map, distance_to_region
from vecsketch.flow import sample_bilinear

if TYPE_CHECKING:
    from vecsketch.config import SketchConfig
    from vecsketch.edges import HED
    from vecsketch.motion import Motion

__all__ = [
    "ReanchorResult",
    "stroke_usefulness",
    "uncovered_contours",
    "reanchor_strokes",
    "RenewResult",
    "renew_strokes",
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


def _uncovered_pixel(todo: torch.Tensor, t: int, generator: torch.Generator | None) -> int:
    """The row-major index of one uncovered contour pixel of frame ``t``, drawn uniformly
    (re-anchoring and renewal seed their new strokes the same way)."""
    pix = todo[t, 0].flatten().nonzero().flatten()
    return int(pix[torch.randint(0, pix.numel(), (1,), generator=generator)])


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
        k = _uncovered_pixel(todo, t, generator)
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
class RenewResult:
    """What :func:`renew_strokes` did: the new points, the new ``same_life`` mask and the lives
    it began, ``lives`` (K, 4) int64 rows ``(stroke, first frame, last frame, birth frame)``."""

    points: torch.Tensor  # (T, N, 4, 2)
    same_life: torch.Tensor  # (T, N) bool
    lives: torch.Tensor  # (K, 4) int64


def idle_runs(drawn: torch.Tensor, min_frames: int) -> list[tuple[int, int, int]]:
    """``(stroke, first, last)`` of every run of at least ``min_frames`` frames in a row in
    which a stroke draws nothing (``drawn`` (T, N) bool False), longest first (then by stroke
    and frame, so that the order is deterministic)."""
    runs = []
    idle = (~drawn).cpu()
    t_count = idle.shape[0]
    for n in idle.any(0).nonzero().flatten().tolist():
        col = idle[:, n].tolist()
        t = 0
        while t < t_count:
            if not col[t]:
                t += 1
                continue
            e = t
            while e + 1 < t_count and col[e + 1]:
                e += 1
            if e - t + 1 >= min_frames:
                runs.append((n, t, e))
            t = e + 1
    return sorted(runs, key=lambda r: (r[1] - r[2], r[0], r[1]))


def renew_strokes(
    points: torch.Tensor,
    *,
    same_life: torch.Tensor | None,
    contours: torch.Tensor,
    distance: torch.Tensor,
    ink: torch.Tensor,
    motion: object,
    length: float,
    threshold: float = 3.0,
    min_frames: int = 6,
    max_fraction: float = 0.25,
    radius: float = 3.0,
    generator: torch.Generator | None = None,
) -> RenewResult:
    """Give strokes a new life where they draw no contour for a while (module docstring).

    Args:
        points: (T, N, 4, 2) control points, pixels.
        same_life: (T, N) bool, True where stroke n of frame t is the mark of frame t - 1, or
            None (one life per stroke).
        contours: (T, 1, H, W) contour maps in {0, 1}; distance: (T, 1, H, W) their distance
            fields; ink: (T, 1, H, W) the current sketch's ink.
        motion: the clip's :class:`~vecsketch.motion.Motion` (a new life follows it from its
            birth frame).
        length: new strokes' length in pixels.
        threshold: a stroke whose mean distance to the contours is above this (pixels) in a
            frame draws nothing there.
        min_frames: the shortest run of such frames that becomes a new life (>= 1).
        max_fraction: at most this share of N new lives per call, rounded up (the longest
            runs first).
        radius: ink within this distance covers a contour pixel.
        generator: a CPU ``torch.Generator`` for the birth frames and pixels.
    Returns:
        a :class:`RenewResult` (new tensors; the inputs are not modified). A run with no
        uncovered contour in any of its frames keeps its mark.

    Example:
        >>> import torch
        >>> from vecsketch.init.reanchor import renew_strokes
        >>> from vecsketch.motion import Motion
        >>> T, H, W = 8, 32, 32
        >>> contours = torch.zeros(T, 1, H, W); contours[:, 0, 16, 4:28] = 1   # one line
        >>> from vecsketch.contours import distance_to_region
        >>> distance = distance_to_region(contours > 0.5)
        >>> zero, ok = torch.zeros(T - 1, 2, H, W), torch.ones(T - 1, 1, H, W, dtype=torch.bool)
        >>> still = Motion(zero, ok, zero, ok)         # nothing moves
        >>> points = torch.tensor([[4.0, 4], [8, 4], [12, 4], [16, 4]]).expand(T, 1, 4, 2).clone()
        >>> points[:4, 0, :, 1] = 16.5                 # on the line for 4 frames, then off it
        >>> res = renew_strokes(points, same_life=None, contours=contours, distance=distance,
        ...                     ink=torch.zeros(T, 1, H, W), motion=still,
        ...                     length=8.0, min_frames=3, generator=torch.Generator().manual_seed(0))
        >>> res.lives[:, :3].tolist(), res.same_life[:, 0].tolist()
        ([[0, 4, 7]], [True, True, True, True, False, True, True, True])
        >>> bool((res.points[4:, 0, :, 1] - 16.5).abs().max() < 1.0)    # reborn on the line
        True
    """
    from vecsketch.init.strokes import contour_tangents, tangent_strokes
    from vecsketch.init.tracking import track_strokes
    from vecsketch.visibility import contour_distance

    points = require_float("points", require_tensor("points", points))
    require_shape("points", points, (None, None, 4, 2), "(T, N, 4, 2)")
    t_count, n = points.shape[:2]
    if same_life is None:
        same_life = torch.ones(t_count, n, dtype=torch.bool, device=points.device)
    require_shape("same_life", same_life, (t_count, n), f"({t_count}, {n})")
    if not (0.0 <= max_fraction <= 1.0):
        raise ValueError(f"max_fraction must be in [0, 1], got {max_fraction!r}")
    if isinstance(min_frames, bool) or not isinstance(min_frames, int) or min_frames < 1:
        raise ValueError(f"min_frames must be an int >= 1, got {describe(min_frames)}")
    if not (isinstance(length, (int, float)) and math.isfinite(length) and length > 0):
        raise ValueError(f"length must be a positive number of pixels, got {describe(length)}")
    out = points.detach().clone()
    same = same_life.detach().clone()
    lives: list[list[int]] = []
    runs = idle_runs(contour_distance(points, distance) <= threshold, min_frames)
    runs = runs[: math.ceil(max_fraction * n)]
    todo = uncovered_contours(contours, ink, radius=radius).cpu() if runs else None
    h, w = contours.shape[-2:]
    r = max(int(length / 2), 1)
    for stroke, a, b in runs:
        assert todo is not None  # made above whenever there are runs
        per_frame = todo[a : b + 1].flatten(1).sum(1).to(torch.float64)
        if float(per_frame.sum()) == 0:
            continue  # nowhere to draw in these frames: the old mark stays (hidden)
        t = a + int(torch.multinomial(per_frame, 1, generator=generator))
        k = _uncovered_pixel(todo, t, generator)
        xy = torch.tensor([[(k % w) + 0.5, (k // w) + 0.5]], dtype=points.dtype, device=points.device)
        frame = torch.tensor([t], dtype=torch.long, device=points.device)
        new = tangent_strokes(xy, contour_tangents(contours.to(points.device), frame, xy), length)
        tracked, _ = track_strokes(new, frame, motion)  # a chain from t: frames a..b are its own
        out[a : b + 1, stroke] = tracked[a : b + 1, 0].to(out.dtype)
        same[a + 1 : b + 1, stroke] = True  # one life over a..b
        if a > 0:
            same[a, stroke] = False
        if b + 1 < t_count:
            same[b + 1, stroke] = False
        lives.append([stroke, a, b, t])
        # what this life will draw needs no other: clear around it in each of its frames
        centre = tracked[a : b + 1, 0].mean(1).cpu()
        for i, (cx, cy) in enumerate(centre.tolist()):
            x0, y0 = int(math.floor(cx)), int(math.floor(cy))
            todo[a + i, 0, max(y0 - r, 0) : max(y0 + r + 1, 0), max(x0 - r, 0) : max(x0 + r + 1, 0)] = False
    rows = torch.tensor(lives, dtype=torch.long).reshape(-1, 4)
    return RenewResult(out, same, rows)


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
        model: HED | None = None,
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

    @classmethod
    def from_maps(cls, maps: torch.Tensor) -> Contours:
        """Contour maps (T, 1, H, W) in {0, 1} made elsewhere (e.g.
        :func:`~vecsketch.atlas.atlas_contour_maps`) with their distance fields.

        Example:
            >>> import torch
            >>> from vecsketch.init.reanchor import Contours
            >>> maps = torch.zeros(1, 1, 8, 8); maps[0, 0, 4] = 1
            >>> Contours.from_maps(maps).distance[0, 0, :, 0].tolist()
            [3.5, 2.5, 1.5, 0.5, 0.0, 0.5, 1.5, 2.5]
        """
        return cls(maps, distance_to_region(maps > 0.5).to(maps.device))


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
        same_life: with ``config.lifetimes``, the run's (T, N) bool mask of lives (the one its
            temporal terms hold): instead of moving whole strokes, runs of idle frames get new
            lives (:func:`renew_strokes`) and the mask is updated in place.

    Calling it, ``policy(points, optimizer, step, total, generator)``, moves the strokes in
    place when it is due, clears their Adam moments and returns how many moved;
    ``policy.log`` lists every move (``{"step": s, "moved": [indices]}``; with lifetimes also
    ``"lives": [[stroke, first, last, birth frame], ...]``).

    Example:
        >>> from vecsketch import SketchConfig
        >>> from vecsketch.init.reanchor import ReanchorPolicy
        >>> ReanchorPolicy.is_due(SketchConfig(reanchor_every=50), 100, 500)
        True
    """

    def __init__(self, config: SketchConfig, contours: Contours, motion: Motion,
                 widths: torch.Tensor, colors: torch.Tensor, process_group: Any = None,
                 same_life: torch.Tensor | None = None) -> None:  # fmt: skip
        self.config, self.group = config, process_group
        self.same_life = same_life
        if getattr(config, "lifetimes", False) and same_life is None:
            raise ValueError("a ReanchorPolicy with config.lifetimes needs the run's same_life mask")
        self.motion, self.widths, self.colors = motion, widths, colors
        self.contours = contours
        self.size = contours.maps.shape[-2:]
        self.log: list[dict] = []

    @staticmethod
    def is_due(config: SketchConfig, step: int, total: int) -> bool:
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
            if getattr(c, "lifetimes", False):
                return self._renew(points, opt, step, g, ink(drawn))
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

    def _renew(self, points, opt, step: int, g: torch.Generator, drawn_ink) -> int:
        """The lifetimes variant of a call: new lives for runs of idle frames (in place)."""
        from vecsketch.config import new_stroke_length

        c, (h, w) = self.config, self.size
        res = renew_strokes(points.detach(), same_life=self.same_life, contours=self.contours.maps,
                            distance=self.contours.distance, ink=drawn_ink, motion=self.motion,
                            length=new_stroke_length(c, h, w), threshold=c.visibility_threshold,
                            min_frames=c.lifetime_min_frames, max_fraction=c.reanchor_fraction,
                            generator=g)  # fmt: skip
        assert self.same_life is not None  # _renew runs only with lifetimes
        new, same = res.points, res.same_life
        lives: torch.Tensor | None = res.lives
        if self.group is not None:  # every process continues from rank 0's choice
            from vecsketch.distributed import broadcast_tensors

            new, same = new.contiguous().clone(), same.to(torch.uint8).contiguous().clone()
            broadcast_tensors([new], self.group)
            broadcast_tensors([same], self.group)
            same = same.bool()
            # rank 0's lives: the moments to clear follow from where the mask changed
            lives = None
        changed = (same != self.same_life.to(same.device)) | (new != points).any(-1).any(-1)
        points.copy_(new)
        self.same_life.copy_(same.to(self.same_life.device))
        # a new life starts afresh: no momentum from the mark it replaces
        for key in ("exp_avg", "exp_avg_sq"):
            buf = opt.state.get(points, {}).get(key)
            if buf is not None:
                buf[changed.to(buf.device)] = 0
        rows = lives.tolist() if lives is not None else []
        moved = sorted({r[0] for r in rows}) if lives is not None else \
            changed.any(0).nonzero().flatten().tolist()
        self.log.append(dict(step=step, moved=moved, lives=rows))
        return len(moved)

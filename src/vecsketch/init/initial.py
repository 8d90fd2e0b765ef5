"""The initial strokes of a run: where the optimisation starts (the paper's section 3.2).

:func:`initial_strokes` composes the initialisation pieces the way a
:class:`~vecsketch.SketchConfig` asks for:

- temporally coherent (the default): N strokes sampled across the clip
  (:func:`~vecsketch.init.cross_frame_init`), carried to every frame along the motion
  (:func:`~vecsketch.init.track_strokes`, with ``track_init``) and warmed up through the atlas
  (:func:`~vecsketch.init.warmup`, ``warmup_steps``);
- frame-wise (the baseline): every frame sampled on its own (:func:`~vecsketch.init.framewise_init`);
- anchored (the next chunk of a long clip): the anchor's last frame carried to the others;

then the widths: the width rule ``sc_t = (sum_n D_n^t / max_i sum_n D_n^i)^(1/gamma)``
(:func:`~vecsketch.init.stroke_widths`) or a constant ``width``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from vecsketch.config import new_stroke_length

__all__ = ["InitialStrokes", "initial_strokes", "new_stroke_length"]


@dataclass
class InitialStrokes:
    """What :func:`initial_strokes` returns.

    Attributes:
        points: (T, N, 4, 2) control points, pixels (detached).
        widths: (T, N) widths, pixels (before any visibility fade).
        source: ``(points (N, 4, 2), frames (N,) int64)``: each stroke as sampled and the frame
            it was sampled in (None for the frame-wise baseline).
    """

    points: torch.Tensor
    widths: torch.Tensor
    source: tuple[torch.Tensor, torch.Tensor] | None


def initial_strokes(
    config: Any,
    frames: torch.Tensor,
    *,
    masks: torch.Tensor | None = None,
    atlas: Any = None,
    motion: Any = None,
    generator: torch.Generator | None = None,
    anchor: Any = None,
    progress: bool = False,
    contours: torch.Tensor | None = None,
) -> InitialStrokes:
    """The strokes a run starts from (see the module docstring).

    Args:
        config: a :class:`~vecsketch.SketchConfig` (``num_strokes``, ``init``, ``frame_wise``,
            ``warmup_steps``, the width rule's settings ...).
        frames: (T, 3, H, W) float in [0, 1].
        masks: (T, 1, H, W) bool object masks (sampling stays on the object), or None.
        atlas: the trained atlas (the warm-up maps through its ``map_foreground``); needed when
            ``warmup_steps > 0`` and not frame-wise.
        motion: the clip's :class:`~vecsketch.motion.Motion` to carry the strokes along, or
            None (the paper's copies).
        generator: random draws (on the frames' device).
        anchor: a :class:`~vecsketch.StrokeAnchor` whose last frame the strokes start from.
        progress: show a progress bar over the stages (sampling, tracking, warm-up, widths)
            and the warm-up's own bar.
        contours: (T, 1, H, W) contour maps to place ``init="contours"`` strokes on (the run's
            :class:`~vecsketch.init.Contours` maps, HED's with ``contour_target="hed"``); None:
            Canny's (:func:`~vecsketch.contours.contour_map`).
    Returns:
        an :class:`InitialStrokes`.

    Example:
        >>> import torch
        >>> from vecsketch import SketchConfig
        >>> from vecsketch.data import synthetic_clip
        >>> from vecsketch.init.initial import initial_strokes
        >>> clip = synthetic_clip(frames=3, size=32)
        >>> cfg = SketchConfig(num_strokes=5, frame_wise=True)
        >>> s = initial_strokes(cfg, clip.frames, generator=torch.Generator().manual_seed(0))
        >>> tuple(s.points.shape), tuple(s.widths.shape), s.source is None
        ((3, 5, 4, 2), (3, 5), True)
    """
    from tqdm.auto import tqdm

    from vecsketch.init.strokes import cross_frame_init, framewise_init
    from vecsketch.init.tracking import track_strokes
    from vecsketch.init.warmup import warmup

    c = config
    kw = dict(masks=masks, generator=generator, temperature=c.temperature, step=c.init_step,
              kind=c.init, length=c.stroke_length, contours=contours)  # fmt: skip
    # One bar step per stage: each stage works on all frames at once (batched), so there is no
    # finer step to count without changing the order of the random draws. The warm-up shows
    # its own bar (one step per optimisation step) beneath this one.
    stages = ["sampling"]
    if not c.frame_wise and motion is not None:
        stages.append("tracking")
    if not c.frame_wise and anchor is None and c.warmup_steps > 0:
        stages.append("warm-up")
    stages.append("widths")
    bar = tqdm(total=len(stages), desc="initial strokes", unit="stage", leave=False,
               disable=not progress)  # fmt: skip

    started: list[str] = []

    def stage(name: str) -> None:  # the previous stage is done: count it, name the next
        if started:
            bar.update()
        started.append(name)
        bar.set_postfix_str(name)

    with bar:
        stage("sampling")
        if c.frame_wise:
            points = framewise_init(frames, c.num_strokes, **kw)
            source = None
        elif anchor is not None:
            # the previous chunk's strokes, carried from the last anchored frame to the others
            last = int(anchor.frames[-1])
            src = anchor.points[-1].to(frames)
            src_frames = torch.full((src.shape[0],), last, dtype=torch.long, device=frames.device)
            if motion is not None:
                stage("tracking")
                points, _ = track_strokes(src, src_frames, motion)
            else:
                points = src[None].expand(frames.shape[0], -1, -1, -1).clone()
            points[anchor.frames.to(frames.device)] = anchor.points.to(frames)
            source = (src, src_frames)
        else:
            src, src_frames, points = cross_frame_init(frames, c.num_strokes, **kw)
            if motion is not None:
                stage("tracking")
                points, _ = track_strokes(src, src_frames, motion)
            if c.warmup_steps > 0:
                if atlas is None:
                    raise ValueError("warmup_steps > 0 needs the atlas (atlas=...): the warm-up "
                                     "maps the strokes through atlas.map_foreground")  # fmt: skip
                stage("warm-up")
                points = warmup(points, atlas.map_foreground, src, src_frames,
                                steps=c.warmup_steps, progress=progress)  # fmt: skip
            source = (src, src_frames)
        stage("widths")
        widths = _widths(c, points, generator, anchor)
        bar.update()
    return InitialStrokes(points.detach(), widths.detach(), source)


def _widths(c, points: torch.Tensor, generator, anchor) -> torch.Tensor:
    from vecsketch.init.widths import stroke_widths

    if c.width_rule and not c.frame_wise and points.shape[0] > 1:
        try:
            widths = stroke_widths(
                points, c.width, gamma=c.gamma, method=c.width_method, generator=generator
            )
        except ValueError as exc:
            if anchor is None:
                raise
            # the points came from the anchor: say so, not only what the width rule saw
            raise ValueError(f"anchor.points give strokes the width rule cannot scale: {exc} "
                             "(give the anchor distinct strokes, or width_rule=False)") from None  # fmt: skip
    else:
        widths = torch.full(
            points.shape[:2], float(c.width), dtype=points.dtype, device=points.device
        )
    if anchor is not None and anchor.widths is not None:
        idx = anchor.frames.to(points.device)
        given = anchor.widths.to(widths)
        widths = widths * (given.mean() / widths[idx].mean().clamp(min=1e-12))
        widths[idx] = given
    return widths

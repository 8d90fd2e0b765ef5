"""One optimisation step's loss and gradients, evaluated in chunks of frames.

A step's loss is a sum of terms on rendered frames (the semantic term: a mean over the step's K
frames and their views) and terms on the points alone (consistency, priors)::

    L = sum_f (1 / K) l(S_f, I_f)  +  L_points(P)

so it can be evaluated chunk by chunk: render k of the K frames, score them, backward
``(k / K) * mean_chunk`` (the graph of that chunk is freed), next chunk; the gradients add up on
the control points to exactly the whole step's (to float rounding). Peak memory then follows the
chunk (``frames_per_chunk`` frames and their views), not the step. The per-image seeds of the
:class:`~vecsketch.losses.LossContext` keep every frame's random views the same whatever chunk it
falls in.

Over several processes (``torch.distributed``) the chunks are shared out round-robin; each process
runs its own chunks, and after ``all_reduce`` of the points' gradient (sum) every process holds the
whole step's gradient (:func:`backward_step` does both with ``process_group``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from vecsketch._checks import describe, require_positive_int
from vecsketch.distributed import all_reduce_gradients, rank_world
from vecsketch.losses.base import CombinedLoss, LossContext

__all__ = ["StepResult", "frame_chunks", "backward_step"]


@dataclass
class StepResult:
    """What :func:`backward_step` did: the loss value and where the time went.

    ``total`` is the step's loss (a float, summed over every process's share when distributed),
    ``terms`` each weighted term's contribution, ``seconds`` the time of the stages
    (render, frame terms, point terms, backward, communication) in this process.
    """

    total: float = 0.0
    terms: dict[str, float] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)


def frame_chunks(count: int, frames_per_chunk: int | None) -> list[slice]:
    """Consecutive slices of ``range(count)`` of at most ``frames_per_chunk`` (None: one)."""
    if frames_per_chunk is not None:
        require_positive_int("frames_per_chunk", frames_per_chunk)
    size = count if frames_per_chunk is None else frames_per_chunk
    return [slice(i, min(i + size, count)) for i in range(0, count, max(size, 1))]


def _add(d: dict[str, float], key: str, value: float) -> None:
    d[key] = d.get(key, 0.0) + value


def backward_step(
    context: LossContext,
    *,
    frame_loss: CombinedLoss | None,
    point_loss: CombinedLoss | None,
    render: Callable[[torch.Tensor], torch.Tensor],
    targets: torch.Tensor,
    frames: torch.Tensor,
    seeds: torch.Tensor | None = None,
    frames_per_chunk: int | None = None,
    process_group: object = None,
    masks: torch.Tensor | None = None,
) -> StepResult:
    """Accumulate one step's gradients on ``context.points``, chunk by chunk.

    Args:
        context: the step's :class:`LossContext` with ``points`` (T, N, 4, 2) requiring grad
            (and any other field the terms read); ``rendered``, ``targets``, ``frames`` and
            ``seeds`` are filled in per chunk.
        frame_loss: the terms that look at rendered frames (each a mean over its images), or
            None.
        point_loss: the terms on the points alone, or None (evaluated once; on rank 0 only when
            distributed).
        render: ``render(frame_indices (k,)) -> (k, 3, H, W)`` images of those frames, built
            from ``context.points`` (so that backward reaches them).
        targets: (T, 3, H, W) target frames (indexed by ``frames``).
        frames: (K,) int64 frame indices of the step.
        seeds: (K,) int64 per-image seeds (see LossContext), or None.
        masks: (T, 1, H, W) bool object masks (indexed by ``frames``), or None.
        frames_per_chunk: frames per chunk (None: all K at once; over several processes, one
            chunk per process).
        process_group: a ``torch.distributed`` process group, ``"default"`` or ``"auto"``
            (:func:`vecsketch.distributed.resolve_process_group`) to share the chunks and sum the
            gradient over; None: this process does everything.
    Returns:
        a :class:`StepResult`. The gradients are *accumulated* into ``points.grad`` (zero them
        first).
    """
    points = context.points
    if not isinstance(points, torch.Tensor) or not points.requires_grad:
        raise ValueError(f"context.points must be a tensor that requires grad, got {describe(points)}")
    rank, world = rank_world(process_group)
    res = StepResult(seconds=dict.fromkeys(("render", "frames", "points", "backward", "reduce"), 0.0))
    k_total = int(frames.shape[0])
    if frame_loss is not None and k_total:
        if seeds is not None and seeds.shape != frames.shape:
            raise ValueError(f"seeds must have the shape of frames {tuple(frames.shape)}, got {describe(seeds)}")
        size = frames_per_chunk
        if size is None and world > 1:  # one chunk per process
            size = -(-k_total // world)
        for i, part in enumerate(frame_chunks(k_total, size)):
            if i % world != rank:
                continue
            idx = frames[part].to(points.device)
            share = (part.stop - part.start) / k_total
            t0 = time.perf_counter()
            rendered = render(idx)
            t1 = time.perf_counter()
            ctx = context.replace(rendered=rendered, targets=targets[idx], frames=idx,
                                  masks=None if masks is None else masks[idx],
                                  seeds=None if seeds is None else seeds[part])  # fmt: skip
            value = frame_loss(ctx)
            t2 = time.perf_counter()
            if value.requires_grad:
                (value * share).backward()
            res.seconds["render"] += t1 - t0
            res.seconds["frames"] += t2 - t1
            res.seconds["backward"] += time.perf_counter() - t2
            res.total += share * float(value.detach())
            for name, v in frame_loss.weighted_breakdown().items():
                _add(res.terms, name, share * v)
    if point_loss is not None and rank == 0:
        t0 = time.perf_counter()
        value = point_loss(context)
        t1 = time.perf_counter()
        if value.requires_grad:
            value.backward()
        res.seconds["points"] += t1 - t0
        res.seconds["backward"] += time.perf_counter() - t1
        res.total += float(value.detach())
        res.terms.update(point_loss.weighted_breakdown())
    if world > 1:
        t0 = time.perf_counter()
        # Every process knows every term's name (the same losses): the values travel with the
        # gradient in one collective.
        names = [n for loss in (frame_loss, point_loss) if loss is not None
                 for n, w in loss.weights.items() if w != 0.0]  # fmt: skip
        logs = torch.tensor([res.total] + [res.terms.get(n, 0.0) for n in names],
                            dtype=points.dtype, device=points.device)  # fmt: skip
        all_reduce_gradients([points], process_group, extra=[logs])
        values = logs.tolist()
        res.total, res.terms = values[0], dict(zip(names, values[1:], strict=True))
        res.seconds["reduce"] += time.perf_counter() - t0
    return res

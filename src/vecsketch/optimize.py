"""One optimisation phase of a sketch: Adam on the control points (the paper's section 3.3).

Each step of a phase draws the step's frames and one seed per frame from the run's generator,
renders those frames, evaluates the frame terms on them and the point terms on all points
(:func:`~vecsketch.losses.backward_step`: chunks of frames, a backward per chunk, gradients
summed over the processes of a distributed run), then takes one Adam step and keeps the points
within 10 % of the canvas around it::

    lr_s = lr * cosine_lr(s, total, lr_final)    (main phase; the refinement runs at lr * lr_final)
    p   <- clamp(Adam(p, grad_p sum_k w_k L_k), [-0.1 W, 1.1 W] x [-0.1 H, 1.1 H])

:func:`run_sketch_phase` runs a phase with the library's one loop
(:class:`~vecsketch.phases.PhaseRunner`: resume, checkpoints, progress, Ctrl-C/SIGTERM, every
rank stopping together), re-anchoring strokes in the main phase when the policy says so, and
records every finished step in the run's checkpointable ``state``.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch

from vecsketch.losses.base import LossContext
from vecsketch.phases import PhaseRunner, cosine_lr
from vecsketch.raster import render_strokes

if TYPE_CHECKING:
    from vecsketch.trajectory import BernsteinTrajectory

__all__ = ["StepInfo", "SketchStep", "run_sketch_phase", "snapshot"]


@dataclass
class StepInfo:
    """What a callback sees after every optimisation step."""

    phase: str  # "main" or "refine"
    step: int  # 0-based step within the phase
    losses: dict[str, float]  # weighted terms and "total"
    points: torch.Tensor  # (T, N, 4, 2), the live parameter (do not modify in place)


@dataclass
class SketchStep:
    """One optimisation step's gradients: ``step(points, s, generator, with_frames)``.

    Attributes:
        frame_loss: a :class:`~vecsketch.losses.CombinedLoss` of the frame terms, or None.
        point_loss: the same for the point terms, or None.
        targets: (T, 3, H, W) frames the sketch should resemble, in [0, 1].
        widths: (T, N) stroke widths, pixels; colors: (N, 4) RGBA.
        frames_per_step: frames rendered per step (None: all).
        frames_per_chunk: frames per backward (None: the step's frames at once).
        masks: (T, 1, H, W) bool object masks, or None.
        process_group: a ``torch.distributed`` group (each process scores its share), or None.
        atlas, motion: what the point terms that declare them read (``LossContext``).

    Calling it fills ``points.grad`` and returns ``(logs, seconds)``: the weighted terms with
    their ``"total"``, and the time of the step's stages (``render``, ``frame_terms``,
    ``point_terms``, ``backward``).

    Example:
        >>> import torch
        >>> from vecsketch.losses import CombinedLoss, StrokeShapeLoss
        >>> from vecsketch.optimize import SketchStep
        >>> points = (torch.rand(3, 2, 4, 2) * 16).requires_grad_(True)
        >>> step = SketchStep(None, CombinedLoss({"shape": StrokeShapeLoss()}),
        ...                   torch.ones(3, 3, 16, 16), torch.ones(3, 2), torch.zeros(2, 4), 2, None)
        >>> logs, seconds = step(points, 0, torch.Generator().manual_seed(0), False)
        >>> sorted(logs), points.grad.shape
        (['shape', 'total'], torch.Size([3, 2, 4, 2]))
    """

    frame_loss: Any
    point_loss: Any
    targets: torch.Tensor
    widths: torch.Tensor
    colors: torch.Tensor
    frames_per_step: int | None
    frames_per_chunk: int | None
    masks: torch.Tensor | None = None
    process_group: Any = None
    atlas: Any = None
    motion: Any = None

    def select(self, num_frames: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """The step's frames (sorted) and one seed per frame, both drawn from ``g`` (CPU)."""
        k = num_frames if self.frames_per_step is None else min(self.frames_per_step, num_frames)
        sel = torch.randperm(num_frames, generator=g)[:k].sort().values
        seeds = torch.randint(0, 2**62, (k,), generator=g)
        return sel, seeds

    def render(self, points: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        return render_strokes(points[frames], self.widths[frames],
                              self.colors.expand(len(frames), -1, -1),
                              height=self.targets.shape[2], width=self.targets.shape[3])  # fmt: skip

    def __call__(self, points, step: int, g: torch.Generator, with_frames: bool):
        from vecsketch.losses.chunked import backward_step

        frame_loss = self.frame_loss if with_frames else None
        sel, seeds = self.select(points.shape[0], g)  # drawn every step: the stream stays aligned
        ctx = LossContext(points=points, widths=self.widths, step=step, generator=g,
                          atlas=self.atlas, motion=self.motion)  # fmt: skip
        res = backward_step(ctx, frame_loss=frame_loss, point_loss=self.point_loss,
                            render=lambda idx: self.render(points, idx), targets=self.targets,
                            frames=sel, seeds=seeds, frames_per_chunk=self.frames_per_chunk,
                            process_group=self.process_group, masks=self.masks)  # fmt: skip
        sec = res.seconds
        seconds = dict(render=sec["render"], frame_terms=sec["frames"], point_terms=sec["points"],
                       backward=sec["backward"] + sec["reduce"])  # fmt: skip
        return dict(res.terms, total=res.total), seconds


def snapshot(state: dict, phase: str, done: int, points: torch.Tensor, opt: torch.optim.Optimizer,
             g: torch.Generator, history: list, trajectory: BernsteinTrajectory | None = None) -> None:
    """Record a finished step in the run's ``state`` (copies: a later interruption cannot
    corrupt them): the phase's count of finished steps, the points, Adam's state, the
    generator and the loss history (and a :class:`~vecsketch.trajectory.BernsteinTrajectory`'s
    coefficients as ``"coeffs"``)."""
    state["done"] = dict(state["done"], **{phase: done})
    state.update(points=points.detach().cpu().clone(),
                 optimizer=copy.deepcopy(opt.state_dict()), rng=g.get_state(),
                 history=list(history))  # fmt: skip
    if trajectory is not None:
        state["coeffs"] = trajectory.coeffs.detach().cpu().clone()


def run_sketch_phase(
    phase: str,
    *,
    step: SketchStep,
    points: torch.Tensor,
    optimizer: torch.optim.Optimizer,
    generator: torch.Generator,
    total: int,
    config: Any,
    state: dict,
    history: list,
    with_frames: bool,
    save: Callable[[str], None] | None = None,
    reanchor: Callable | None = None,
    callback: Callable[[StepInfo], None] | None = None,
    timings: dict | None = None,
    lead: bool = True,
    flag: Any = None,
    trajectory: Any = None,
) -> None:
    """Run the rest of one phase: steps ``state["done"][phase] .. total - 1``.

    Args:
        phase: "main" (with the frame terms, the cosine schedule and re-anchoring) or "refine"
            (the point terms alone, at the final rate), as ``with_frames`` says.
        step: the :class:`SketchStep` of the run.
        points: (T, N, 4, 2) the parameter (requires grad), updated in place.
        optimizer: its Adam; generator: the run's CPU generator (frames and seeds).
        total: the phase's number of steps.
        config: the :class:`~vecsketch.SketchConfig` (``lr``, ``lr_final``,
            ``checkpoint_every``, ``progress``).
        state: the run's checkpointable state (:func:`snapshot` after every step).
        history: the loss log; one dict is appended per step.
        save: ``save(reason)`` writes ``state`` (checkpoints and interruptions).
        reanchor: a :class:`~vecsketch.init.reanchor.ReanchorPolicy` (main phase), or None.
        callback: called with a :class:`StepInfo` after every step.
        timings: per-stage seconds of the last step go here (``step_<stage>_seconds``).
        lead: this process shows progress.
        flag: an :class:`~vecsketch.interrupt.InterruptFlag` shared by the run's phases.
        trajectory: a :class:`~vecsketch.trajectory.BernsteinTrajectory` whose coefficients
            ``optimizer`` moves (``trajectory="bernstein"``); ``points`` is then ``B @ c``, kept
            in step: each step's point gradient becomes ``B^T`` of it, the coefficients are
            clamped to the box, and re-anchored strokes are refitted. None: free points.

    Raises ``FloatingPointError`` naming the step when the loss stops being finite, and
    ``KeyboardInterrupt`` after saving when the run is stopped.
    """
    c = config
    H, W = step.targets.shape[2], step.targets.shape[3]
    lo = torch.tensor([-0.1 * W, -0.1 * H], dtype=points.dtype, device=points.device)
    hi = torch.tensor([1.1 * W, 1.1 * H], dtype=points.dtype, device=points.device)
    runner = PhaseRunner(total, first=state["done"][phase], desc=f"sketch ({phase})",
                         progress=c.progress, lead=lead, leave=False,
                         checkpoint_every=c.checkpoint_every if save else None, save=save,
                         process_group=step.process_group, device=points.device)  # fmt: skip

    def one(s: int) -> dict[str, float]:
        if with_frames and reanchor is not None:
            moved = reanchor(points, optimizer, s, total, generator)
            if moved:
                runner.write(f"step {s}: re-anchored {moved} strokes")
                if trajectory is not None:
                    log = reanchor.log  # type: ignore[attr-defined]  # a ReanchorPolicy: what it moved
                    trajectory.refit(points, torch.tensor(log[-1]["moved"]), optimizer)
        for group in optimizer.param_groups:
            group["lr"] = c.lr * (cosine_lr(s, total, c.lr_final) if with_frames else c.lr_final)
        optimizer.zero_grad(set_to_none=True)
        logs, seconds = step(points, s, generator, with_frames)
        if not math.isfinite(logs["total"]):
            raise FloatingPointError(f"the loss became {logs['total']} at {phase} step {s}: {logs}")
        t0 = time.perf_counter()
        if trajectory is not None:
            trajectory.pull_gradient(points)  # dL/dc = B^T dL/dp
        optimizer.step()
        if trajectory is not None:
            # every point is a convex combination of coefficients: they keep it in the box
            trajectory.clamp_(lo, hi)
            trajectory.write_points(points)
        else:
            with torch.no_grad():
                points.copy_(torch.maximum(torch.minimum(points, hi), lo))
        seconds["optimizer"] = time.perf_counter() - t0
        if timings is not None:
            timings.update({f"step_{k}_seconds": v for k, v in seconds.items()})
        history.append(dict(logs, phase=phase, step=s))
        snapshot(state, phase, s + 1, points, optimizer, generator, history, trajectory)  # the step is done
        return logs

    on_step = None
    if callback is not None:

        def on_step(s: int, logs) -> None:
            callback(StepInfo(phase, s, logs, points))

    runner.run(one, callback=on_step, flag=flag)

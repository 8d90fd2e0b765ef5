"""``VideoSketcher``: the paper's recipe, composed from the library's pieces (no maths of its own).

Each step is a public piece that can be called, replaced and tested on its own::

    atlas    = fit_atlas(clip, cache=...)                 the layered neural atlas (or yours)
    motion   = clip_motion(clip)                          forward-backward checked optical flow
    region   = object_region(masks, atlas)                where the object is
    strokes  = initial_strokes(config, frames, ...)       sampled, tracked, warmed up; widths
    terms    = loss_terms(config, ...)                    name -> (loss, weight), routed by
                                                          what each declares (requires)
    points   = run_sketch_phase("main", ...)              Adam on positions, re-anchoring
               run_sketch_phase("refine", ...)            the point terms alone (optional)
    widths  *= stroke_visibility(points, contours)        strokes fade where they draw nothing

With ``frame_wise=True`` it is the per-frame baseline instead: no atlas, no motion, every frame
initialised independently, no temporal terms ("frame-wise CLIPasso"; the per-frame terms -
semantic, region, shape - are the same). See docs/architecture.md for who calls whom.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import time
import warnings
import weakref
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from vecsketch import losses
from vecsketch._checks import describe
from vecsketch.atlas import AtlasConfig, LayeredAtlas, fit_atlas
from vecsketch.checkpoint import (
    check_resumable,
    check_same_input,
    input_fingerprint,
    load_checkpoint,
    save_checkpoint,
)
from vecsketch.config import SketchConfig, _require_number
from vecsketch.contours import object_region
from vecsketch.distributed import broadcast_tensors, rank_world, resolve_process_group
from vecsketch.init.initial import InitialStrokes, initial_strokes
from vecsketch.init.reanchor import Contours, ReanchorPolicy
from vecsketch.interrupt import InterruptFlag
from vecsketch.losses.base import SketchLoss
from vecsketch.losses.terms import (
    RESERVED_TERMS,
    check_requires,
    combined,
    loss_terms,
    route_terms,
)
from vecsketch.losses.terms import semantic_weight as _semantic_weight
from vecsketch.motion import Motion, clip_motion
from vecsketch.optimize import SketchStep, StepInfo, run_sketch_phase
from vecsketch.sketch_video import SketchVideo
from vecsketch.trajectory import BernsteinTrajectory
from vecsketch.video import Clip
from vecsketch.visibility import life_breaks, stroke_visibility

__all__ = ["SketchConfig", "VideoSketcher", "StepInfo", "StrokeAnchor", "clip_motion"]

#: Settings that may change between an interrupted run and its resumption: the budgets and how
#: it is shown. clip_weights may change too when the architecture stays (checked separately).
RESUMABLE = (
    "steps", "refine_steps", "checkpoint_every", "progress", "atlas_steps", "atlas_seconds"
)  # fmt: skip
_RESUMABLE = RESUMABLE  # the name long_clip and earlier code used

Callback = Callable[[StepInfo], None]


@dataclass
class StrokeAnchor:
    """Strokes some frames of the clip must start from and stay close to (the overlap with the
    previous chunk of a long clip): ``VideoSketcher.fit(clip, anchor=...)``.

    Attributes:
        frames: (K,) int64 indices into the clip of the anchored frames.
        points: (K, N, 4, 2) their control points, pixels (N = ``num_strokes``).
        widths: (K, N) their widths before the visibility fade (``VideoSketcher.widths`` after
            the fit that made them: the fade of this clip is applied on top), or None. With
            widths, the clip's widths follow the width rule scaled so that the anchored frames
            keep theirs on average.
        weight: weight of the :class:`~vecsketch.losses.AnchorLoss` that holds them (per pixel).

    The strokes of every other frame start from the last anchored frame's, carried along the
    motion; re-anchoring is off (a moved stroke would no longer be the previous chunk's).
    """

    frames: torch.Tensor
    points: torch.Tensor
    widths: torch.Tensor | None = None
    weight: float = 1.0


class VideoSketcher:
    """Sketch a clip: ``VideoSketcher(config).fit(clip) -> SketchVideo``.

    Args:
        config: a :class:`SketchConfig` (default settings if None).
        semantic: a :class:`~vecsketch.losses.SketchLoss` to use as the semantic term instead of
            the one the config describes (``clip_weights`` is then unused: a warning says so).
        consistency: a :class:`~vecsketch.losses.SketchLoss` to use instead of the atlas
            consistency term ``ConsistencyLoss(atlas.map_foreground)``.
        extra_losses: more terms, ``{name: (loss, weight)}``; every term gets the same
            :class:`~vecsketch.losses.LossContext` (``points``, ``rendered``, ``targets``,
            ``frames``, ``masks``, ``widths``, ``step``, ``seeds``, ``generator``).
        process_group: ``"auto"`` (default): when ``torch.distributed`` is initialised with
            several processes, sketch data-parallel over frames in its default group (every
            process holds all control points, renders and scores its share of each step's
            frames; the point gradients are summed, every process takes the same Adam step; the
            atlas trains the same way; only rank 0 writes checkpoints); None: this process
            alone; or a ``torch.distributed`` process group.

    Example:
        >>> from vecsketch import VideoSketcher, SketchConfig
        >>> from vecsketch.data import synthetic_clip
        >>> clip = synthetic_clip(frames=6, size=64)
        >>> cfg = SketchConfig(num_strokes=8, steps=5, warmup_steps=5, atlas_steps=30, progress=False)
        >>> video = VideoSketcher(cfg).fit(clip)            # doctest: +SKIP
        >>> video.points.shape                              # doctest: +SKIP
        torch.Size([6, 8, 4, 2])
    """

    def __init__(
        self,
        config: SketchConfig | None = None,
        *,
        semantic: torch.nn.Module | None = None,
        consistency: torch.nn.Module | None = None,
        extra_losses: Mapping[str, tuple[torch.nn.Module, float]] | None = None,
        process_group: object = "auto",
    ) -> None:
        if config is None:
            config = SketchConfig()
        if not isinstance(config, SketchConfig):
            raise TypeError(f"config must be a SketchConfig, got {describe(config)}")
        self.config = config
        for name, loss in (("semantic", semantic), ("consistency", consistency)):
            if loss is not None and not isinstance(loss, SketchLoss):
                raise TypeError(f"{name} must be a SketchLoss, got {describe(loss)}")
        self._semantic = semantic
        self._consistency = consistency
        self.extra_losses = dict(extra_losses or {})
        reserved = set(RESERVED_TERMS)
        for name, item in self.extra_losses.items():
            if not (isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], SketchLoss)):
                raise TypeError(
                    f"extra_losses[{name!r}] must be a (SketchLoss, weight) pair, got "
                    f"{describe(item)}"
                )
            if name in reserved:
                raise ValueError(f"extra_losses may not use the reserved name {name!r}")
            check_requires(name, item[0])  # what it reads decides where it runs: declared
        if semantic is not None and config.clip_weights is not None:
            warnings.warn(
                f"clip_weights={config.clip_weights!r} is ignored: a semantic loss "
                f"({type(semantic).__name__}) was given to VideoSketcher",
                UserWarning,
                stacklevel=2,
            )
        self.process_group = process_group
        self.rank, self.world_size = 0, 1
        # The deprecated per-fit attributes read the last result, weakly: the fit's atlas and
        # flow go when the caller drops the result (a long clip's chunks, one after another).
        self._last: weakref.ref[SketchVideo] | None = None

    # ------------------------------------------------------------------ pieces

    def semantic_loss(self) -> SketchLoss:
        """The semantic term: the one given to the constructor, else built from the config."""
        if self._semantic is None:
            options = dict(self.config.semantic_options)
            # The sketcher picks the frames of a step (frames_per_step): the loss uses them all.
            options.setdefault("frames_per_step", None)
            # the weights-free fallback compares with the run's contour target
            target = self.config.contour_target
            fallback = None if target == "contours" else dict(target=target)
            self._semantic = losses.semantic_loss(self.config.clip_weights, name=self.config.clip_model,
                                           device=torch.device(self.config.device),
                                           semantic_options=options, fallback_options=fallback)  # fmt: skip
        return self._semantic

    def semantic_weight(self) -> float:
        """``w_semantic``, or the semantic loss's tuned ``default_weight`` when it is None
        (:func:`~vecsketch.losses.terms.semantic_weight`)."""
        return _semantic_weight(self.config, self.semantic_loss())

    def loss_terms(self, clip: Clip, atlas: LayeredAtlas | None = None, motion: Motion | None = None,
                   anchor: StrokeAnchor | None = None, contours: Contours | None = None, *,
                   same_life: torch.Tensor | None = None) -> dict:
        """name -> (loss, weight) of every term of this run (:func:`~vecsketch.losses.terms.loss_terms`
        with this sketcher's semantic, consistency and extra losses). With the run's
        :class:`~vecsketch.init.Contours` (HED's, or the atlas texture's with
        ``contour_source="atlas"``), an :class:`~vecsketch.losses.EdgeStructureLoss` of the
        matching target reads their maps (computed once) instead of its own per step: a copy,
        the sketcher's loss is left as it was. ``same_life``: the (T, N) bool lives of strokes
        with lifetimes, which the temporal terms honour."""
        c = self.config
        wants_semantic = c.w_semantic is None or c.w_semantic > 0
        semantic = self.semantic_loss() if wants_semantic else None
        if (contours is not None and contours.soft is not None
                and isinstance(semantic, losses.EdgeStructureLoss) and semantic.target.startswith("hed")):  # fmt: skip
            semantic = semantic.with_target_maps(contours.soft if semantic.target == "hed_soft" else contours.maps)
        elif (contours is not None and c.contour_source == "atlas" and atlas is not None
                and isinstance(semantic, losses.EdgeStructureLoss)):  # fmt: skip
            semantic = semantic.with_target_maps(contours.maps)  # the one target, in every frame
        return loss_terms(c, height=clip.height, width=clip.width, num_frames=len(clip),
                          semantic=semantic,
                          atlas=atlas, motion=motion,
                          region=object_region(clip.masks, atlas, len(clip)),
                          consistency=self._consistency, extra=self.extra_losses,
                          anchor=anchor, same_life=same_life)  # fmt: skip

    def train_atlas(self, clip: Clip, checkpoint_dir: Path | None = None, resume: bool = False) -> LayeredAtlas:
        """The clip's atlas as the config describes it (:func:`~vecsketch.atlas.fit_atlas`),
        cached as ``checkpoint_dir/atlas.pt``; frozen, in eval mode."""
        c = self.config
        atlas = fit_atlas(clip, AtlasConfig.from_preset(c.atlas_preset, seed=c.seed),
                          steps=c.atlas_steps, max_seconds=c.atlas_seconds,
                          progress=c.progress and self.rank == 0,
                          checkpoint_dir=checkpoint_dir / "atlas_training" if checkpoint_dir else None,
                          cache=checkpoint_dir / "atlas.pt" if checkpoint_dir and resume else None,
                          resume=resume, dtype=getattr(torch, c.dtype), device=torch.device(c.device),
                          process_group=resolve_process_group(self.process_group))  # fmt: skip
        if checkpoint_dir is not None and not resume and self.rank == 0:
            atlas.save(checkpoint_dir / "atlas.pt")
        return frozen(atlas)

    def motion_of(self, clip: Clip) -> Motion:
        """The clip's motion on the config's device and dtype (:func:`clip_motion`)."""
        c = self.config
        return clip_motion(clip, c.flow_method, device=c.device, dtype=getattr(torch, c.dtype),
                           progress=c.progress and self.rank == 0)  # fmt: skip

    # ------------------------------------------------------------------ the recipe

    def fit(
        self,
        clip: Clip,
        atlas: LayeredAtlas | None = None,
        *,
        checkpoint_dir: str | os.PathLike | None = None,
        resume: bool = False,
        callback: Callback | None = None,
        anchor: StrokeAnchor | None = None,
    ) -> SketchVideo:
        """Sketch ``clip`` (a :class:`~vecsketch.video.Clip`).

        Args:
            clip: frames (T, 3, H, W) in [0, 1], masks optional (they focus the stroke sampling,
                the atlas and the region term on the object).
            atlas: a trained :class:`~vecsketch.atlas.LayeredAtlas` of this clip; trained here
                when None (not used with ``frame_wise``).
            checkpoint_dir: folder for ``sketch.pt`` (every ``checkpoint_every`` steps, at the
                end of each phase and on interruption) and the atlas.
            resume: continue from the checkpoint in ``checkpoint_dir`` (made from the same clip,
                masks, crop and size: anything else is refused naming what differs); a
                finished run returns its result at once.
            callback: called with a :class:`StepInfo` after every step.
            anchor: a :class:`StrokeAnchor`: strokes some frames start from and are held to
                (the overlap with the previous chunk of a long clip).
        Returns:
            a :class:`~vecsketch.SketchVideo` (CPU tensors) whose ``meta`` holds the config,
            the loss terms that ran, the loss history and timings, and which carries what the
            fit made: ``atlas``, ``motion`` and ``base_widths`` (the widths before the fade).

        Ctrl-C or SIGTERM stop after the current step, save it (with a checkpoint folder) and
        raise ``KeyboardInterrupt``.
        """
        c, t_start, timings = self.config, time.perf_counter(), {}
        run = self._start(clip, anchor, checkpoint_dir, resume)
        clip, anchor = run.clip, run.anchor
        if not c.frame_wise:
            atlas = frozen(atlas) if atlas is not None else self.train_atlas(clip, run.folder, resume)
        timings["atlas_seconds"] = time.perf_counter() - t_start
        with _timed(timings, "flow_seconds"):
            motion = self.motion_of(clip) if _needs_motion(c, clip) else None
        targets = _targets(clip, c.mask_targets)
        # HED costs about 0.5 s a frame: computed once, read by every consumer of the contours
        contours = None if c.contour_target == "contours" else Contours.of(targets, clip.masks, target=c.contour_target)
        if run.state is None:
            with _timed(timings, "init_seconds"):
                init = initial_strokes(c, clip.frames, masks=clip.masks, atlas=atlas, anchor=anchor,
                                       motion=motion if c.track_init else None,
                                       contours=None if contours is None else contours.maps,
                                       generator=torch.Generator(device=run.device).manual_seed(c.seed),
                                       progress=c.progress and run.lead)  # fmt: skip
                run.new_state(_broadcast_strokes(init, run.group))
        reanchors = motion is not None and anchor is None and c.reanchor_every > 0 and c.reanchor_fraction > 0
        steady = c.contour_source == "atlas" and atlas is not None
        if contours is None and (reanchors or c.visibility or steady):
            contours = _contours(c, targets, clip.masks, atlas)
        lives = run.lives(reanchors and c.lifetimes)
        terms = self.loss_terms(clip, atlas, motion, anchor, contours, same_life=lives)
        frame_terms, point_terms = route_terms(terms, available=run.available(atlas, motion))
        points, widths, colors, opt = run.begin(terms)
        reanchor = ReanchorPolicy(c, contours, motion, widths, colors, run.group, lives) if reanchors else None
        step = SketchStep(combined(frame_terms), combined(point_terms), targets, widths, colors,
                          c.frames_per_step, c.frames_per_chunk, clip.masks, run.group, atlas, motion)  # fmt: skip
        # Each phase continues from its own count of finished steps, so a resumed run may also
        # raise either budget.
        phases = [("main", c.steps, True), ("refine", c.refine_steps if point_terms else 0, False)]
        with run.saving_on_interrupt() as flag:
            for phase, total, with_frames in phases:
                run_sketch_phase(phase, step=step, points=points, optimizer=opt, generator=run.generator,
                                 total=total, config=c, state=run.state, history=run.history,
                                 with_frames=with_frames, save=run.saver(), reanchor=reanchor,
                                 callback=callback, timings=timings, lead=run.lead, flag=flag,
                                 trajectory=run.trajectory)  # fmt: skip
        run.save()
        shown = widths
        if c.visibility:
            assert contours is not None  # made above whenever c.visibility
            shown = widths * stroke_visibility(points.detach(), contours.distance,
                                               threshold=c.visibility_threshold, same_life=lives)  # fmt: skip
        elif lives is not None:
            shown = widths.masked_fill(life_breaks(lives), 0.0)
        timings["total_seconds"] = time.perf_counter() - t_start
        video = run.result(points, shown, widths, colors, atlas, motion, reanchor, timings)
        self._last = weakref.ref(video)
        return video

    # ------------------------------------------------------------------ the run's bookkeeping

    def _start(self, clip, anchor, checkpoint_dir, resume) -> _Run:
        """The fit's inputs checked and on the config's device, its process group, and the
        checkpoint to resume from (checked against the config and the clip)."""
        if not isinstance(clip, Clip):
            raise TypeError(f"clip must be a vecsketch.video.Clip, got {describe(clip)}")
        c = self.config
        if anchor is not None:
            anchor = _check_anchor(anchor, c, len(clip), c.frame_wise)
        group = resolve_process_group(self.process_group)
        self.rank, self.world_size = rank_world(group)
        device, dtype = torch.device(c.device), getattr(torch, c.dtype)
        folder = Path(checkpoint_dir) if checkpoint_dir is not None else None
        if resume and folder is None:
            raise ValueError("resume=True needs a checkpoint_dir")
        clip = clip.to(device, dtype)
        if anchor is not None:
            anchor = dataclasses.replace(anchor, points=anchor.points.to(device, dtype))
        run = _Run(c, clip, anchor, group, self.rank, self.world_size, device, dtype, folder)
        if resume and run.path is not None and run.path.is_file():
            run.state = run.load()
        return run

    # ------------------------------------------------------------------ deprecated

    def _deprecated(self, name: str, new: str):
        warnings.warn(f"VideoSketcher.{name} is deprecated: fit returns it ({new})",
                      DeprecationWarning, stacklevel=3)  # fmt: skip
        return None if self._last is None else self._last()

    @property
    def atlas(self) -> LayeredAtlas | None:
        last = self._deprecated("atlas", "video.atlas")
        return None if last is None else last.atlas

    @property
    def motion(self) -> Motion | None:
        last = self._deprecated("motion", "video.motion")
        return None if last is None else last.motion

    @property
    def widths(self) -> torch.Tensor | None:
        last = self._deprecated("widths", "video.base_widths")
        return None if last is None else last.base_widths

    @property
    def timings(self) -> dict[str, float]:
        last = self._deprecated("timings", "video.meta['timings']")
        return {} if last is None else last.meta["timings"]

    @property
    def history(self) -> list[dict[str, float]]:
        last = self._deprecated("history", "video.meta['history']")
        return [] if last is None else last.meta["history"]


@dataclass
class _Run:
    """One fit's context: config, clip, processes, device, and its checkpoint file (rank 0 alone
    writes it; every rank reads it on resume)."""

    config: SketchConfig
    clip: Clip
    anchor: StrokeAnchor | None
    group: Any
    rank: int
    world: int
    device: torch.device
    dtype: torch.dtype
    folder: Path | None
    state: dict | None = None
    generator: torch.Generator | None = None
    history: list | None = None
    trajectory: BernsteinTrajectory | None = None  # trajectory="bernstein": Adam's parameter
    same_life: torch.Tensor | None = None

    def lives(self, wanted: bool) -> torch.Tensor | None:
        """Strokes with lifetimes: the run's (T, N) bool mask of lives (all one life in a fresh
        run, the checkpoint's on resume), on the run's device; None when not wanted."""
        if not wanted:
            return None
        T, N = self.clip.frames.shape[0], self.config.num_strokes
        assert self.state is not None  # new_state() or the checkpoint set it before the terms
        saved = self.state.get("same_life")
        mask = saved if saved is not None else torch.ones(T, N, dtype=torch.bool)
        self.same_life = mask.to(self.device).clone()
        self.state["same_life"] = self.same_life.cpu().clone()
        return self.same_life

    @property
    def lead(self) -> bool:
        return self.rank == 0

    @property
    def path(self) -> Path | None:
        return self.folder / "sketch.pt" if self.folder is not None else None

    def load(self) -> dict:
        state = load_checkpoint(self.path, map_location="cpu")
        c = self.config
        if not isinstance(state, dict) or not isinstance(state.get("config"), dict):
            raise ValueError(f"cannot resume from {self.path}: it is not a sketch checkpoint")
        saved = dict(state["config"])
        check_resumable(self.path, saved, c.to_dict(), may_change=RESUMABLE + ("clip_weights",),
                        also=" (clip_weights for the same clip_model)",
                        defaults=SketchConfig().to_dict())  # fmt: skip
        T, _, H, W = self.clip.frames.shape
        if tuple(state.get("shape", ())) != (T, H, W):
            raise ValueError(f"cannot resume from {self.path}: it was made for a "
                             f"{state.get('shape')} clip, this one is {[T, H, W]}")  # fmt: skip
        check_same_input(self.path, state.get("input"), input_fingerprint(self.clip))
        if saved.get("clip_weights") != c.clip_weights:
            # The atlas and the warm-up do not depend on the weights, only the steps still to
            # run: a corrected path for the same architecture continues the run.
            warnings.warn(
                f"resuming with clip_weights={c.clip_weights!r} (the run started with "
                f"{saved.get('clip_weights')!r}); the architecture is the same "
                f"({c.clip_model}), so the remaining steps use the new weights",
                UserWarning,
                stacklevel=4,
            )
        return state

    def new_state(self, init: InitialStrokes) -> None:
        """The checkpointable state of a fresh run, from its initial strokes."""
        T, _, H, W = self.clip.frames.shape
        g = torch.Generator().manual_seed(self.config.seed)
        self.state = dict(config=self.config.to_dict(), shape=[T, H, W], done={"main": 0, "refine": 0},
                          world_size=self.world, points=init.points.cpu(), widths=init.widths.cpu(),
                          optimizer=None, rng=g.get_state(), history=[],
                          input=input_fingerprint(self.clip))  # fmt: skip
        if init.source is not None:
            self.state["source_points"] = init.source[0].cpu()
            self.state["source_frames"] = init.source[1].cpu()

    def available(self, atlas, motion) -> dict[str, bool]:
        """What this run can supply to a loss beyond the always-there fields."""
        return dict(atlas=atlas is not None, motion=motion is not None,
                    masks=self.clip.masks is not None)  # fmt: skip

    def begin(self, terms: dict):
        """Record the terms that run and write a fresh run's first checkpoint; the steps'
        generator, the loss history, and the parameter with its optimiser, widths and colours."""
        state, c = self.state, self.config
        assert state is not None  # fit() made or resumed it first
        state["losses"] = {name: dict(loss=type(loss).__qualname__, weight=w)
                           for name, (loss, w) in terms.items()}  # fmt: skip
        if self.lead and self.path is not None and not self.path.is_file():
            save_checkpoint(self.path, state)
        # one generator for every draw of the steps (frames, per-image seeds), checkpointed
        self.generator = torch.Generator()
        self.generator.set_state(state["rng"])
        self.history = list(state["history"])
        points = state["points"].to(self.device, self.dtype).clone().requires_grad_(True)
        widths = state["widths"].to(self.device, self.dtype)
        colors = torch.zeros(c.num_strokes, 4, dtype=self.dtype, device=self.device)
        colors[:, 3] = 1.0
        if c.trajectory == "bernstein":
            self.trajectory = self.bernstein(points)
        opt = torch.optim.Adam([points if self.trajectory is None else self.trajectory.coeffs], lr=c.lr)
        if state.get("optimizer") is not None:
            opt.load_state_dict(state["optimizer"])
        return points, widths, colors, opt

    def bernstein(self, points: torch.Tensor) -> BernsteinTrajectory:
        """The trajectory of a ``trajectory="bernstein"`` run: the checkpoint's coefficients,
        else the least-squares fit to the initial points; ``points`` is set to ``B @ c``."""
        c = self.config
        traj = BernsteinTrajectory.fit(points.detach(), degree=c.trajectory_degree,
                                       window=c.trajectory_window)  # fmt: skip
        assert self.state is not None  # begin() runs after new_state() or the checkpoint
        saved = self.state.get("coeffs")
        if saved is not None:
            if tuple(saved.shape) != tuple(traj.coeffs.shape):
                raise ValueError(f"cannot resume from {self.path}: its trajectory coefficients are "
                                 f"{tuple(saved.shape)}, this run's {tuple(traj.coeffs.shape)}")  # fmt: skip
            traj = BernsteinTrajectory(traj.basis, saved.to(points.device, points.dtype))
        traj.write_points(points)
        return traj

    def save(self) -> None:
        if self.same_life is not None:  # the lives so far, with the points of the same step
            assert self.state is not None  # lives() ran, so the state exists
            self.state["same_life"] = self.same_life.cpu().clone()
        if self.lead and self.path is not None:
            save_checkpoint(self.path, self.state)

    def saver(self):
        return None if self.path is None or not self.lead else (lambda reason: self.save())

    def saving_on_interrupt(self):
        """``with``: an :class:`InterruptFlag` for the phases; a stop between them saves too."""
        return _SavingFlag(self)

    def result(self, points, shown, widths, colors, atlas, motion, reanchor, timings) -> SketchVideo:
        c, clip, state = self.config, self.clip, self.state
        assert state is not None  # fit() made or resumed it first
        meta = dict(config=c.to_dict(), history=self.history, timings=timings, source=clip.source,
                    losses=state["losses"], reanchored=[] if reanchor is None else reanchor.log,
                    semantic=state["losses"].get("semantic", {}).get("loss"))  # fmt: skip
        if self.same_life is not None:  # JSON: [frame, stroke] of every break (SketchVideo.same_life)
            breaks = (~self.same_life[1:]).nonzero().cpu()
            breaks[:, 0] += 1
            meta["breaks"] = breaks.tolist()
        return SketchVideo(points.detach().cpu(), shown.cpu(), colors.cpu(), clip.height,
                           clip.width, float(clip.fps), meta, atlas=atlas, motion=motion,
                           base_widths=widths.detach().cpu())  # fmt: skip


class _SavingFlag:
    def __init__(self, run: _Run) -> None:
        self.run, self.flag = run, InterruptFlag()

    def __enter__(self) -> InterruptFlag:
        return self.flag.__enter__()

    def __exit__(self, kind, exc, tb) -> None:
        self.flag.__exit__(kind, exc, tb)
        if kind is KeyboardInterrupt:
            # state holds the last finished step (see optimize.snapshot): save exactly that
            self.run.save()


def frozen(atlas):
    """The atlas with gradients off, in eval mode (the sketch reads it, never trains it)."""
    for p in atlas.parameters():
        p.requires_grad_(False)
    return atlas.eval()


@contextlib.contextmanager
def _timed(timings: dict, key: str):
    t0 = time.perf_counter()
    yield
    timings[key] = time.perf_counter() - t0


def _contours(c: SketchConfig, targets: torch.Tensor, masks, atlas) -> Contours:
    """The contours re-anchoring and the visibility read: the targets' own, or with
    ``contour_source="atlas"`` the atlas texture's mapped into every frame."""
    if c.contour_source == "atlas" and atlas is not None:
        from vecsketch.atlas import atlas_contour_maps

        maps = atlas_contour_maps(atlas, masks).to(targets.device, targets.dtype)
        return Contours.from_maps(maps)
    return Contours.of(targets, masks)


def _needs_motion(c: SketchConfig, clip: Clip) -> bool:
    return not c.frame_wise and len(clip) > 1 and (c.w_motion > 0 or c.track_init)


def _targets(clip: Clip, mask_targets: bool) -> torch.Tensor:
    """(T, 3, H, W) what the sketch should resemble: the frames, whitened outside the masks
    with ``mask_targets`` (the paper's preprocessing: only the object is sketched)."""
    if clip.masks is None or not mask_targets:
        return clip.frames
    m = clip.masks.to(clip.frames.dtype)
    return clip.frames * m + (1.0 - m)


def _broadcast_strokes(init: InitialStrokes, group) -> InitialStrokes:
    """Distributed: every process starts from rank 0's strokes."""
    if group is None or rank_world(group)[1] == 1:
        return init
    points, widths = init.points.contiguous().clone(), init.widths.contiguous().clone()
    broadcast_tensors([points], group)
    broadcast_tensors([widths], group)
    return dataclasses.replace(init, points=points, widths=widths)


def _check_anchor(anchor: object, config: SketchConfig, num_frames: int, frame_wise: bool):
    if not isinstance(anchor, StrokeAnchor):
        raise TypeError(f"anchor must be a StrokeAnchor, got {describe(anchor)}")
    if frame_wise:
        raise ValueError("anchor is for temporally coherent sketches, not frame_wise=True")
    fr = anchor.frames
    if not isinstance(fr, torch.Tensor) or fr.dim() != 1 or fr.numel() == 0 or fr.dtype.is_floating_point:
        raise ValueError(f"anchor.frames must be a non-empty (K,) integer tensor, got {describe(fr)}")
    if int(fr.min()) < 0 or int(fr.max()) >= num_frames:
        raise ValueError(f"anchor.frames must index the clip's {num_frames} frames, got {fr.tolist()}")
    want = (fr.numel(), config.num_strokes, 4, 2)
    if not isinstance(anchor.points, torch.Tensor) or tuple(anchor.points.shape) != want:
        raise ValueError(f"anchor.points must have shape {want}, got {describe(anchor.points)}")
    if anchor.widths is not None and (
        not isinstance(anchor.widths, torch.Tensor) or tuple(anchor.widths.shape) != want[:2]
    ):
        raise ValueError(f"anchor.widths must have shape {want[:2]}, got {describe(anchor.widths)}")
    _require_number("anchor.weight", anchor.weight, positive=False)
    return anchor



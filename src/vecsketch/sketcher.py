"""``VideoSketcher``: the paper's pipeline composed from the library's parts (no maths of its own).

    atlas   = fit_atlas(clip)                                  (or one you trained)
    motion  = motion_from_flow(compute_flow(clip), masks)      (forward-backward checked flow)
    init    = cross_frame_init(frames, N) -> track_strokes(motion) -> warmup(atlas.map_foreground)
    widths  = stroke_widths(points, w)                          (the width rule)
    points  = argmin  sum_k w_k L_k                             (Adam on positions only)
              L_k: semantic (CLIP, or the edge fallback), consistency (atlas), motion (flow chain),
                   region (ink on the object), shape (stroke prior), extra terms
    refine  = argmin  the point-only terms                      (optional, reference: 500 steps)

Every term is a :class:`~vecsketch.losses.SketchLoss`, summed by one
:class:`~vecsketch.losses.CombinedLoss` and called with one
:class:`~vecsketch.losses.LossContext` per step. With ``frame_wise=True`` it is the per-frame
baseline instead: no atlas, no motion, every frame initialised independently, no temporal terms
("frame-wise CLIPasso"; the per-frame terms - semantic, region, shape - are the same).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from vecsketch._checks import describe
from vecsketch.checkpoint import load_checkpoint, save_checkpoint
from vecsketch.config import SketchConfig, _require_number
from vecsketch.interrupt import InterruptFlag
from vecsketch.raster import render_strokes
from vecsketch.sketch_video import SketchVideo

__all__ = ["SketchConfig", "VideoSketcher", "StepInfo", "StrokeAnchor"]

# Settings that may change between an interrupted run and its resumption: the budgets and how
# it is shown. clip_weights may change too when the architecture stays (checked separately).
_RESUMABLE = (
    "steps", "refine_steps", "checkpoint_every", "progress", "atlas_steps", "atlas_seconds"
)  # fmt: skip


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


@dataclass
class StepInfo:
    """What a callback sees after every optimisation step."""

    phase: str  # "main" or "refine"
    step: int  # 0-based step within the phase
    losses: dict[str, float]  # weighted terms and "total"
    points: torch.Tensor  # (T, N, 4, 2), the live parameter (do not modify in place)


Callback = Callable[[StepInfo], None]

# Timing of the stages of one step, for the benchmark (seconds, last step).
_STAGES = ("render", "semantic", "consistency", "backward", "optimizer")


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
        from vecsketch.losses import SketchLoss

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
        reserved = {"semantic", "consistency", "motion", "region", "shape", "anchor"}
        for name, item in self.extra_losses.items():
            if not (isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], SketchLoss)):
                raise TypeError(
                    f"extra_losses[{name!r}] must be a (SketchLoss, weight) pair, got "
                    f"{describe(item)}"
                )
            if name in reserved:
                raise ValueError(f"extra_losses may not use the reserved name {name!r}")
        if semantic is not None and config.clip_weights is not None:
            warnings.warn(
                f"clip_weights={config.clip_weights!r} is ignored: a semantic loss "
                f"({type(semantic).__name__}) was given to VideoSketcher",
                UserWarning,
                stacklevel=2,
            )
        self.process_group = process_group
        self.rank, self.world_size = 0, 1
        self.atlas = None
        self.motion = None
        # (T, N) widths of the last fit before the visibility fade (the result's widths carry
        # the fade): what a StrokeAnchor of the next chunk of a long clip starts from.
        self.widths: torch.Tensor | None = None
        self.timings: dict[str, float] = {}
        self.history: list[dict[str, float]] = []

    # ------------------------------------------------------------------ pieces

    def _device_dtype(self) -> tuple[torch.device, torch.dtype]:
        return torch.device(self.config.device), getattr(torch, self.config.dtype)

    def semantic_loss(self) -> torch.nn.Module:
        """The semantic term: the one given to the constructor, else built from the config."""
        if self._semantic is None:
            from vecsketch.losses import semantic_loss

            device, _ = self._device_dtype()
            options = dict(self.config.semantic_options)
            # The sketcher picks the frames of a step (frames_per_step): the loss uses them all.
            options.setdefault("frames_per_step", None)
            self._semantic = semantic_loss(
                self.config.clip_weights,
                name=self.config.clip_model,
                device=device,
                semantic_options=options,
            )
        return self._semantic

    def semantic_weight(self) -> float:
        """``w_semantic``, or the semantic loss's tuned ``default_weight`` when it is None."""
        c = self.config
        loss = self.semantic_loss()
        tuned = getattr(loss, "default_weight", None)
        if c.w_semantic is not None:
            from vecsketch.losses import SemanticLoss

            clip_tuned = c.w_semantic == SemanticLoss.default_weight
            if clip_tuned and not isinstance(loss, SemanticLoss) and tuned != c.w_semantic:
                warnings.warn(
                    f"w_semantic={c.w_semantic:g} is the weight tuned for the CLIP loss, but the "
                    f"semantic term is {type(loss).__name__}"
                    + (f" (its tuned weight is {tuned:g}; w_semantic=None uses it)" if tuned else ""),
                    UserWarning,
                    stacklevel=3,
                )
            return float(c.w_semantic)
        if tuned is None:
            from vecsketch.losses import SemanticLoss

            warnings.warn(
                f"the semantic loss {type(loss).__name__} has no default_weight, so it gets "
                f"w_semantic={SemanticLoss.default_weight:g}, the weight tuned for the CLIP loss; "
                "set SketchConfig.w_semantic (or the loss's default_weight)",
                UserWarning,
                stacklevel=3,
            )
            return float(SemanticLoss.default_weight)
        return float(tuned)

    def _train_atlas(self, clip, checkpoint_dir: Path | None, resume: bool, group: object = None):
        from vecsketch.atlas import AtlasConfig, LayeredAtlas, fit_atlas

        device, dtype = self._device_dtype()
        path = checkpoint_dir / "atlas.pt" if checkpoint_dir else None
        if path is not None and resume and path.is_file():
            return LayeredAtlas.load(path, map_location=device)
        cfg = AtlasConfig.from_preset(self.config.atlas_preset, seed=self.config.seed)
        atlas = fit_atlas(
            clip,
            cfg,
            steps=self.config.atlas_steps,
            max_seconds=self.config.atlas_seconds,
            progress=self.config.progress and self.rank == 0,
            checkpoint_dir=(checkpoint_dir / "atlas_training") if checkpoint_dir else None,
            resume=resume,
            dtype=dtype,
            device=device,
            process_group=group,
        )
        if path is not None and self.rank == 0:
            atlas.save(path)
        return atlas

    def motion_of(self, clip):
        """The clip's motion for the motion term and the tracking: forward-backward checked
        optical flow (``config.flow_method``, cached on disk), extended from the masks."""
        from vecsketch.flow import compute_flow
        from vecsketch.metrics.motion import motion_from_flow

        device, dtype = self._device_dtype()
        flow = compute_flow(clip, method=self.config.flow_method)
        masks = clip.masks.cpu() if clip.masks is not None else None
        m = motion_from_flow(flow, masks)
        return dataclasses.replace(
            m,
            backward=m.backward.to(device, dtype),
            backward_valid=m.backward_valid.to(device),
            forward=m.forward.to(device, dtype),
            forward_valid=m.forward_valid.to(device),
            masks=None if m.masks is None else m.masks.to(device),
        )

    def _region_masks(self, clip, atlas) -> torch.Tensor | None:
        """(T, 1, H, W) bool region of the object: the masks, else the atlas alpha > 0.5."""
        if clip.masks is not None:
            return clip.masks
        if atlas is None or not hasattr(atlas, "alpha"):
            return None
        from vecsketch.losses.region import region_from_alpha

        alpha = torch.stack([atlas.alpha(t) for t in range(len(clip))])
        return region_from_alpha(alpha)

    def _initialise(self, frames, masks, atlas, motion, generator, anchor=None):
        from vecsketch.init import (
            cross_frame_init,
            framewise_init,
            stroke_widths,
            track_strokes,
            warmup,
        )

        c = self.config
        kw = dict(masks=masks, generator=generator, temperature=c.temperature, step=c.init_step,
                  kind=c.init, length=c.stroke_length)  # fmt: skip
        if c.frame_wise:
            points = framewise_init(frames, c.num_strokes, **kw)
            source = None
        elif anchor is not None:
            # the previous chunk's strokes, carried from the last anchored frame to the others
            last = int(anchor.frames[-1])
            src = anchor.points[-1].to(frames)
            src_frames = torch.full((src.shape[0],), last, dtype=torch.long, device=frames.device)
            if motion is not None:
                points, _ = track_strokes(src, src_frames, motion)
            else:
                points = src[None].expand(frames.shape[0], -1, -1, -1).clone()
            points[anchor.frames.to(frames.device)] = anchor.points.to(frames)
            source = (src, src_frames)
        else:
            src, src_frames, points = cross_frame_init(frames, c.num_strokes, **kw)
            if motion is not None:
                points, _ = track_strokes(src, src_frames, motion)
            if c.warmup_steps > 0:
                points = warmup(points, atlas.map_foreground, src, src_frames, steps=c.warmup_steps,
                                progress=c.progress and self.rank == 0)  # fmt: skip
            source = (src, src_frames)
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
        return points.detach(), widths.detach(), source

    def _losses(self, clip, atlas, motion, region):
        """name -> (loss, weight) of every term with a non-zero weight."""
        from vecsketch.losses import (
            ConsistencyLoss,
            MotionConsistencyLoss,
            ObjectRegionLoss,
            StrokeShapeLoss,
        )

        c = self.config
        terms: dict[str, tuple[torch.nn.Module, float]] = {}
        if c.w_semantic is None or c.w_semantic > 0:
            w = self.semantic_weight()
            if w > 0:
                terms["semantic"] = (self.semantic_loss(), w)
        if not c.frame_wise and c.w_consistency > 0:
            if self._consistency is not None:
                terms["consistency"] = (self._consistency, c.w_consistency)
            else:
                terms["consistency"] = (ConsistencyLoss(atlas.map_foreground), c.w_consistency)
        if not c.frame_wise and c.w_motion > 0 and motion is not None and len(clip) > 1:
            terms["motion"] = (MotionConsistencyLoss(motion), c.w_motion)
        if c.w_region > 0 and region is not None:
            terms["region"] = (ObjectRegionLoss(region, margin=c.region_margin), c.w_region)
        if c.w_shape > 0:
            # strokes may bend, but not grow past a few times their initial length
            start = _initial_length(c, clip.height, clip.width)
            terms["shape"] = (StrokeShapeLoss(max_length=c.max_length_factor * start), c.w_shape)
        for name, (loss, weight) in self.extra_losses.items():
            if weight:
                terms[name] = (loss, float(weight))
        return terms

    # ------------------------------------------------------------------ the run

    def fit(
        self,
        clip,
        atlas=None,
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
            resume: continue from the checkpoint in ``checkpoint_dir``; a finished run returns
                its result at once.
            callback: called with a :class:`StepInfo` after every step.
            anchor: a :class:`StrokeAnchor`: strokes some frames start from and are held to
                (the overlap with the previous chunk of a long clip).
        Returns:
            a :class:`~vecsketch.SketchVideo` (CPU tensors) whose ``meta`` holds the config,
            the loss terms that ran, the loss history and timings.

        Ctrl-C or SIGTERM stop after the current step, save it (with a checkpoint folder) and
        raise ``KeyboardInterrupt``.
        """
        from vecsketch.distributed import rank_world, resolve_process_group
        from vecsketch.losses import CombinedLoss, LossContext
        from vecsketch.video import Clip

        if not isinstance(clip, Clip):
            raise TypeError(f"clip must be a vecsketch.video.Clip, got {describe(clip)}")
        c = self.config
        if anchor is not None:
            anchor = _check_anchor(anchor, c, len(clip), c.frame_wise)
        group = resolve_process_group(self.process_group)
        self.rank, self.world_size = rank_world(group)
        lead = self.rank == 0  # the process that writes files and shows progress
        device, dtype = self._device_dtype()
        ckdir = Path(checkpoint_dir) if checkpoint_dir is not None else None
        if resume and ckdir is None:
            raise ValueError("resume=True needs a checkpoint_dir")
        ckpt_path = ckdir / "sketch.pt" if ckdir else None
        clip = _clip_on(clip, device, dtype)
        frames, masks = clip.frames, clip.masks
        T, _, H, W = frames.shape
        targets = frames
        if masks is not None and c.mask_targets:
            m = masks.to(dtype)
            targets = frames * m + (1.0 - m)

        state = None
        if resume and ckpt_path is not None and ckpt_path.is_file():
            state = load_checkpoint(ckpt_path, map_location="cpu")
            self._check_resumable(state, ckpt_path, (T, H, W))

        t_start = time.perf_counter()
        if not c.frame_wise:
            if atlas is None:
                atlas = self._train_atlas(clip, ckdir, resume, group)
            for p in atlas.parameters():
                p.requires_grad_(False)
            atlas.eval()
        self.atlas = atlas
        self.timings["atlas_seconds"] = time.perf_counter() - t_start

        t0 = time.perf_counter()
        needs_motion = not c.frame_wise and T > 1 and (c.w_motion > 0 or c.track_init)
        motion = self.motion_of(clip) if needs_motion else None
        self.motion = motion
        self.timings["flow_seconds"] = time.perf_counter() - t0

        # One generator for every draw of the steps (frames, per-image seeds), checkpointed;
        # the initialisation draws from its own, on the device of the frames it samples.
        g = torch.Generator().manual_seed(c.seed)
        if state is None:
            t0 = time.perf_counter()
            g_init = torch.Generator(device=device).manual_seed(c.seed)
            points, widths, source = self._initialise(
                frames, masks, atlas, motion if c.track_init else None, g_init, anchor
            )
            if self.world_size > 1:  # every process starts from rank 0's strokes
                points, widths = _broadcast(group, points), _broadcast(group, widths)
            self.timings["init_seconds"] = time.perf_counter() - t0
            state = dict(config=c.to_dict(), shape=[T, H, W], done={"main": 0, "refine": 0},
                         world_size=self.world_size,
                         points=points.cpu(), widths=widths.cpu(), optimizer=None,
                         rng=g.get_state(), history=[])  # fmt: skip
            if source is not None:
                state["source_points"], state["source_frames"] = source[0].cpu(), source[1].cpu()
        else:
            g.set_state(state["rng"])
        self.history = list(state["history"])

        terms = self._losses(clip, atlas, motion, self._region_masks(clip, atlas))
        if anchor is not None:
            from vecsketch.losses import AnchorLoss

            terms["anchor"] = (AnchorLoss(anchor.frames, anchor.points.to(device, dtype)),
                               float(anchor.weight))  # fmt: skip
        state["losses"] = {name: dict(loss=type(loss).__qualname__, weight=w)
                           for name, (loss, w) in terms.items()}  # fmt: skip
        if not lead:
            ckpt_path = None  # rank 0 alone writes checkpoints (all ranks read them on resume)
        if ckpt_path is not None and not ckpt_path.is_file():
            save_checkpoint(ckpt_path, state)

        points = state["points"].to(device=device, dtype=dtype).clone().requires_grad_(True)
        widths = state["widths"].to(device=device, dtype=dtype)
        colors = torch.zeros(c.num_strokes, 4, dtype=dtype, device=device)
        colors[:, 3] = 1.0
        opt = torch.optim.Adam([points], lr=c.lr)
        if state.get("optimizer") is not None:
            opt.load_state_dict(state["optimizer"])

        contours = None
        wants_reanchor = (
            motion is not None and anchor is None and c.reanchor_every > 0 and c.reanchor_fraction > 0
        )
        if wants_reanchor or c.visibility:
            contours = _Contours(targets, masks)
        reanchor = None
        if wants_reanchor:
            reanchor = _Reanchor(c, contours, motion, widths, colors, group)
        frame_terms = {k: v for k, v in terms.items() if _needs_images(v[0])}
        point_terms = {k: v for k, v in terms.items() if not _needs_images(v[0])}
        run = _Step(
            frame_loss=_combined(CombinedLoss, frame_terms),
            point_loss=_combined(CombinedLoss, point_terms),
            context=LossContext,
            targets=targets,
            widths=widths,
            colors=colors,
            frames_per_step=c.frames_per_step,
            frames_per_chunk=c.frames_per_chunk,
            masks=masks,
            process_group=group,
            reanchor=reanchor,
        )
        # Each phase continues from its own count of finished steps, so a resumed run may also
        # raise either budget.
        phases = [("main", c.steps, True), ("refine", c.refine_steps if point_terms else 0, False)]
        try:
            with InterruptFlag() as flag:
                stop = _StopRequest(flag, group)
                for phase, total, with_frames in phases:
                    self._run_phase(phase, state["done"][phase], total, with_frames, run, points,
                                    opt, g, state, ckpt_path, callback, stop, lead)  # fmt: skip
        except KeyboardInterrupt:
            # state holds the last finished step (see _snapshot): save exactly that
            if ckpt_path is not None:
                save_checkpoint(ckpt_path, state)
            raise
        if ckpt_path is not None:
            save_checkpoint(ckpt_path, state)
        shown = widths
        self.widths = widths.detach().cpu()
        if c.visibility:
            from vecsketch.visibility import stroke_visibility

            vis = stroke_visibility(points.detach(), contours.distance,
                                    threshold=c.visibility_threshold)  # fmt: skip
            shown = widths * vis
        self.timings["total_seconds"] = time.perf_counter() - t_start
        meta = dict(config=c.to_dict(), history=self.history, timings=dict(self.timings),
                    source=clip.source, losses=state["losses"],
                    reanchored=[] if reanchor is None else reanchor.log,
                    semantic=state["losses"].get("semantic", {}).get("loss"))  # fmt: skip
        return SketchVideo(
            points.detach().cpu(), shown.cpu(), colors.cpu(), H, W, float(clip.fps), meta
        )

    def _check_resumable(self, state: dict, path: Path, shape: tuple[int, int, int]) -> None:
        c = self.config
        if not isinstance(state, dict) or not isinstance(state.get("config"), dict):
            raise ValueError(f"cannot resume from {path}: it is not a sketch checkpoint")
        saved = dict(state["config"])
        now = c.to_dict()
        mismatch = sorted(
            k for k in set(saved) | set(now)
            if k not in _RESUMABLE and k != "clip_weights" and saved.get(k) != now.get(k)
        )  # fmt: skip
        if mismatch:
            raise ValueError(
                f"cannot resume from {path}: settings changed ({mismatch}); only "
                f"{list(_RESUMABLE)} (and clip_weights for the same clip_model) may change"
            )
        if saved.get("clip_weights") != c.clip_weights:
            # The atlas and the warm-up do not depend on the weights, only the steps still to
            # run: a corrected path for the same architecture continues the run.
            warnings.warn(
                f"resuming with clip_weights={c.clip_weights!r} (the run started with "
                f"{saved.get('clip_weights')!r}); the architecture is the same "
                f"({c.clip_model}), so the remaining steps use the new weights",
                UserWarning,
                stacklevel=3,
            )
        if tuple(state.get("shape", ())) != shape:
            raise ValueError(f"cannot resume from {path}: it was made for a {state.get('shape')} "
                             f"clip, this one is {list(shape)}")  # fmt: skip

    def _lr_factor(self, step: int, total: int) -> float:
        """Cosine decay from 1 to ``lr_final`` over the main phase's ``total`` steps."""
        f = self.config.lr_final
        return f + (1.0 - f) * 0.5 * (1.0 + math.cos(math.pi * step / max(total - 1, 1)))

    def _snapshot(self, state, phase, step, points, opt, g):
        """Record a finished step in ``state`` (copies: a later interruption cannot corrupt it)."""
        state["done"] = dict(state["done"], **{phase: step})
        state.update(points=points.detach().cpu().clone(),
                     optimizer=copy.deepcopy(opt.state_dict()), rng=g.get_state(),
                     history=list(self.history))  # fmt: skip

    def _run_phase(self, phase, first, total, with_frames, run, points, opt, g, state, ckpt_path,
                   callback, stop, lead):  # fmt: skip
        c = self.config
        if first >= total:
            return
        bar = None
        if c.progress and lead:
            from tqdm.auto import tqdm

            bar = tqdm(
                total=total, initial=first, desc=f"sketch ({phase})", unit="step", leave=False
            )
        H, W = run.targets.shape[2], run.targets.shape[3]
        clamp_lo = torch.tensor([-0.1 * W, -0.1 * H], dtype=points.dtype, device=points.device)
        clamp_hi = torch.tensor([1.1 * W, 1.1 * H], dtype=points.dtype, device=points.device)
        for step in range(first, total):
            if with_frames and run.reanchor is not None:
                moved = run.reanchor(points, opt, step, total, g)
                if moved and bar is not None:
                    bar.write(f"step {step}: re-anchored {moved} strokes")
            for group in opt.param_groups:
                group["lr"] = c.lr * (self._lr_factor(step, total) if with_frames else c.lr_final)
            opt.zero_grad(set_to_none=True)
            logs, timing = run(points, step, g, with_frames)
            if not math.isfinite(logs["total"]):
                raise FloatingPointError(
                    f"the loss became {logs['total']} at {phase} step {step}: {logs}"
                )
            t4 = time.perf_counter()
            opt.step()
            with torch.no_grad():
                points.copy_(torch.maximum(torch.minimum(points, clamp_hi), clamp_lo))
            timing["optimizer"] = time.perf_counter() - t4
            self.timings.update({f"step_{k}_seconds": v for k, v in timing.items()})
            self.history.append(dict(logs, phase=phase, step=step))
            self._snapshot(state, phase, step + 1, points, opt, g)  # the step is finished
            if bar is not None:
                bar.update(1)
                bar.set_postfix({k: f"{v:.4g}" for k, v in logs.items()})
            if ckpt_path is not None and ((step + 1) % c.checkpoint_every == 0):
                save_checkpoint(ckpt_path, state)
            if callback is not None:
                callback(StepInfo(phase, step, logs, points))
            if stop():
                raise KeyboardInterrupt
        if bar is not None:
            bar.close()


class _Contours:
    """The targets' contour maps and their distance fields, computed once per fit."""

    def __init__(self, targets: torch.Tensor, masks: torch.Tensor | None) -> None:
        from vecsketch.losses.region import distance_to_region
        from vecsketch.losses.structure import contour_map

        self.maps = contour_map(targets, masks)
        self.distance = distance_to_region(self.maps > 0.5).to(targets.device)


class _Reanchor:
    """The re-anchoring of the main phase (:func:`~vecsketch.init.reanchor_strokes`); the
    sketch's ink is rendered when it is due."""

    def __init__(self, config, contours, motion, widths, colors, group) -> None:
        self.config, self.group = config, group
        self.motion, self.widths, self.colors = motion, widths, colors
        self.contours, self.distance = contours.maps, contours.distance
        self.size = contours.maps.shape[-2:]
        self.log: list[dict[str, Any]] = []

    def due(self, step: int, total: int) -> bool:
        c = self.config
        return step > 0 and step % c.reanchor_every == 0 and step <= c.reanchor_until * total

    def __call__(self, points, opt, step: int, total: int, g: torch.Generator) -> int:
        from vecsketch.imaging import ink
        from vecsketch.init import reanchor_strokes

        if not self.due(step, total):
            return 0
        c = self.config
        h, w = self.size
        with torch.no_grad():
            drawn = render_strokes(points.detach(), self.widths,
                                   self.colors.expand(points.shape[0], -1, -1), height=h, width=w)
            res = reanchor_strokes(points.detach(), contours=self.contours, distance=self.distance,
                                   ink=ink(drawn), motion=self.motion,
                                   length=_initial_length(c, h, w),
                                   max_fraction=c.reanchor_fraction, generator=g)  # fmt: skip
            new = res.points
            if self.group is not None:  # every process continues from rank 0's choice
                new = _broadcast(self.group, new)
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


class _StopRequest:
    """True after a step when Ctrl-C or SIGTERM reached this process or, when distributed, any
    process: all stop after the same step (nobody is left waiting in a collective)."""

    def __init__(self, flag: InterruptFlag, group: object) -> None:
        self.flag, self.group = flag, group

    def __call__(self) -> bool:
        if self.group is None:
            return self.flag.hit
        import torch.distributed as dist

        hit = torch.tensor([1.0 if self.flag.hit else 0.0])
        dist.all_reduce(hit, op=dist.ReduceOp.MAX, group=self.group)
        return bool(hit.item() > 0)


def _broadcast(group: object, x: torch.Tensor) -> torch.Tensor:
    from vecsketch.distributed import broadcast_tensors

    x = x.contiguous().clone()
    broadcast_tensors([x], group)
    return x


def _initial_length(config: SketchConfig, height: int, width: int) -> float:
    """A new stroke's length in pixels: ``stroke_length`` of the canvas (contour strokes), or
    the typical span of the paper's three random-walk steps."""
    side = max(height, width)
    return config.stroke_length * side if config.init == "contours" else 6 * config.init_step * side


def _needs_images(loss: torch.nn.Module) -> bool:
    return bool({"rendered", "targets"} & set(getattr(loss, "requires", ("rendered",))))


def _combined(cls, terms: dict):
    if not terms:
        return None
    return cls({k: v[0] for k, v in terms.items()}, {k: v[1] for k, v in terms.items()})


def _clip_on(clip, device: torch.device, dtype: torch.dtype):
    """The clip's frames (and masks) on ``device`` in ``dtype``: the sketcher's own working copy
    (the caller's clip is not changed)."""
    if clip.frames.device == device and clip.frames.dtype == dtype:
        return clip
    return dataclasses.replace(
        clip,
        frames=clip.frames.to(device=device, dtype=dtype),
        masks=None if clip.masks is None else clip.masks.to(device),
    )


@dataclass
class _Step:
    """One optimisation step: the step's frames and seeds from the sketcher's generator, then
    :func:`~vecsketch.losses.backward_step` (chunks of frames, a backward per chunk)."""

    frame_loss: Any
    point_loss: Any
    context: Any
    targets: torch.Tensor
    widths: torch.Tensor
    colors: torch.Tensor
    frames_per_step: int | None
    frames_per_chunk: int | None
    masks: torch.Tensor | None = None
    process_group: Any = None
    reanchor: Any = None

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

    def __call__(self, points, step, g, with_frames: bool):
        from vecsketch.losses import backward_step

        frame_loss = self.frame_loss if with_frames else None
        sel, seeds = self.select(points.shape[0], g)  # drawn every step: the stream stays aligned
        ctx = self.context(points=points, widths=self.widths, step=step, generator=g)
        res = backward_step(ctx, frame_loss=frame_loss, point_loss=self.point_loss,
                            render=lambda idx: self.render(points, idx), targets=self.targets,
                            frames=sel, seeds=seeds, frames_per_chunk=self.frames_per_chunk,
                            process_group=self.process_group, masks=self.masks)  # fmt: skip
        sec = res.seconds
        timing = dict(render=sec["render"], semantic=sec["frames"], consistency=sec["points"],
                      backward=sec["backward"] + sec["reduce"], optimizer=0.0)  # fmt: skip
        return dict(res.terms, total=res.total), timing

"""``VideoSketcher``: the paper's pipeline composed from the library's parts (no maths of its own).

    atlas   = fit_atlas(clip)                                  (or one you trained)
    init    = cross_frame_init(frames, N) -> warmup(..., atlas.map_foreground)
    widths  = stroke_widths(points, w)                          (the width rule)
    points  = argmin  w_sem * L_semantic + w_cons * L_consistency   (Adam on positions only)
    refine  = argmin  L_consistency                             (optional, reference: 500 steps)

With ``frame_wise=True`` it is the per-frame baseline instead: no atlas, every frame initialised
independently, consistency weight 0 ("frame-wise CLIPasso").
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from vecsketch._checks import describe, require_positive_int
from vecsketch.checkpoint import load_checkpoint, save_checkpoint
from vecsketch.raster import render_strokes
from vecsketch.sketch_video import SketchVideo

__all__ = ["SketchConfig", "VideoSketcher", "StepInfo"]


@dataclass
class SketchConfig:
    """Every setting of :class:`VideoSketcher` (plain values: it is saved in checkpoints).

    Strokes and optimisation:
        num_strokes: N strokes per frame (the same index is the same stroke in every frame).
        steps: Adam steps of the main phase (reference code: 1201).
        refine_steps: steps of consistency-only refinement afterwards (reference code: 500).
        warmup_steps: warm-up steps of the propagated strokes through the atlas (paper: 300).
        width: base stroke width in pixels (w); per-frame widths follow the width rule.
        width_rule: apply sc_t = (sum D^t / max_i sum D^i)^(1/gamma) (False: constant width).
        gamma, width_method: the width rule's exponent and "paper" | "reference" variant.
        w_semantic, w_consistency: loss weights (paper: 200 and 3).
        lr: Adam learning rate on the control points, pixels per step (paper: 1.0).
        frames_per_step: frames rendered and compared per step (None = all; reference: 22/49).
        init_step: random-walk step of the initial control points, fraction of the canvas.
        temperature: softmax temperature of the point sampling (CLIPasso: 0.3).
        frame_wise: the per-frame baseline (no atlas, independent init, no consistency).
        mask_targets: with masks, compare against frames whitened outside the mask (the paper's
            preprocessing: only the object is sketched).
    Semantic loss:
        clip_weights: CLIP weights file for the semantic loss; None looks in
            ``$VECSKETCH_CLIP_WEIGHTS`` / ``~/.cache/clip`` and otherwise falls back to the
            weights-free :class:`~vecsketch.losses.EdgeStructureLoss` (with a warning).
        clip_model: architecture of those weights ("RN101" default, as the paper).
        semantic_options: keyword arguments of the semantic loss.
    Atlas (when ``fit`` is not given one):
        atlas_preset: "default" (CPU minutes) or "nla".
        atlas_steps, atlas_seconds: training budget (whichever ends first).
    Run:
        seed, device ("cpu" | "cuda"), dtype ("float32" | "float64"),
        checkpoint_every: steps between checkpoints (with a checkpoint folder),
        progress: tqdm bars.
    """

    num_strokes: int = 32
    steps: int = 300
    refine_steps: int = 0
    warmup_steps: int = 300
    width: float = 1.5
    width_rule: bool = True
    gamma: float = 3.0
    width_method: str = "paper"
    w_semantic: float = 200.0
    w_consistency: float = 3.0
    lr: float = 1.0
    frames_per_step: int | None = 4
    init_step: float = 0.025
    temperature: float = 0.3
    frame_wise: bool = False
    mask_targets: bool = True
    clip_weights: str | None = None
    clip_model: str = "RN101"
    semantic_options: dict[str, Any] = field(default_factory=dict)
    atlas_preset: str = "default"
    atlas_steps: int | None = None
    atlas_seconds: float | None = 120.0
    seed: int = 0
    device: str = "cpu"
    dtype: str = "float32"
    checkpoint_every: int = 50
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("num_strokes", "checkpoint_every"):
            require_positive_int(name, getattr(self, name))
        for name in ("steps", "refine_steps", "warmup_steps"):
            require_positive_int(name, getattr(self, name), minimum=0)
        if self.frames_per_step is not None:
            require_positive_int("frames_per_step", self.frames_per_step)
        for name in ("width", "lr", "gamma", "init_step", "temperature"):
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, (int, float))
                or not math.isfinite(v)
                or v <= 0
            ):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        for name in ("w_semantic", "w_consistency"):
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, (int, float))
                or not math.isfinite(v)
                or v < 0
            ):
                raise ValueError(f"{name} must be a number >= 0, got {v!r}")
        if self.width_method not in ("paper", "reference"):
            raise ValueError(
                f"width_method must be 'paper' or 'reference', got {self.width_method!r}"
            )
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        if self.atlas_preset not in ("default", "nla"):
            raise ValueError(f"atlas_preset must be 'default' or 'nla', got {self.atlas_preset!r}")
        if self.atlas_seconds is not None and not self.atlas_seconds > 0:
            raise ValueError(f"atlas_seconds must be > 0 or None, got {self.atlas_seconds!r}")
        try:
            torch.device(self.device)
        except (RuntimeError, TypeError) as exc:
            raise ValueError(
                f"device must be a torch device string like 'cpu' or 'cuda', got {self.device!r}"
            ) from exc

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SketchConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown SketchConfig fields {unknown}")
        return cls(**dict(d))

    def replace(self, **changes: Any) -> SketchConfig:
        return dataclasses.replace(self, **changes)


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
            the one the config describes.
        consistency: a loss to use instead of ``ConsistencyLoss(atlas.map_foreground)``; it is
            called with ``points``.
        extra_losses: more terms, ``{name: (loss, weight)}``, called with the same context
            (``points``, ``rendered``, ``targets``, ``frames``, ``widths``, ``step``).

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
    ) -> None:
        if config is None:
            config = SketchConfig()
        if not isinstance(config, SketchConfig):
            raise TypeError(f"config must be a SketchConfig, got {describe(config)}")
        self.config = config
        self._semantic = semantic
        self._consistency = consistency
        self.extra_losses = dict(extra_losses or {})
        for name, item in self.extra_losses.items():
            if not (isinstance(item, tuple) and len(item) == 2 and callable(item[0])):
                raise TypeError(
                    f"extra_losses[{name!r}] must be a (loss, weight) pair, got {describe(item)}"
                )
        self.atlas = None
        self.timings: dict[str, float] = {}
        self.history: list[dict[str, float]] = []

    # ------------------------------------------------------------------ pieces

    def _device_dtype(self):
        return torch.device(self.config.device), getattr(torch, self.config.dtype)

    def semantic_loss(self) -> torch.nn.Module:
        """The semantic term: the one given to the constructor, else built from the config."""
        if self._semantic is None:
            from vecsketch.losses import semantic_loss

            device, _ = self._device_dtype()
            self._semantic = semantic_loss(
                self.config.clip_weights,
                name=self.config.clip_model,
                device=device,
                semantic_options=self.config.semantic_options or None,
            )
        return self._semantic

    def _train_atlas(self, clip, checkpoint_dir: Path | None, resume: bool):
        from vecsketch.atlas import AtlasConfig, LayeredAtlas, fit_atlas

        path = checkpoint_dir / "atlas.pt" if checkpoint_dir else None
        if path is not None and resume and path.is_file():
            return LayeredAtlas.load(path, map_location=self.config.device)
        cfg = AtlasConfig.from_preset(self.config.atlas_preset, seed=self.config.seed)
        atlas = fit_atlas(
            clip,
            cfg,
            steps=self.config.atlas_steps,
            max_seconds=self.config.atlas_seconds,
            progress=self.config.progress,
            checkpoint_dir=(checkpoint_dir / "atlas_training") if checkpoint_dir else None,
            resume=resume,
        )
        if path is not None:
            atlas.save(path)
        return atlas

    def _initialise(self, frames, masks, atlas, generator):
        from vecsketch.init import cross_frame_init, framewise_init, stroke_widths, warmup

        c = self.config
        kw = dict(masks=masks, generator=generator, temperature=c.temperature, step=c.init_step)
        if c.frame_wise:
            points = framewise_init(frames, c.num_strokes, **kw)
            source = None
        else:
            src, src_frames, points = cross_frame_init(frames, c.num_strokes, **kw)
            if c.warmup_steps > 0:
                points = warmup(points, atlas.map_foreground, src, src_frames, steps=c.warmup_steps,
                                progress=c.progress)  # fmt: skip
            source = (src, src_frames)
        if c.width_rule and not c.frame_wise and points.shape[0] > 1:
            widths = stroke_widths(
                points, c.width, gamma=c.gamma, method=c.width_method, generator=generator
            )
        else:
            widths = torch.full(
                points.shape[:2], float(c.width), dtype=points.dtype, device=points.device
            )
        return points.detach(), widths.detach(), source

    # ------------------------------------------------------------------ the run

    def fit(
        self,
        clip,
        atlas=None,
        *,
        checkpoint_dir: str | os.PathLike | None = None,
        resume: bool = False,
        callback: Callback | None = None,
    ) -> SketchVideo:
        """Sketch ``clip`` (a :class:`~vecsketch.video.Clip`).

        Args:
            clip: frames (T, 3, H, W) in [0, 1], masks optional (they focus the stroke sampling
                and the atlas on the object).
            atlas: a trained :class:`~vecsketch.atlas.LayeredAtlas` of this clip; trained here
                when None (not used with ``frame_wise``).
            checkpoint_dir: folder for ``sketch.pt`` (every ``checkpoint_every`` steps, at the
                end of each phase and on interruption) and the atlas.
            resume: continue from the checkpoint in ``checkpoint_dir``; a finished run returns
                its result at once.
            callback: called with a :class:`StepInfo` after every step.
        Returns:
            a :class:`~vecsketch.SketchVideo` (CPU tensors) whose ``meta`` holds the config,
            loss history and timings.
        """
        from vecsketch.video import Clip

        if not isinstance(clip, Clip):
            raise TypeError(f"clip must be a vecsketch.video.Clip, got {describe(clip)}")
        c = self.config
        device, dtype = self._device_dtype()
        ckdir = Path(checkpoint_dir) if checkpoint_dir is not None else None
        if resume and ckdir is None:
            raise ValueError("resume=True needs a checkpoint_dir")
        ckpt_path = ckdir / "sketch.pt" if ckdir else None
        frames = clip.frames.to(device=device, dtype=dtype)
        masks = clip.masks.to(device) if clip.masks is not None else None
        T, _, H, W = frames.shape
        targets = frames
        if masks is not None and c.mask_targets:
            m = masks.to(dtype)
            targets = frames * m + (1.0 - m)
        torch.manual_seed(c.seed)
        g = torch.Generator(device=device).manual_seed(c.seed)

        state = None
        if resume and ckpt_path is not None and ckpt_path.is_file():
            state = load_checkpoint(ckpt_path, map_location=device)
            saved = dict(state["config"])
            # only the budget may change between an interrupted run and its resumption
            budget = (
                "steps",
                "refine_steps",
                "checkpoint_every",
                "progress",
                "atlas_seconds",
                "atlas_steps",
            )
            mismatch = {k for k in saved if k not in budget and saved[k] != getattr(c, k)}
            if mismatch:
                raise ValueError(
                    f"cannot resume from {ckpt_path}: settings changed ({sorted(mismatch)})"
                )
            if tuple(state["shape"]) != (T, H, W):
                raise ValueError(
                    f"cannot resume from {ckpt_path}: it was made for a {state['shape']} clip"
                )

        t_start = time.perf_counter()
        if not c.frame_wise:
            if atlas is None:
                atlas = self._train_atlas(clip, ckdir, resume)
            atlas = atlas.to(device) if hasattr(atlas, "to") else atlas
            for p in atlas.parameters():
                p.requires_grad_(False)
            atlas.eval()
        self.atlas = atlas
        self.timings["atlas_seconds"] = time.perf_counter() - t_start

        if state is None:
            t0 = time.perf_counter()
            points, widths, source = self._initialise(frames, masks, atlas, g)
            self.timings["init_seconds"] = time.perf_counter() - t0
            state = dict(config=c.to_dict(), shape=[T, H, W], done={"main": 0, "refine": 0}, points=points.cpu(),
                         widths=widths.cpu(), optimizer=None, rng=g.get_state(), history=[])  # fmt: skip
            if source is not None:
                state["source_points"], state["source_frames"] = source[0].cpu(), source[1].cpu()
            if ckpt_path is not None:
                save_checkpoint(ckpt_path, state)
        else:
            g.set_state(state["rng"])
        self.history = list(state["history"])

        points = state["points"].to(device=device, dtype=dtype).clone().requires_grad_(True)
        widths = state["widths"].to(device=device, dtype=dtype)
        colors = torch.zeros(c.num_strokes, 4, dtype=dtype, device=device)
        colors[:, 3] = 1.0
        semantic = self.semantic_loss() if c.w_semantic > 0 else None
        consistency = None
        if not c.frame_wise and c.w_consistency > 0:
            if self._consistency is not None:
                consistency = self._consistency
            else:
                from vecsketch.losses import ConsistencyLoss

                consistency = ConsistencyLoss(atlas.map_foreground)
        opt = torch.optim.Adam([points], lr=c.lr)
        if state.get("optimizer") is not None:
            opt.load_state_dict(state["optimizer"])

        # Each phase continues from its own count of finished steps, so a resumed run may also
        # raise either budget.
        phases = [("main", c.steps), ("refine", c.refine_steps if consistency is not None else 0)]
        try:
            for phase, total in phases:
                self._run_phase(phase, state["done"][phase], total, points, widths, colors, targets,
                                semantic, consistency, opt, g, state, ckpt_path, callback)  # fmt: skip
        except KeyboardInterrupt:
            # state holds the last finished step (see _snapshot): save exactly that
            if ckpt_path is not None:
                save_checkpoint(ckpt_path, state)
            raise
        if ckpt_path is not None:
            save_checkpoint(ckpt_path, state)
        self.timings["total_seconds"] = time.perf_counter() - t_start
        meta = dict(config=c.to_dict(), history=self.history, timings=dict(self.timings),
                    source=clip.source, semantic=type(semantic).__name__ if semantic is not None else None)  # fmt: skip
        return SketchVideo(
            points.detach().cpu(), widths.cpu(), colors.cpu(), H, W, float(clip.fps), meta
        )

    def _snapshot(self, state, phase, step, points, opt, g):
        """Record a finished step in ``state`` (copies: a later interruption cannot corrupt it)."""
        state["done"] = dict(state["done"], **{phase: step})
        state.update(points=points.detach().cpu().clone(),
                     optimizer=copy.deepcopy(opt.state_dict()), rng=g.get_state(),
                     history=list(self.history))  # fmt: skip

    def _run_phase(self, phase, first, total, points, widths, colors, frames, semantic, consistency,
                   opt, g, state, ckpt_path, callback):  # fmt: skip
        c = self.config
        T, _, H, W = frames.shape
        if first >= total:
            return
        use_semantic = phase == "main" and semantic is not None
        bar = None
        if c.progress:
            from tqdm.auto import tqdm

            bar = tqdm(
                total=total, initial=first, desc=f"sketch ({phase})", unit="step", leave=False
            )
        clamp_lo = torch.tensor([-0.1 * W, -0.1 * H], dtype=points.dtype, device=points.device)
        clamp_hi = torch.tensor([1.1 * W, 1.1 * H], dtype=points.dtype, device=points.device)
        for step in range(first, total):
            timing = dict.fromkeys(_STAGES, 0.0)
            logs: dict[str, float] = {}
            loss = points.new_zeros(())
            rendered = targets = sel = None
            t0 = time.perf_counter()
            needs_render = use_semantic or any(
                "rendered" in getattr(lf, "requires", ("rendered",))
                for lf, _ in self.extra_losses.values()
            )
            if needs_render:
                k = T if c.frames_per_step is None else min(c.frames_per_step, T)
                sel = torch.randperm(T, generator=g, device=points.device)[:k].sort().values
                rendered = render_strokes(points[sel], widths[sel], colors.expand(len(sel), -1, -1),
                                          height=H, width=W)  # fmt: skip
                targets = frames[sel]
            t1 = time.perf_counter()
            timing["render"] = t1 - t0
            ctx = dict(
                points=points,
                rendered=rendered,
                targets=targets,
                frames=sel,
                widths=widths,
                step=step,
            )
            if use_semantic:
                v = semantic(**ctx)
                loss = loss + c.w_semantic * v
                logs["semantic"] = c.w_semantic * float(v.detach())
            t2 = time.perf_counter()
            timing["semantic"] = t2 - t1
            if consistency is not None:
                v = consistency(points=points)
                loss = loss + c.w_consistency * v
                logs["consistency"] = c.w_consistency * float(v.detach())
            for name, (lf, weight) in self.extra_losses.items():
                if weight:
                    v = lf(**ctx)
                    loss = loss + weight * v
                    logs[name] = weight * float(v.detach())
            t3 = time.perf_counter()
            timing["consistency"] = t3 - t2
            logs["total"] = float(loss.detach())
            if not math.isfinite(logs["total"]):
                raise FloatingPointError(
                    f"the loss became {logs['total']} at {phase} step {step}: {logs}"
                )
            opt.zero_grad(set_to_none=True)
            if loss.requires_grad:
                loss.backward()
            t4 = time.perf_counter()
            timing["backward"] = t4 - t3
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
        if bar is not None:
            bar.close()

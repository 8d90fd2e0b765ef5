"""Training a layered neural atlas on a clip: :func:`fit_atlas`.

Each step draws ``samples`` pixels as 2x2 patches (so the image-gradient and local-rigidity terms
come from the patch's own finite differences, without extra network passes), follows the
forward or backward optical flow from one pixel of each patch, and minimises the weighted NLA
losses (:mod:`vecsketch.atlas.losses`) with Adam. Training is seeded and deterministic on the
CPU; checkpoints hold the model, the optimiser, the sampler's RNG state and the step, so
``resume=True`` continues exactly where a run stopped.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import torch

from vecsketch._checks import require_number, require_positive_int
from vecsketch.atlas import losses as L
from vecsketch.atlas.color import BACKGROUND, FOREGROUND
from vecsketch.atlas.config import AtlasConfig
from vecsketch.atlas.model import LayeredAtlas
from vecsketch.checkpoint import (
    check_resumable,
    clip_fingerprint,
    load_checkpoint,
    save_checkpoint,
)
from vecsketch.distributed import (
    all_gather_int64,
    all_reduce_gradients,
    all_reduce_sum,
    broadcast_module,
    broadcast_tensors,
    rank_world,
    resolve_process_group,
)
from vecsketch.flow import FlowField, compute_flow
from vecsketch.phases import PhaseRunner, raise_on_every_rank
from vecsketch.video import Clip

CHECKPOINT_NAME = "atlas_train.pt"
TRAIN_FORMAT = "vecsketch.atlas-train/1"
# Settings that may change between a run and its resumption (budget and bookkeeping only).
_RESUMABLE_CHANGES = {"steps", "max_seconds", "checkpoint_every"}


class _Data:
    """The clip laid out for fast gathers: every per-pixel quantity as a flat (T H W, ...) table."""

    def __init__(self, clip, flow, dtype: torch.dtype, device: torch.device) -> None:
        t, _, h, w = clip.frames.shape
        self.t, self.h, self.w = t, h, w
        self.rgb = clip.frames.to(device, dtype).permute(0, 2, 3, 1).reshape(-1, 3).contiguous()
        self.mask = None
        self.fg_anchors = None
        if clip.masks is not None:
            m = clip.masks.to(device)[:, 0]
            self.mask = m.reshape(-1).to(dtype)
            anchor_ok = torch.zeros_like(m)
            anchor_ok[:, : h - 1, : w - 1] = True
            self.fg_anchors = torch.nonzero((m & anchor_ok).reshape(-1)).reshape(-1)
            if len(self.fg_anchors) == 0:
                self.fg_anchors = None
        n = t * h * w
        self.fwd = torch.zeros(n, 2, dtype=dtype, device=device)
        self.bwd = torch.zeros(n, 2, dtype=dtype, device=device)
        self.fwd_ok = torch.zeros(n, dtype=dtype, device=device)
        self.bwd_ok = torch.zeros(n, dtype=dtype, device=device)
        if flow is not None and t > 1:
            per = h * w
            # forward[k] lives on frame k's pixels, backward[k] on frame k+1's.
            self.fwd[: (t - 1) * per] = (
                flow.forward.to(device, dtype).permute(0, 2, 3, 1).reshape(-1, 2)
            )
            self.bwd[per:] = flow.backward.to(device, dtype).permute(0, 2, 3, 1).reshape(-1, 2)
            self.fwd_ok[: (t - 1) * per] = flow.forward_mask.to(device, dtype).reshape(-1)
            self.bwd_ok[per:] = flow.backward_mask.to(device, dtype).reshape(-1)
        self.has_flow = flow is not None and t > 1


def _make_optimizer(atlas: LayeredAtlas, cfg: AtlasConfig) -> torch.optim.Adam:
    groups: list[dict[str, Any]] = []
    for mapping in (atlas.mapping_fg, atlas.mapping_bg):
        if mapping.kind == "grid":
            groups.append({"params": [mapping.affine], "lr": cfg.lr_affine, "name": "affine"})
            groups.append(
                {
                    "params": list(mapping.residual.parameters()),
                    "lr": cfg.lr_mapping,
                    "name": "mapping",
                }
            )
        else:
            groups.append(
                {"params": list(mapping.parameters()), "lr": cfg.lr_mapping, "name": "mapping"}
            )
    groups.append(
        {"params": list(atlas.alpha_net.parameters()), "lr": cfg.lr_alpha, "name": "alpha"}
    )
    groups.append({"params": list(atlas.color.parameters()), "lr": cfg.lr_color, "name": "color"})
    for g in groups:
        g["base_lr"] = g["lr"]
    kwargs: dict[str, Any] = {}
    p = next(atlas.parameters())
    if p.device.type == "cpu" or p.device.type == "cuda":
        kwargs["fused"] = True  # one kernel for all parameters: several times faster on CPU
    try:
        return torch.optim.Adam(groups, **kwargs)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(groups)


class _Trainer:
    def __init__(
        self,
        atlas: LayeredAtlas,
        data: _Data,
        cfg: AtlasConfig,
        gen: torch.Generator,
        group: Any = None,
    ):
        self.atlas, self.data, self.cfg, self.gen = atlas, data, cfg, gen
        p = next(atlas.parameters())
        self.dtype, self.device = p.dtype, p.device
        self.norm = atlas.norm
        self.group = group
        self.rank, self.world = rank_world(group)

    # -------------------------------------------------------------- sampling
    def _randint(self, hi: int, n: int) -> torch.Tensor:
        return torch.randint(0, hi, (n,), generator=self.gen).to(self.device)

    def _anchors(self, n: int) -> torch.Tensor:
        d, cfg = self.data, self.cfg
        n_fg = 0
        if d.fg_anchors is not None:
            n_fg = int(round(cfg.foreground_fraction * n))
        n_uni = n - n_fg
        t = self._randint(d.t, n_uni)
        i = self._randint(d.h - 1, n_uni)
        j = self._randint(d.w - 1, n_uni)
        idx = (t * d.h + i) * d.w + j
        if n_fg:
            fg = d.fg_anchors
            assert fg is not None  # n_fg > 0 only with foreground anchors
            idx = torch.cat((idx, fg[self._randint(len(fg), n_fg)]))
        return idx

    def _coords(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        d = self.data
        j = idx % d.w
        i = (idx // d.w) % d.h
        t = idx // (d.w * d.h)
        xy = torch.stack((j, i), -1).to(self.dtype) + 0.5
        return xy, t.to(self.dtype)

    def patches_per_step(self) -> int:
        return max(1, self.cfg.samples // 4)

    def _count(self, c: int) -> int | None:
        """The global normaliser of a mean over ``c`` values when this process holds a share of
        them (None in one process: the plain mean, bit for bit the one-process numbers)."""
        return None if self.world == 1 else c

    def _ratios(
        self, sums: dict[str, tuple[torch.Tensor, torch.Tensor]]
    ) -> dict[str, torch.Tensor]:
        """Weighted means sum(w d) / max(sum(w), 1) from this process's (numerator, weight) sums;
        distributed, the global sums come from one all-reduce of the detached scalars."""
        if self.world == 1:
            return {k: L.weighted_mean(num, den) for k, (num, den) in sums.items()}
        names = list(sums)
        totals = torch.stack([x.detach() for k in names for x in sums[k]])
        all_reduce_sum([totals], self.group)
        return {
            k: L.ratio_share(*sums[k], totals[2 * i], totals[2 * i + 1])
            for i, k in enumerate(names)
        }

    # -------------------------------------------------------------- one step
    def losses(self, step: int) -> dict[str, torch.Tensor]:
        """The step's loss terms. Every process draws the same full batch of ``N`` patches (the
        generator advances as in one process) and evaluates its own contiguous slice; each term
        is then this process's share, and the shares sum to the one-process term."""
        d, cfg, atlas = self.data, self.cfg, self.atlas
        n_all = self.patches_per_step()
        a = self._anchors(n_all)
        use_flow = d.has_flow and (cfg.flow_weight > 0 or cfg.alpha_flow_weight > 0)
        if use_flow:
            coin = torch.rand(n_all, generator=self.gen).to(self.device)
        lo, hi = self.rank * n_all // self.world, (self.rank + 1) * n_all // self.world
        if self.world > 1:
            a = a[lo:hi]
            if use_flow:
                coin = coin[lo:hi]
        n = hi - lo  # this process's patches
        cnt = self._count
        patch = torch.stack((a, a + 1, a + d.w, a + d.w + 1), 1)  # (n, 4): 00, 01, 10, 11
        xy, t = self._coords(patch.reshape(-1))
        pts = [self.norm.xyt(xy, t)]
        xy_a, t_a = xy.view(n, 4, 2)[:, 0], t.view(n, 4)[:, 0]

        if use_flow:
            # Follow the forward or the backward flow (chosen at random, the other one where the
            # first does not exist), weighted by its consistency mask.
            pick_fwd = coin < 0.5
            pick_fwd = torch.where(t_a >= d.t - 1, torch.zeros_like(pick_fwd), pick_fwd)
            pick_fwd = torch.where(t_a <= 0, torch.ones_like(pick_fwd), pick_fwd)
            flow = torch.where(pick_fwd[:, None], d.fwd[a], d.bwd[a])
            valid = torch.where(pick_fwd, d.fwd_ok[a], d.bwd_ok[a])
            t_q = t_a + torch.where(pick_fwd, 1.0, -1.0).to(self.dtype)
            pts.append(self.norm.xyt(xy_a + flow, t_q))

        glob = step < cfg.global_rigidity_steps and (
            cfg.global_rigidity_fg_weight > 0 or cfg.global_rigidity_bg_weight > 0
        )
        if glob:
            off = cfg.global_rigidity_offset * self.norm.long_side
            # Step towards the frame's interior so both points see the clip.
            hx = torch.where(xy_a[:, 0] + off <= d.w, off, -off).to(self.dtype)
            hy = torch.where(xy_a[:, 1] + off <= d.h, off, -off).to(self.dtype)
            gx = xy_a + torch.stack((hx, torch.zeros_like(hx)), -1)
            gy = xy_a + torch.stack((torch.zeros_like(hy), hy), -1)
            pts.append(self.norm.xyt(torch.cat((gx, gy)), torch.cat((t_a, t_a))))

        xyt = torch.cat(pts)
        m = 4 * n
        uv_f, res_f = atlas.mapping_fg.split(xyt)
        uv_b, res_b = atlas.mapping_bg.split(xyt)
        n_alpha = m + (n if use_flow else 0)
        alpha_all = atlas.alpha_net(xyt[:n_alpha])
        alpha = alpha_all[:m]
        rgb_f = atlas.color(uv_f[:m], FOREGROUND)
        rgb_b = atlas.color(uv_b[:m], BACKGROUND)
        rgb = alpha * rgb_f + (1 - alpha) * rgb_b
        target = d.rgb[patch.reshape(-1)]
        out: dict[str, torch.Tensor] = {}
        out["rgb"] = L.rgb_loss(rgb, target, cnt(4 * n_all))
        if cfg.gradient_weight > 0:
            pr, gt = rgb.view(n, 4, 3), target.view(n, 4, 3)
            pd = torch.stack(
                (
                    pr[:, 1] - pr[:, 0],
                    pr[:, 3] - pr[:, 2],
                    pr[:, 2] - pr[:, 0],
                    pr[:, 3] - pr[:, 1],
                ),
                1,
            )
            gd = torch.stack(
                (
                    gt[:, 1] - gt[:, 0],
                    gt[:, 3] - gt[:, 2],
                    gt[:, 2] - gt[:, 0],
                    gt[:, 3] - gt[:, 1],
                ),
                1,
            )
            # x and y terms, as NLA sums them
            out["gradient"] = 2.0 * L.gradient_loss(pd, gd, cnt(4 * n_all))
        a_w = alpha.detach() if cfg.detach_alpha_weights else alpha
        if cfg.sparsity_weight > 0:
            out["sparsity"] = L.sparsity_loss(rgb_f, a_w, cnt(4 * n_all))
        upp = self.norm.uv_per_pixel
        if cfg.rigidity_weight > 0:
            for name, uv in (("rigidity_fg", uv_f), ("rigidity_bg", uv_b)):
                q = uv[:m].view(n, 4, 2)
                jac = L.jacobian(q[:, 0], q[:, 1], q[:, 2], 1.0, 1.0, upp)
                out[name] = L.rigidity_loss(jac, count=cnt(n_all))
        if use_flow:
            a_p = a_w.view(n, 4)[:, 0]
            fq_f, fq_b = uv_f[m : m + n], uv_b[m : m + n]
            p_f, p_b = uv_f[:m].view(n, 4, 2)[:, 0], uv_b[:m].view(n, 4, 2)[:, 0]
            sums = {}
            if cfg.flow_weight > 0:
                sums["flow_fg"] = L.flow_loss_sums(p_f, fq_f, valid * a_p, upp)
                sums["flow_bg"] = L.flow_loss_sums(p_b, fq_b, valid * (1 - a_p), upp)
            if cfg.alpha_flow_weight > 0:
                a_q = alpha_all[m:]
                sums["alpha_flow"] = L.alpha_flow_loss_sums(alpha.view(n, 4)[:, 0], a_q, valid)
            out.update(self._ratios(sums))
        if glob:
            s = m + (n if use_flow else 0)
            for name, uv in (("global_rigidity_fg", uv_f), ("global_rigidity_bg", uv_b)):
                p0 = uv[:m].view(n, 4, 2)[:, 0]
                jac = L.jacobian(p0, uv[s : s + n], uv[s + n : s + 2 * n], hx, hy, upp)
                out[name] = L.rigidity_loss(jac, count=cnt(n_all))
        if cfg.residual_weight > 0 and res_f is not None:
            assert res_b is not None  # both mappings are of one kind (mapping_kind)
            out["residual"] = (
                L.sample_mean((res_f[:m] ** 2).sum(-1), cnt(4 * n_all))
                + L.sample_mean((res_b[:m] ** 2).sum(-1), cnt(4 * n_all))
            ) / (upp * upp)
        if step < cfg.bootstrap_steps and d.mask is not None and cfg.bootstrap_weight > 0:
            mask = d.mask[patch.reshape(-1)]
            out["bootstrap"] = L.bootstrap_loss(alpha, mask, cnt(4 * n_all))
        return out

    def weight(self, name: str) -> float:
        c = self.cfg
        return {
            "rgb": c.rgb_weight,
            "gradient": c.gradient_weight,
            "sparsity": c.sparsity_weight,
            "rigidity_fg": c.rigidity_weight,
            "rigidity_bg": c.rigidity_weight,
            "flow_fg": c.flow_weight,
            "flow_bg": c.flow_weight,
            "alpha_flow": c.alpha_flow_weight,
            "global_rigidity_fg": c.global_rigidity_fg_weight,
            "global_rigidity_bg": c.global_rigidity_bg_weight,
            "bootstrap": c.bootstrap_weight,
            "residual": c.residual_weight,
        }[name]

    def pretrain(self) -> None:
        """Fit MLP mappings to the scaled identity (NLA's initialisation). Grid mappings are
        built as the exact scaled identity, so there is nothing to fit."""
        cfg, d = self.cfg, self.data
        mappings = [m for m in (self.atlas.mapping_fg, self.atlas.mapping_bg) if m.kind == "mlp"]
        if not mappings or cfg.pretrain_steps == 0:
            return
        params = [p for m in mappings for p in m.parameters()]
        opt = torch.optim.Adam(params, lr=cfg.pretrain_lr)
        for _ in range(cfg.pretrain_steps):
            idx = torch.randint(0, d.t * d.h * d.w, (cfg.samples,), generator=self.gen).to(
                self.device
            )
            xy, t = self._coords(idx)
            xyt = self.norm.xyt(xy, t)
            target = mappings[0].identity_target(xyt)
            loss = cast(torch.Tensor, sum(L.identity_loss(m(xyt), target) for m in mappings))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()


def fit_atlas(
    clip: Clip,
    config: AtlasConfig | None = None,
    *,
    steps: int | None = None,
    max_seconds: float | None = None,
    progress: bool = True,
    checkpoint_dir: str | os.PathLike | None = None,
    resume: bool = False,
    flow: FlowField | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
    callback: Callable[[int, dict[str, float], LayeredAtlas], None] | None = None,
    log_every: int = 50,
    process_group: Any = "auto",
    cache: str | os.PathLike | None = None,
) -> LayeredAtlas:
    """Train a layered neural atlas on ``clip`` (or load the one ``cache`` holds).

    Args:
        clip: a :class:`~vecsketch.video.Clip` (frames (T, 3, H, W), optional masks); at least
            2x2 pixels. Without masks training still runs, without alpha bootstrapping.
        config: an :class:`AtlasConfig` (default :meth:`AtlasConfig.default`).
        steps: total optimisation steps (overrides ``config.steps``).
        max_seconds: training time budget in seconds, counted over all resumed runs (overrides
            ``config.max_seconds``). Whichever of steps / seconds ends first stops training
            after a finished step. Learning rates decay with the larger of the two progress
            fractions, so time-limited runs are reproducible only up to where the clock enters.
            Distributed, rank 0's clock decides for every process.
        progress: show a tqdm bar with the loss and the batch PSNR (on rank 0 only).
        checkpoint_dir: write ``atlas_train.pt`` there every ``config.checkpoint_every`` steps,
            at the end and on KeyboardInterrupt (then re-raised). Distributed, rank 0 writes
            and every process reads it on resume (a folder that all of them see).
        resume: continue from the checkpoint in ``checkpoint_dir`` (same clip and settings,
            same number of processes; only the budget may change); starts fresh when there is
            none.
        flow: a precomputed :class:`~vecsketch.flow.FlowField`; default: computed (cached; on
            rank 0 only, and sent to the other processes, when distributed).
        dtype: float32 or float64 parameters.
        device: where to train; default: the clip's device. The clip must already be there.
        callback: called as ``callback(step, logs, atlas)`` after every step (logs: the loss
            terms, ``loss``, the batch ``psnr`` and the training ``seconds`` so far); its time is
            not counted towards ``max_seconds``. The atlas is in train mode: switch to eval and
            back if you evaluate it. Distributed, it runs on every process (the logs are the
            whole step's); a KeyboardInterrupt from it on any process stops all of them at that
            step.
        log_every: record the loss terms in ``atlas.info["history"]`` every this many steps.
        cache: a file for the trained atlas (``LayeredAtlas.save``): when it exists and holds
            an atlas of this clip (its fingerprint) with these settings and dtype, that atlas is
            returned without training; otherwise the atlas is trained and saved there (by rank
            0), replacing what was there (with a warning naming what differed).
        process_group: data-parallel training over ``torch.distributed``
            (:mod:`vecsketch.distributed`): ``"auto"`` uses the default group when it is
            initialised with more than one process, None trains in this process alone, or pass
            a ProcessGroup. Every process must call ``fit_atlas`` with the same clip and
            settings; each evaluates a slice of every step's samples and the gradients are
            summed, so the result equals a one-process run to float rounding.

    Returns:
        the trained :class:`LayeredAtlas` in eval mode (identical on every process);
        ``atlas.info`` holds the number of steps, the training seconds, the stop reason and the
        loss history.
    """
    if not isinstance(clip, Clip):
        raise TypeError(f"clip must be a vecsketch.video.Clip, got {type(clip).__name__}")
    if clip.height < 2 or clip.width < 2:
        raise ValueError(f"clip frames must be at least 2x2 pixels, got {clip.width}x{clip.height}")
    cfg = config if config is not None else AtlasConfig.default()
    if not isinstance(cfg, AtlasConfig):
        raise TypeError(f"config must be an AtlasConfig, got {type(cfg).__name__}")
    if steps is not None:
        cfg = cfg.replace(steps=require_positive_int("steps", steps))
    if max_seconds is not None:
        max_seconds = require_number("max_seconds", max_seconds, minimum=0, exclusive_min=True)
        cfg = cfg.replace(max_seconds=float(max_seconds))
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
    dev = torch.device(device) if device is not None else clip.frames.device
    if clip.frames.device != dev:
        raise ValueError(
            f"clip is on {clip.frames.device} but training was asked on {dev}; move the clip "
            "(vecsketch never moves tensors behind your back)"
        )
    if resume and checkpoint_dir is None:
        raise ValueError("resume=True needs checkpoint_dir")
    ckpt_path = Path(checkpoint_dir) / CHECKPOINT_NAME if checkpoint_dir is not None else None
    group = resolve_process_group(process_group)
    rank, world = rank_world(group)
    fingerprint = clip_fingerprint(clip)
    if world > 1:
        # First, before any other collective: the processes must agree on what they train.
        _check_same_run(group, dev, fingerprint, cfg, dtype, flow, resume, ckpt_path)
        if max(1, cfg.samples // 4) < world:
            raise ValueError(
                f"config.samples={cfg.samples} gives {max(1, cfg.samples // 4)} patches per "
                f"step, fewer than the {world} processes of process_group; expected samples >= "
                f"{4 * world}"
            )

    if cache is not None:
        cached = _cached_atlas(Path(cache), fingerprint, cfg, dtype, dev)
        if cached is not None:
            return cached

    if flow is None and len(clip) > 1 and (cfg.flow_weight > 0 or cfg.alpha_flow_weight > 0):
        flow = _flow_from_main(clip, cfg, group, rank, dev, progress and rank == 0)

    with torch.random.fork_rng(
        devices=[]
    ):  # seed the initialisation without touching the caller's RNG
        torch.manual_seed(cfg.seed)
        atlas = LayeredAtlas(cfg, clip.height, clip.width, len(clip)).to(device=dev, dtype=dtype)
    gen = torch.Generator().manual_seed(cfg.seed)
    data = _Data(clip, flow, dtype, dev)
    trainer = _Trainer(atlas, data, cfg, gen, group)
    opt = _make_optimizer(atlas, cfg)
    step, elapsed = 0, 0.0
    history: list[dict[str, float]] = []

    found = resume and ckpt_path is not None and ckpt_path.is_file()
    if world > 1:
        seen = [bool(r[0]) for r in all_gather_int64([found], group, device=dev)]
        if len(set(seen)) > 1:
            raise ValueError(
                f"{ckpt_path} exists for ranks {[r for r, s in enumerate(seen) if s]} but not for "
                f"ranks {[r for r, s in enumerate(seen) if not s]}: every process must see the "
                "same checkpoint_dir"
            )
    if found:
        assert ckpt_path is not None  # found means it is a file
        error = None
        try:
            state = _read_checkpoint(ckpt_path, fingerprint, cfg, world)
        except Exception as exc:  # raised on every process below, so that none waits
            error = exc
        raise_on_every_rank(error, group, dev, "reading the checkpoint")
        atlas.load_state_dict(state["atlas"]["model"])
        opt.load_state_dict(state["optimizer"])
        for g, base in zip(opt.param_groups, state["base_lrs"], strict=True):
            g["base_lr"] = base
        gen.set_state(state["generator"])
        step, elapsed = int(state["step"]), float(state["elapsed"])
        history = list(state.get("history", []))
    else:
        t0 = time.perf_counter()
        atlas.train()
        trainer.pretrain()
        if cfg.affine_init == "flow" and flow is not None:
            _init_affine_from_flow(atlas, flow, clip.masks, clip.frames,
                                   progress=progress and rank == 0)  # fmt: skip
        elapsed += time.perf_counter() - t0
        if world > 1:
            # Every process built the same atlas from the same seed; rank 0's copy is sent
            # anyway so that nondeterministic kernels (GPU) cannot leave them apart.
            broadcast_module(atlas, group)
            clock = torch.tensor([elapsed if rank == 0 else 0.0], dtype=torch.float64, device=dev)
            all_reduce_sum([clock], group)  # rank 0's clock for everyone
            elapsed = float(clock)

    def save(reason: str, *, together: bool = True) -> None:
        # together: every process calls save at this point (rank 0's failure is then raised
        # on all of them); False after an interrupt that may have left them out of step.
        if ckpt_path is None:
            return
        atlas.info = _info(cfg, step, elapsed, reason, history, fingerprint)
        error = None
        if rank == 0:
            try:
                save_checkpoint(
                    ckpt_path,
                    {
                        "format": TRAIN_FORMAT,
                        "atlas": atlas.state(),
                        "optimizer": opt.state_dict(),
                        "base_lrs": [g["base_lr"] for g in opt.param_groups],
                        "generator": gen.get_state(),
                        "step": step,
                        "elapsed": elapsed,
                        "fingerprint": fingerprint,
                        "history": history,
                        "world_size": world,
                    },
                )
            except Exception as exc:
                error = exc
        if together:
            raise_on_every_rank(error, group, dev, "writing the checkpoint")
        elif error is not None:
            raise error

    params = list(atlas.parameters())
    atlas.train()

    def one_step(i: int) -> dict[str, float] | None:
        nonlocal step
        frac = i / cfg.steps
        if cfg.max_seconds is not None:
            frac = max(frac, runner.elapsed / cfg.max_seconds)
        decay = cfg.lr_final ** min(frac, 1.0)
        for g in opt.param_groups:
            g["lr"] = g["base_lr"] * decay
        parts = trainer.losses(i)
        total = cast(torch.Tensor, sum(trainer.weight(k) * v for k, v in parts.items()))
        opt.zero_grad(set_to_none=True)
        total.backward()
        if world > 1:
            # Each process holds its share of every term: one collective sums the gradients
            # and the loss values.
            values = torch.stack([v.detach() for v in parts.values()] + [total.detach()])
            all_reduce_gradients(params, group, extra=[values])
            parts = dict(zip(parts, values[:-1], strict=True))
            total = values[-1]
        opt.step()
        step = i + 1
        logs = None
        if callback is not None or step % log_every == 0 or runner.progress:
            logs = {k: float(v.detach()) for k, v in parts.items()}
            logs["loss"] = float(total.detach())
            logs["psnr"] = -10 * math.log10(max(logs["rgb"] / 3, 1e-12))
            # the clock as the runner will have it after this step (its time budget's)
            logs["seconds"] = runner.clock()
        if step % log_every == 0 and logs is not None:
            history.append({"step": step, **logs})
        return logs

    def saver(reason: str) -> None:
        nonlocal elapsed
        elapsed = runner.elapsed
        save(reason, together=reason != "interrupted" or world == 1 or runner.agreed)


    runner = PhaseRunner(cfg.steps, first=step, desc="atlas", progress=progress, lead=rank == 0,
                         checkpoint_every=cfg.checkpoint_every if ckpt_path else None,
                         save=saver, process_group=group, device=dev,
                         max_seconds=cfg.max_seconds, elapsed=elapsed, postfix_every=10,
                         postfix=lambda logs: dict(loss=f"{logs['loss']:.3g}",
                                                   psnr=f"{logs['psnr']:.1f}"))  # fmt: skip
    user_callback = None
    if callback is not None:

        def user_callback(i: int, logs) -> None:
            callback(i + 1, logs, atlas)

    try:
        reason = runner.run(one_step, callback=user_callback)
    finally:
        # saver refers back to the runner (a reference cycle): break it, or the process group
        # the runner holds outlives destroy_process_group until a garbage collection
        runner.save = None
    elapsed = runner.elapsed
    save(reason)
    atlas.info = _info(cfg, step, elapsed, reason, history, fingerprint)
    atlas.eval()
    if cache is not None and rank == 0:
        atlas.save(cache)
    return atlas


def _cached_atlas(path: Path, fingerprint: str, cfg: AtlasConfig, dtype, device):
    """The atlas ``path`` holds when it was trained on this clip with these settings and
    dtype; else None (with a warning naming what differed, when there is a file)."""
    if not path.is_file():
        return None
    try:
        atlas = LayeredAtlas.load(path, map_location=device)
    except (ValueError, OSError) as exc:
        warnings.warn(f"the atlas cache {path} cannot be read ({exc}); training anew", UserWarning,
                      stacklevel=3)  # fmt: skip
        return None
    differ = []
    if atlas.info.get("clip_fingerprint") != fingerprint:
        differ.append("the clip")
    old = {k: v for k, v in atlas.config.to_dict().items() if k != "checkpoint_every"}
    new = {k: v for k, v in cfg.to_dict().items() if k != "checkpoint_every"}
    if old != new:
        differ.append(f"settings {sorted(k for k in new if old.get(k) != new[k])}")
    if next(atlas.parameters()).dtype != dtype:
        differ.append("the dtype")
    if differ:
        warnings.warn(f"the atlas cache {path} was trained with another {', '.join(differ)}; "
                      "training anew (it will be replaced)", UserWarning, stacklevel=3)  # fmt: skip
        return None
    return atlas.eval()


def _read_checkpoint(path: Path, fingerprint: str, cfg: AtlasConfig, world: int) -> dict[str, Any]:
    state = load_checkpoint(path, map_location="cpu")
    if state.get("format") != TRAIN_FORMAT:
        raise ValueError(f"{path} is not an atlas training checkpoint")
    if state["fingerprint"] != fingerprint:
        raise ValueError(
            f"{path} was trained on a different clip (fingerprint "
            f"{state['fingerprint']} != {fingerprint})"
        )
    old = AtlasConfig.from_dict(state["atlas"]["config"]).to_dict()
    try:
        check_resumable(path, old, cfg.to_dict(), may_change=sorted(_RESUMABLE_CHANGES))
    except ValueError as exc:
        raise ValueError(f"{exc} (it was trained with different settings)") from None
    saved_world = int(state.get("world_size", 1))
    if saved_world != world:
        raise ValueError(
            f"{path} was written by a run over {saved_world} process(es) but this run has "
            f"{world}; resume it with {saved_world} process(es)"
        )
    return state


def _flow_from_main(clip: Clip, cfg: AtlasConfig, group: Any, rank: int, device,
                    progress: bool = False) -> FlowField:  # fmt: skip
    """The clip's optical flow; distributed, computed (and cached) on rank 0 alone, and sent to
    the others, so that every process trains on the same flow and one writes the cache."""
    if group is None:
        return compute_flow(clip, method=cfg.flow_method, threshold=cfg.flow_threshold,
                            progress=progress)
    error, flow = None, None
    if rank == 0:
        try:
            flow = compute_flow(clip, method=cfg.flow_method, threshold=cfg.flow_threshold,
                                progress=progress)
        except Exception as exc:
            error = exc
    raise_on_every_rank(error, group, device, "computing the optical flow")
    t, h, w = len(clip) - 1, clip.height, clip.width
    if flow is None:
        flow = FlowField(
            torch.zeros(t, 2, h, w),
            torch.zeros(t, 2, h, w),
            torch.zeros(t, 1, h, w, dtype=torch.bool),
            torch.zeros(t, 1, h, w, dtype=torch.bool),
        )
    parts = [flow.forward, flow.backward, flow.forward_mask, flow.backward_mask]
    wire = [x.to(device) for x in parts]  # the backend's device (NCCL: CUDA)
    broadcast_tensors(wire, group)
    return FlowField(*(x.cpu() for x in wire))


def _digest63(*chunks: bytes) -> int:
    h = hashlib.sha256()
    for c in chunks:
        h.update(c)
    return int(h.hexdigest()[:15], 16)  # fits an int64


def _check_same_run(group, device, fingerprint, cfg, dtype, flow, resume, ckpt_path) -> None:
    """Every process of a distributed run must train the same clip with the same settings
    (otherwise the summed gradients mean nothing): compare digests before the first step."""
    flow_digest = 0
    if flow is not None:
        flow_digest = _digest63(
            *(
                x.detach().cpu().contiguous().numpy().tobytes()
                for x in (flow.forward, flow.backward, flow.forward_mask, flow.backward_mask)
            )
        )
    mine = {
        "clip": int(fingerprint[:15], 16),
        "config": _digest63(json.dumps(cfg.to_dict(), sort_keys=True, default=str).encode()),
        "dtype": 64 if dtype == torch.float64 else 32,
        "flow": flow_digest,
        "resume": int(bool(resume)),
        "checkpoint_dir": int(ckpt_path is not None),
    }
    rows = all_gather_int64(list(mine.values()), group, device=device)
    differ = [k for i, k in enumerate(mine) if len({r[i] for r in rows}) > 1]
    if differ:
        raise ValueError(
            f"the processes of process_group called fit_atlas with different {differ}; every "
            "process must pass the same clip, flow, settings, dtype, resume and checkpoint_dir "
            "(or process_group=None to train each process alone)"
        )


@torch.no_grad()
def _init_affine_from_flow(
    atlas: LayeredAtlas, flow, masks, frames, progress: bool = False
) -> None:
    from vecsketch.atlas.init import affine_from_flow

    for mapping, layer in ((atlas.mapping_fg, "foreground"), (atlas.mapping_bg, "background")):
        if mapping.kind != "grid":
            continue
        aff = affine_from_flow(flow, masks, atlas.norm, layer=layer, frames=frames,
                               progress=progress)  # fmt: skip
        if aff is not None:
            mapping.affine.copy_(aff.to(mapping.affine))


def _info(cfg, step, elapsed, reason, history, fingerprint) -> dict[str, Any]:
    return {
        "steps": step,
        "seconds": elapsed,
        "stopped_by": reason,
        "steps_per_second": step / elapsed if elapsed > 0 else 0.0,
        "history": history,
        "clip_fingerprint": fingerprint,
        "preset": cfg.preset,
    }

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
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from vecsketch._checks import require_positive_int
from vecsketch.atlas import losses as L
from vecsketch.atlas.colour import BACKGROUND, FOREGROUND
from vecsketch.atlas.config import AtlasConfig
from vecsketch.atlas.model import LayeredAtlas
from vecsketch.checkpoint import load_checkpoint, save_checkpoint
from vecsketch.flow import FlowField, compute_flow
from vecsketch.interrupt import InterruptFlag
from vecsketch.video import Clip

CHECKPOINT_NAME = "atlas_train.pt"
TRAIN_FORMAT = "vecsketch.atlas-train/1"
# Settings that may change between a run and its resumption (budget and bookkeeping only).
_RESUMABLE_CHANGES = {"steps", "max_seconds", "checkpoint_every"}


def clip_fingerprint(clip) -> str:
    """SHA-256 (first 16 hex digits) of the clip's frames quantised to 8 bits, and its masks."""
    h = hashlib.sha256()
    f = (clip.frames.detach().to("cpu", torch.float64).clamp(0, 1) * 255 + 0.5).floor()
    h.update(f.to(torch.uint8).numpy().tobytes())
    if clip.masks is not None:
        h.update(clip.masks.detach().cpu().numpy().tobytes())
    return h.hexdigest()[:16]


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
    groups.append(
        {"params": list(atlas.colour.parameters()), "lr": cfg.lr_colour, "name": "colour"}
    )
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
    def __init__(self, atlas: LayeredAtlas, data: _Data, cfg: AtlasConfig, gen: torch.Generator):
        self.atlas, self.data, self.cfg, self.gen = atlas, data, cfg, gen
        p = next(atlas.parameters())
        self.dtype, self.device = p.dtype, p.device
        self.norm = atlas.norm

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
            idx = torch.cat((idx, d.fg_anchors[self._randint(len(d.fg_anchors), n_fg)]))
        return idx

    def _coords(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        d = self.data
        j = idx % d.w
        i = (idx // d.w) % d.h
        t = idx // (d.w * d.h)
        xy = torch.stack((j, i), -1).to(self.dtype) + 0.5
        return xy, t.to(self.dtype)

    # -------------------------------------------------------------- one step
    def losses(self, step: int) -> dict[str, torch.Tensor]:
        d, cfg, atlas = self.data, self.cfg, self.atlas
        n = max(1, cfg.samples // 4)
        a = self._anchors(n)
        patch = torch.stack((a, a + 1, a + d.w, a + d.w + 1), 1)  # (n, 4): 00, 01, 10, 11
        xy, t = self._coords(patch.reshape(-1))
        pts = [self.norm.xyt(xy, t)]
        xy_a, t_a = xy.view(n, 4, 2)[:, 0], t.view(n, 4)[:, 0]

        use_flow = d.has_flow and (cfg.flow_weight > 0 or cfg.alpha_flow_weight > 0)
        if use_flow:
            # Follow the forward or the backward flow (chosen at random, the other one where the
            # first does not exist), weighted by its consistency mask.
            pick_fwd = torch.rand(n, generator=self.gen).to(self.device) < 0.5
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
        rgb_f = atlas.colour(uv_f[:m], FOREGROUND)
        rgb_b = atlas.colour(uv_b[:m], BACKGROUND)
        rgb = alpha * rgb_f + (1 - alpha) * rgb_b
        target = d.rgb[patch.reshape(-1)]
        out: dict[str, torch.Tensor] = {}
        out["rgb"] = L.rgb_loss(rgb, target)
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
            out["gradient"] = 2.0 * L.gradient_loss(pd, gd)  # x and y terms, as NLA sums them
        a_w = alpha.detach() if cfg.detach_alpha_weights else alpha
        if cfg.sparsity_weight > 0:
            out["sparsity"] = L.sparsity_loss(rgb_f, a_w)
        upp = self.norm.uv_per_pixel
        if cfg.rigidity_weight > 0:
            for name, uv in (("rigidity_fg", uv_f), ("rigidity_bg", uv_b)):
                q = uv[:m].view(n, 4, 2)
                out[name] = L.rigidity_loss(L.jacobian(q[:, 0], q[:, 1], q[:, 2], 1.0, 1.0, upp))
        if use_flow:
            a_p = a_w.view(n, 4)[:, 0]
            fq_f, fq_b = uv_f[m : m + n], uv_b[m : m + n]
            p_f, p_b = uv_f[:m].view(n, 4, 2)[:, 0], uv_b[:m].view(n, 4, 2)[:, 0]
            if cfg.flow_weight > 0:
                out["flow_fg"] = L.flow_loss(p_f, fq_f, valid * a_p, upp)
                out["flow_bg"] = L.flow_loss(p_b, fq_b, valid * (1 - a_p), upp)
            if cfg.alpha_flow_weight > 0:
                out["alpha_flow"] = L.alpha_flow_loss(alpha.view(n, 4)[:, 0], alpha_all[m:], valid)
        if glob:
            s = m + (n if use_flow else 0)
            for name, uv in (("global_rigidity_fg", uv_f), ("global_rigidity_bg", uv_b)):
                p0 = uv[:m].view(n, 4, 2)[:, 0]
                jac = L.jacobian(p0, uv[s : s + n], uv[s + n : s + 2 * n], hx, hy, upp)
                out[name] = L.rigidity_loss(jac)
        if cfg.residual_weight > 0 and res_f is not None:
            out["residual"] = (
                (res_f[:m] ** 2).sum(-1).mean() + (res_b[:m] ** 2).sum(-1).mean()
            ) / (upp * upp)
        if step < cfg.bootstrap_steps and d.mask is not None and cfg.bootstrap_weight > 0:
            out["bootstrap"] = L.bootstrap_loss(alpha, d.mask[patch.reshape(-1)])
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
            loss = sum(L.identity_loss(m(xyt), target) for m in mappings)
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
) -> LayeredAtlas:
    """Train a layered neural atlas on ``clip``.

    Args:
        clip: a :class:`~vecsketch.video.Clip` (frames (T, 3, H, W), optional masks); at least
            2x2 pixels. Without masks training still runs, without alpha bootstrapping.
        config: an :class:`AtlasConfig` (default :meth:`AtlasConfig.default`).
        steps: total optimisation steps (overrides ``config.steps``).
        max_seconds: training time budget in seconds, counted over all resumed runs (overrides
            ``config.max_seconds``). Whichever of steps / seconds ends first stops training
            after a finished step. Learning rates decay with the larger of the two progress
            fractions, so time-limited runs are reproducible only up to where the clock enters.
        progress: show a tqdm bar with the loss and the batch PSNR.
        checkpoint_dir: write ``atlas_train.pt`` there every ``config.checkpoint_every`` steps,
            at the end and on KeyboardInterrupt (then re-raised).
        resume: continue from the checkpoint in ``checkpoint_dir`` (same clip and settings;
            only the budget may change); starts fresh when there is none.
        flow: a precomputed :class:`~vecsketch.flow.FlowField`; default: computed (cached).
        dtype: float32 or float64 parameters.
        device: where to train; default: the clip's device. The clip must already be there.
        callback: called as ``callback(step, logs, atlas)`` after every step (logs: the loss
            terms, ``loss``, the batch ``psnr`` and the training ``seconds`` so far); its time is
            not counted towards ``max_seconds``. The atlas is in train mode: switch to eval and
            back if you evaluate it.
        log_every: record the loss terms in ``atlas.info["history"]`` every this many steps.

    Returns:
        the trained :class:`LayeredAtlas` in eval mode; ``atlas.info`` holds the number of
        steps, the training seconds, the stop reason and the loss history.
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
        if not (isinstance(max_seconds, (int, float)) and max_seconds > 0):
            raise ValueError(f"max_seconds must be a positive number, got {max_seconds!r}")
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

    if flow is None and len(clip) > 1 and (cfg.flow_weight > 0 or cfg.alpha_flow_weight > 0):
        flow = compute_flow(clip, method=cfg.flow_method, threshold=cfg.flow_threshold)
    fingerprint = clip_fingerprint(clip)

    with torch.random.fork_rng(
        devices=[]
    ):  # seed the initialisation without touching the caller's RNG
        torch.manual_seed(cfg.seed)
        atlas = LayeredAtlas(cfg, clip.height, clip.width, len(clip)).to(device=dev, dtype=dtype)
    gen = torch.Generator().manual_seed(cfg.seed)
    data = _Data(clip, flow, dtype, dev)
    trainer = _Trainer(atlas, data, cfg, gen)
    opt = _make_optimizer(atlas, cfg)
    step, elapsed = 0, 0.0
    history: list[dict[str, float]] = []

    state = None
    if resume and ckpt_path is not None and ckpt_path.is_file():
        state = load_checkpoint(ckpt_path, map_location="cpu")
        if state.get("format") != TRAIN_FORMAT:
            raise ValueError(f"{ckpt_path} is not an atlas training checkpoint")
        if state["fingerprint"] != fingerprint:
            raise ValueError(
                f"{ckpt_path} was trained on a different clip (fingerprint "
                f"{state['fingerprint']} != {fingerprint})"
            )
        old = AtlasConfig.from_dict(state["atlas"]["config"]).to_dict()
        new = cfg.to_dict()
        diff = sorted(k for k in new if new[k] != old[k] and k not in _RESUMABLE_CHANGES)
        if diff:
            raise ValueError(f"{ckpt_path} was trained with different settings: {diff}")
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
            _init_affine_from_flow(atlas, flow, clip.masks, clip.frames)
        elapsed += time.perf_counter() - t0

    def save(reason: str) -> None:
        if ckpt_path is None:
            return
        atlas.info = _info(cfg, step, elapsed, reason, history, fingerprint)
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
            },
        )

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.steps, initial=step, desc="atlas", unit="step", dynamic_ncols=True)
    reason = "steps"
    atlas.train()
    try:
        with InterruptFlag() as flag:
            t_start = time.perf_counter()
            base_elapsed = elapsed
            while step < cfg.steps:
                if cfg.max_seconds is not None and elapsed >= cfg.max_seconds:
                    reason = "max_seconds"
                    break
                frac = step / cfg.steps
                if cfg.max_seconds is not None:
                    frac = max(frac, elapsed / cfg.max_seconds)
                decay = cfg.lr_final ** min(frac, 1.0)
                for g in opt.param_groups:
                    g["lr"] = g["base_lr"] * decay
                parts = trainer.losses(step)
                total = sum(trainer.weight(k) * v for k, v in parts.items())
                opt.zero_grad(set_to_none=True)
                total.backward()
                opt.step()
                step += 1
                elapsed = base_elapsed + (time.perf_counter() - t_start)
                logs = None
                if callback is not None or step % log_every == 0 or bar is not None:
                    logs = {k: float(v.detach()) for k, v in parts.items()}
                    logs["loss"] = float(total.detach())
                    logs["psnr"] = -10 * math.log10(max(logs["rgb"] / 3, 1e-12))
                    logs["seconds"] = elapsed
                if step % log_every == 0 and logs is not None:
                    history.append({"step": step, **logs})
                if bar is not None and logs is not None:
                    bar.update(1)
                    if step % 10 == 0:
                        bar.set_postfix(loss=f"{logs['loss']:.3g}", psnr=f"{logs['psnr']:.1f}")
                # Callbacks and checkpoint writes do not count towards the time budget.
                t_pause = time.perf_counter()
                if callback is not None:
                    callback(step, logs, atlas)
                if ckpt_path is not None and step % cfg.checkpoint_every == 0:
                    save("checkpoint")
                t_start += time.perf_counter() - t_pause
                if flag.hit:
                    raise KeyboardInterrupt
    except KeyboardInterrupt:
        save("interrupted")
        if bar is not None:
            bar.close()
        raise
    if bar is not None:
        bar.close()
    save(reason)
    atlas.info = _info(cfg, step, elapsed, reason, history, fingerprint)
    return atlas.eval()


@torch.no_grad()
def _init_affine_from_flow(atlas: LayeredAtlas, flow, masks, frames) -> None:
    from vecsketch.atlas.init import affine_from_flow

    for mapping, layer in ((atlas.mapping_fg, "foreground"), (atlas.mapping_bg, "background")):
        if mapping.kind != "grid":
            continue
        aff = affine_from_flow(flow, masks, atlas.norm, layer=layer, frames=frames)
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

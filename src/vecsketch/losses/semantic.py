"""CLIP semantic loss between rendered sketch frames and target video frames.

For a set of frames F (a random subset each step) and views V (one plain copy plus ``num_augs``
augmented copies, the same random draw applied to sketch and target)::

    L = sum_l w_l * mean_{f, v} d(phi_l(aug_v(S_f)), phi_l(aug_v(I_f)))
        + w_e * mean_{f, v} (1 - cos(e(aug_v(S_f)), e(aug_v(I_f))))

with ``phi_l`` the CLIP image tower's intermediate output ``l``, ``d`` the mean squared (``"l2"``)
or mean absolute (``"l1"``) difference over all feature elements, ``e`` the final embedding,
``S_f`` the sketch and ``I_f`` the target frame, both resized to the tower's input resolution and
CLIP-normalised. The reference setting (CLIPasso / the sketch-video code) is
``SemanticLoss.reference(rn101)``: layers layer2 and layer3 with weight 1 (weights 0,0,1,1,0
over stem..layer4), L2, ``w_e = 0.1``, 4 augmented copies (perspective 0.5, crop scale 0.8,
ratio 1) plus the plain one, 22 frames per step.

Cheap paths (none changes the value):

- the tower is asked only for the layers with a non-zero weight (``"embedding"`` only when
  ``embedding_weight > 0``); ``forward_features`` stops after the deepest one;
- target features are computed without autograd, and cached: per frame for the plain view, and
  per (frame, draw) for augmented views when the draws come from a fixed pool
  (``augment_pool=K``). Fresh random draws (``augment_pool=None``, the reference behaviour) can
  never repeat, so their target features are recomputed each step. A cache entry is reused only
  when the resized target is bit-identical to the one it was computed from, the tower's
  parameters and buffers have not been modified in place (tensor version counters) and the
  tower is in eval mode;
- the tower's parameters are frozen (``requires_grad_(False)``) so the backward pass computes
  input gradients only.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from vecsketch._checks import (
    describe,
    require_positive_int,
    require_tensor,
    same_device,
)

# CLIP's input normalisation has one home, vecsketch.clip; clip_normalize is that function under
# the name this module has always exported (and the statistics under their old private names).
from vecsketch.clip.preprocess import CLIP_MEAN as _CLIP_MEAN  # noqa: F401
from vecsketch.clip.preprocess import CLIP_STD as _CLIP_STD  # noqa: F401
from vecsketch.clip.preprocess import normalize as clip_normalize
from vecsketch.losses.augment import AugmentParams, apply_augment, draw_augment_params
from vecsketch.losses.base import LossContext, SketchLoss, _check_image_inputs
from vecsketch.losses.structure import EdgeStructureLoss

__all__ = ["SemanticLoss", "semantic_loss", "clip_normalize"]

_RESNET_DEFAULT = {"layer2": 1.0, "layer3": 1.0}
_VIT_DEFAULT = {"block3": 1.0, "block5": 1.0, "block9": 1.0}


def _tower_tensors(tower: nn.Module) -> list[torch.Tensor]:
    return list(tower.parameters()) + list(tower.buffers())


def _check_tower(tower: object) -> nn.Module:
    if not isinstance(tower, nn.Module) or not callable(getattr(tower, "forward_features", None)):
        raise TypeError(
            "tower must be a CLIP image tower (an nn.Module with forward_features(images, layers)"
            f", e.g. vecsketch.clip.create_visual('RN101')), got {describe(tower)}"
        )
    if not hasattr(tower, "layer_names"):
        raise TypeError("tower must have a layer_names attribute listing its feature layers")
    return tower


def _resolve_layer_weights(
    tower: nn.Module, layer_weights: Mapping[str, float] | Sequence[float] | None
) -> dict[str, float]:
    names = list(tower.layer_names)
    if layer_weights is None:
        if all(n in names for n in _RESNET_DEFAULT):
            return dict(_RESNET_DEFAULT)
        if all(n in names for n in _VIT_DEFAULT):
            return dict(_VIT_DEFAULT)
        raise ValueError(
            f"no default layer_weights for a tower with layers {names}; pass layer_weights"
        )
    if isinstance(layer_weights, Mapping):
        weights = dict(layer_weights)
    elif isinstance(layer_weights, Sequence) and not isinstance(layer_weights, str):
        # A plain list weighs the tower's layers in order (the reference's "0,0,1,1,0" over
        # stem..layer4); "embedding" is weighed by embedding_weight instead.
        feature_names = [n for n in names if n != "embedding"]
        if len(layer_weights) != len(feature_names):
            raise ValueError(
                f"layer_weights as a sequence must have one weight per layer {feature_names}, "
                f"got {len(layer_weights)}"
            )
        weights = dict(zip(feature_names, layer_weights, strict=True))
    else:
        raise TypeError(
            f"layer_weights must be a mapping name -> weight or a sequence, got "
            f"{describe(layer_weights)}"
        )
    for name, w in weights.items():
        if name not in names:
            raise ValueError(f"layer_weights names {name!r}, not a layer of this tower {names}")
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or w < 0:
            raise ValueError(f"layer_weights[{name!r}] must be a finite number >= 0, got {w!r}")
    return {n: float(w) for n, w in weights.items() if w != 0}


class SemanticLoss(SketchLoss):
    """CLIP feature distance between rendered sketches and targets (see the module docstring).

    Call with ``rendered`` (B, 3, H, W) and ``targets`` (B, 3, H, W), both in [0, 1], and
    optionally ``frames`` (B,) int64 (their frame indices; default ``0 .. B-1``; the cache is
    keyed by them). If B > ``frames_per_step`` a random subset of that many frames is used; to
    render only those, pick them first with :meth:`sample_frames` and pass them as ``frames``.
    Images are brought to the tower's square input resolution r as CLIP's own preprocessing
    does (``resize="clip"``: the short side resized to r, bilinear and antialiased, then the
    centre r x r cropped - the published towers were trained on that), or squashed to r x r
    (``resize="squash"``: the whole frame seen, its aspect distorted). Square frames (the
    paper's 224 x 224 crop) are the same either way. With ``"clip"`` strokes outside the
    centre square of a wide frame get no semantic gradient: crop the clip to a square first
    (``load_clip(..., crop="mask")``) to keep the whole object in view.

    Args:
        tower: a CLIP image tower (``vecsketch.clip``) or any module with the same interface.
            Held by reference, not registered as a submodule (it is not trained, saved or moved
            with the loss). Put in eval mode, and frozen unless ``freeze_tower=False``.
        layer_weights: layer name -> weight, or one weight per non-embedding layer in
            ``tower.layer_names`` order. Default: layer2 and layer3 (ResNet towers), block3,
            block5 and block9 (ViT towers; our reading of the paper's "layers [3, 5, 9]").
        distance: ``"l2"`` (mean squared difference, the reference) or ``"l1"``.
        embedding_weight: weight of ``1 - cos`` between final embeddings (0 skips the
            embedding, so ResNet towers stop after the deepest weighted layer).
        num_augs: augmented copies per frame (reference 4; default 1 for CPU cost).
        include_plain: also compare the un-augmented images (reference: yes).
        distortion, crop_scale, crop_ratio, fill: augmentation parameters
            (:func:`vecsketch.losses.augment.draw_augment_params`).
        frames_per_step: frames used per call (reference 22 of 49; default 4); None = all.
        augment_pool: None draws fresh augmentations every call (reference); an int K draws
            K augmentations once and picks ``num_augs`` of them per frame each call, which lets
            target features be cached per (frame, draw).
        cache_targets: cache target features where that is valid (never changes the value).
        freeze_tower: call ``tower.requires_grad_(False)`` (backward then skips weight grads).
        generator: a CPU ``torch.Generator`` for the frame subset and augmentation draws.
        resize: ``"clip"`` (short side to the input resolution, centre crop: CLIP's
            preprocessing, the default) or ``"squash"`` (resize to a square, aspect distorted).
    """

    requires = ("rendered", "targets")
    default_weight = 200.0  # the paper's w_semantic

    def __init__(
        self,
        tower: nn.Module,
        *,
        layer_weights: Mapping[str, float] | Sequence[float] | None = None,
        distance: str = "l2",
        embedding_weight: float = 0.1,
        num_augs: int = 1,
        include_plain: bool = True,
        distortion: float = 0.5,
        crop_scale: float | tuple[float, float] = 0.8,
        crop_ratio: float | tuple[float, float] = 1.0,
        fill: float = 0.0,
        frames_per_step: int | None = 4,
        augment_pool: int | None = None,
        cache_targets: bool = True,
        freeze_tower: bool = True,
        generator: torch.Generator | None = None,
        resize: str = "clip",
    ) -> None:
        super().__init__()
        tower = _check_tower(tower)
        if resize not in ("clip", "squash"):
            raise ValueError(f"resize must be 'clip' or 'squash', got {resize!r}")
        self.resize = resize
        self.__dict__["tower"] = tower  # by reference: not a submodule (see the docstring)
        self.layer_weights = _resolve_layer_weights(tower, layer_weights)
        if distance not in ("l1", "l2"):
            raise ValueError(f"distance must be 'l1' or 'l2', got {distance!r}")
        self.distance = distance
        if (
            isinstance(embedding_weight, bool)
            or not isinstance(embedding_weight, (int, float))
            or not math.isfinite(embedding_weight)
            or embedding_weight < 0
        ):
            raise ValueError(f"embedding_weight must be a number >= 0, got {embedding_weight!r}")
        self.embedding_weight = float(embedding_weight)
        if self.embedding_weight > 0 and "embedding" not in tower.layer_names:
            raise ValueError("embedding_weight > 0 but the tower has no 'embedding' output")
        if not self.layer_weights and self.embedding_weight == 0:
            raise ValueError("every layer weight and embedding_weight are 0: nothing to compare")
        self.num_augs = require_positive_int("num_augs", num_augs, minimum=0)
        self.include_plain = bool(include_plain)
        if self.num_augs == 0 and not self.include_plain:
            raise ValueError("num_augs=0 with include_plain=False leaves no view to compare")
        self.distortion = distortion
        self.crop_scale = crop_scale
        self.crop_ratio = crop_ratio
        self.fill = float(fill)
        if frames_per_step is not None:
            require_positive_int("frames_per_step", frames_per_step)
        self.frames_per_step = frames_per_step
        if generator is not None and torch.device(generator.device).type != "cpu":
            raise ValueError(f"generator must be a CPU generator, got one on {generator.device}")
        self.generator = generator
        self.cache_targets = bool(cache_targets)
        self.resolution = int(getattr(tower, "input_resolution", 224))
        size = (self.resolution, self.resolution)
        # Validate the augmentation arguments now rather than at the first call.
        draw_augment_params(
            1,
            size=size,
            distortion=distortion,
            scale=crop_scale,
            ratio=crop_ratio,
            generator=torch.Generator().manual_seed(0),
        )
        self.augment_pool: AugmentParams | None = None
        if augment_pool is not None:
            require_positive_int("augment_pool", augment_pool)
            if augment_pool < self.num_augs:
                raise ValueError(
                    f"augment_pool ({augment_pool}) must be >= num_augs ({self.num_augs})"
                )
            self.augment_pool = draw_augment_params(
                augment_pool,
                size=size,
                distortion=distortion,
                scale=crop_scale,
                ratio=crop_ratio,
                generator=generator,
            )
        self.layers = list(self.layer_weights) + (["embedding"] if self.embedding_weight else [])
        # Sorted by depth so the request reads naturally; the tower stops after the deepest.
        order = {n: i for i, n in enumerate(tower.layer_names)}
        self.layers.sort(key=order.__getitem__)
        tower.eval()
        if freeze_tower:
            tower.requires_grad_(False)
        self._cache: dict[tuple[int, int], dict[str, torch.Tensor]] = {}
        self._cache_images: dict[int, torch.Tensor] = {}
        self._cache_key: tuple | None = None
        self.stats = {"target_images_computed": 0, "target_images_cached": 0}

    @classmethod
    def reference(cls, tower: nn.Module, **overrides: Any) -> SemanticLoss:
        """The reference code's setting (use an RN101 tower): layer2 + layer3, L2, 0.1 x
        embedding, plain + 4 augmented views, 22 frames per step, fresh draws. ``overrides``
        replace any argument."""
        opts: dict[str, Any] = dict(
            layer_weights={"layer2": 1.0, "layer3": 1.0},
            distance="l2",
            embedding_weight=0.1,
            num_augs=4,
            include_plain=True,
            distortion=0.5,
            crop_scale=0.8,
            crop_ratio=1.0,
            fill=0.0,
            frames_per_step=22,
            augment_pool=None,
        )
        opts.update(overrides)
        return cls(tower, **opts)

    # ------------------------------------------------------------------ helpers
    def sample_frames(self, num_frames: int) -> torch.Tensor:
        """Sorted (K,) int64 CPU indices of the frames to use this step, K = min(num_frames,
        frames_per_step): render those and pass them as ``frames``."""
        require_positive_int("num_frames", num_frames)
        k = num_frames if self.frames_per_step is None else min(num_frames, self.frames_per_step)
        if k == num_frames:
            return torch.arange(num_frames)
        return torch.randperm(num_frames, generator=self.generator)[:k].sort().values

    def clear_cache(self) -> None:
        """Forget every cached target feature."""
        self._cache.clear()
        self._cache_images.clear()
        self._cache_key = None

    def _resize(self, images: torch.Tensor) -> torch.Tensor:
        r = self.resolution
        h, w = images.shape[-2:]
        if (h, w) == (r, r):
            return images
        if self.resize == "squash":
            size = (r, r)
        else:  # CLIP: the short side to r (rounding the long one), then the centre crop
            s = r / min(h, w)
            size = (max(r, round(h * s)), max(r, round(w * s)))
        down = size[0] < h or size[1] < w
        out = F.interpolate(images, size=size, mode="bilinear", align_corners=False, antialias=down)
        if out.shape[-2:] != (r, r):
            top = (out.shape[-2] - r) // 2
            left = (out.shape[-1] - r) // 2
            out = out[..., top : top + r, left : left + r]
        return out

    def _features(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        feats = self.tower.forward_features(clip_normalize(images), self.layers)
        missing = [n for n in self.layers if n not in feats]
        if missing:
            raise RuntimeError(f"tower.forward_features did not return layers {missing}")
        return feats

    def _tower_state(self) -> tuple:
        return (id(self.tower), tuple(t._version for t in _tower_tensors(self.tower)))

    def _draws(
        self, count: int, generators: list[torch.Generator] | None = None
    ) -> tuple[AugmentParams, list[int]]:
        """``num_augs`` draws for each of ``count`` frames, frame-major, with pool ids (-1 for
        fresh draws that must not be cached). With ``generators`` (one per frame) each frame
        draws from its own; else all from ``self.generator``."""
        n = self.num_augs
        if generators is not None:
            per_frame = [self._draws_from(g, 1) for g in generators]
            ids = [i for _, frame_ids in per_frame for i in frame_ids]
            first = per_frame[0][0]
            matrices = torch.cat([p.matrices for p, _ in per_frame])
            return AugmentParams(matrices, first.source_size, first.out_size), ids
        if self.augment_pool is None:
            return self._draws_from(self.generator, count)
        pool = len(self.augment_pool)
        ids = [
            int(i) for _ in range(count) for i in torch.randperm(pool, generator=self.generator)[:n]
        ]
        return self.augment_pool.select(ids), ids

    def _draws_from(
        self, generator: torch.Generator | None, count: int
    ) -> tuple[AugmentParams, list[int]]:
        n = self.num_augs
        if self.augment_pool is None:
            params = draw_augment_params(
                count * n,
                size=(self.resolution, self.resolution),
                distortion=self.distortion,
                scale=self.crop_scale,
                ratio=self.crop_ratio,
                generator=generator,
            )
            return params, [-1] * (count * n)
        pool = len(self.augment_pool)
        ids = [int(i) for _ in range(count) for i in torch.randperm(pool, generator=generator)[:n]]
        return self.augment_pool.select(ids), ids

    # ------------------------------------------------------------------ the loss
    def compute(self, ctx: LossContext) -> torch.Tensor:
        rendered, targets = _check_image_inputs(ctx)
        b = rendered.shape[0]
        if ctx.frames is None:
            frames = list(range(b))
        else:
            fr = require_tensor("frames", ctx.frames)
            if fr.dtype.is_floating_point or fr.dtype == torch.bool or fr.shape != (b,):
                raise ValueError(
                    f"frames must be a ({b},) integer tensor (one index per image), "
                    f"got {describe(fr)}"
                )
            frames = [int(f) for f in fr.tolist()]
        tower_tensors = _tower_tensors(self.tower)
        if tower_tensors:
            same_device("rendered", rendered, "the tower's parameters", tower_tensors[0])
            dtype = tower_tensors[0].dtype
        else:
            dtype = rendered.dtype

        frames_kept = list(range(b))
        if self.frames_per_step is not None and b > self.frames_per_step:
            pick = self.sample_frames(b).tolist()
            frames_kept = pick
            rendered = rendered[pick]
            targets = targets[pick]
            frames = [frames[i] for i in pick]
            b = len(pick)

        sk = self._resize(rendered.to(dtype))
        with torch.no_grad():
            tg = self._resize(targets.to(dtype))

        # Views, in this order: plain (one per frame), then num_augs per frame (frame-major).
        keys: list[tuple[int, int]] = []  # (frame, draw id); draw -1 = plain, -2 = uncachable
        sketch_views = []
        target_views_of_key: list[tuple[int, AugmentParams | None]] = []  # (image, draw)
        if self.include_plain:
            sketch_views.append(sk)
            for i, f in enumerate(frames):
                keys.append((f, -1))
                target_views_of_key.append((i, None))
        if self.num_augs:
            params, ids = self._draws(b, _seeded_generators(ctx.seeds, frames_kept))
            sketch_views.append(
                apply_augment(sk.repeat_interleave(self.num_augs, 0), params, fill=self.fill)
            )
            for j, pid in enumerate(ids):
                i = j // self.num_augs
                keys.append((frames[i], pid if pid >= 0 else -2))
                target_views_of_key.append((i, params.select([j])))

        cache_ok = self.cache_targets and not self.tower.training
        if cache_ok:
            state = self._tower_state()
            if state != self._cache_key:
                self.clear_cache()
                self._cache_key = state
            for i, f in enumerate(frames):
                old = self._cache_images.get(f)
                if old is None or old.shape != tg[i].shape or not torch.equal(old, tg[i]):
                    # New or changed target for this frame: drop its stale entries.
                    for k in [k for k in self._cache if k[0] == f]:
                        del self._cache[k]
                    self._cache_images[f] = tg[i].detach().clone()

        # Target features: cached where valid, the rest in one batched no-grad forward.
        todo = [j for j, k in enumerate(keys) if not (cache_ok and k[1] != -2 and k in self._cache)]
        computed: dict[int, dict[str, torch.Tensor]] = {}
        if todo:
            imgs = []
            for j in todo:
                i, p = target_views_of_key[j]
                imgs.append(
                    tg[i : i + 1] if p is None else apply_augment(tg[i : i + 1], p, fill=self.fill)
                )
            with torch.no_grad():
                feats = self._features(torch.cat(imgs))
            for pos, j in enumerate(todo):
                computed[j] = {n: feats[n][pos : pos + 1] for n in self.layers}
                if cache_ok and keys[j][1] != -2:
                    # A copy: a view would keep the whole batch's features alive.
                    self._cache[keys[j]] = {n: v.clone() for n, v in computed[j].items()}
        self.stats["target_images_computed"] += len(todo)
        self.stats["target_images_cached"] += len(keys) - len(todo)
        target_feats = {
            n: torch.cat(
                [
                    (computed[j] if j in computed else self._cache[keys[j]])[n]
                    for j in range(len(keys))
                ]
            )
            for n in self.layers
        }

        # Without a graph to build (evaluation), skip autograd's bookkeeping for the sketch too.
        with torch.set_grad_enabled(torch.is_grad_enabled() and rendered.requires_grad):
            sketch_feats = self._features(torch.cat(sketch_views))
        # Distances in at least float32 (an fp16 tower's features would lose the small ones).
        acc = torch.promote_types(rendered.dtype, torch.float32)
        total = rendered.new_zeros((), dtype=acc)
        for name, w in self.layer_weights.items():
            diff = sketch_feats[name].to(acc) - target_feats[name].to(acc)
            d = diff.square().mean() if self.distance == "l2" else diff.abs().mean()
            total = total + w * d
        if self.embedding_weight:
            cos = F.cosine_similarity(
                sketch_feats["embedding"].flatten(1).to(acc),
                target_feats["embedding"].flatten(1).to(acc),
                dim=1,
            )
            total = total + self.embedding_weight * (1.0 - cos).mean()
        return total.to(rendered.dtype)


def _seeded_generators(
    seeds: torch.Tensor | None, keep: list[int]
) -> list[torch.Generator] | None:
    """One CPU generator per kept image, seeded from the context's per-image seeds."""
    if seeds is None:
        return None
    s = require_tensor("seeds", seeds)
    if s.dim() != 1 or s.dtype.is_floating_point or s.dtype == torch.bool:
        raise ValueError(f"seeds must be a (B,) integer tensor, got {describe(s)}")
    values = s.tolist()
    if keep and max(keep) >= len(values):
        raise ValueError(f"seeds has {len(values)} entries, fewer than the images given")
    return [torch.Generator().manual_seed(int(values[i])) for i in keep]


def semantic_loss(
    clip_weights: str | os.PathLike | nn.Module | None = None,
    *,
    name: str = "RN101",
    device: torch.device | str = "cpu",
    discover: bool = True,
    semantic_options: Mapping[str, Any] | None = None,
    fallback_options: Mapping[str, Any] | None = None,
) -> SketchLoss:
    """The semantic loss to use: CLIP when weights are available, else the edge fallback.

    Args:
        clip_weights: a CLIP weights file (loaded with ``vecsketch.clip.load_visual``), an
            already built tower, or None.
        name: the tower architecture ("RN50", "RN101", "ViT-B/32", "ViT-B/16").
        device: where to load the tower.
        discover: with ``clip_weights=None``, look where ``vecsketch.clip`` looks
            (``$VECSKETCH_CLIP_WEIGHTS``, then ``~/.cache/clip``) for ``name``'s published file
            before falling back. Nothing is downloaded.
        semantic_options: keyword arguments of :class:`SemanticLoss`.
        fallback_options: keyword arguments of :class:`EdgeStructureLoss`.
    Returns:
        :class:`SemanticLoss`, or :class:`EdgeStructureLoss` with a one-line ``UserWarning``
        when no weights were given or found (no pretrained weights ship with vecsketch).
    """
    if clip_weights is None and discover:
        try:
            from vecsketch.clip import resolve_weights_path

            clip_weights = resolve_weights_path(None, name=name)
        except (ImportError, FileNotFoundError):
            clip_weights = None
    if clip_weights is None:
        warnings.warn(
            "no CLIP weights given or found: using EdgeStructureLoss (edge structure, not CLIP "
            f"semantics); to use CLIP give clip_weights='path/to/{name.replace('/', '-')}.pt' "
            "(SketchConfig, semantic_loss) or --clip-weights (CLI), or set VECSKETCH_CLIP_WEIGHTS",
            UserWarning,
            stacklevel=2,
        )
        return EdgeStructureLoss(**dict(fallback_options or {}))
    if isinstance(clip_weights, nn.Module):
        tower = clip_weights
    elif isinstance(clip_weights, (str, os.PathLike)):
        from vecsketch.clip import load_visual  # lazy: only this path needs the CLIP module

        tower = load_visual(clip_weights, name=name, device=device)
    else:
        raise TypeError(
            f"clip_weights must be a path, a CLIP tower or None, got {describe(clip_weights)}"
        )
    return SemanticLoss(tower, **dict(semantic_options or {}))

"""Shared behaviour of CLIP's visual towers: input checks, named features, early stopping.

A tower is a chain of named stages (``tower.layer_names``). :meth:`VisualTower.forward_features`
runs the chain only as far as the deepest stage that was asked for, which is what makes a
perceptual loss on ``layer2``/``layer3`` features cheap: the later stages and the pooling head
are never evaluated.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from .._checks import describe, require_shape, require_tensor, same_device


class LayerNorm(nn.LayerNorm):
    """``nn.LayerNorm`` that normalises half-precision inputs in float32.

    The published weights are fp16; layer norm statistics in fp16 lose too many digits, so
    (like the original models) half inputs are normalised in float32 and cast back.

    Shapes: ``x: (..., C)`` -> ``(..., C)``, same dtype as ``x``.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dtype in (torch.float16, torch.bfloat16):
            weight = None if self.weight is None else self.weight.float()
            bias = None if self.bias is None else self.bias.float()
            y = F.layer_norm(x.float(), self.normalized_shape, weight, bias, self.eps)
            return y.to(x.dtype)
        return super().forward(x)


def resize_positional_embedding(pos: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """Resample a square positional-embedding grid to ``grid`` = (rows, cols).

    Args:
        pos: ``(1 + g*g, C)``: one leading entry (CLS token or mean token) that is kept as is,
            then a ``g x g`` grid in row-major order.
        grid: target (rows, cols).

    Returns:
        ``(1 + rows*cols, C)``, same dtype. ``pos`` itself (no copy, bit-exact) when the grid
        already has that size; otherwise the grid part is resampled bicubically
        (``align_corners=False``), computed in float32.
    """
    n, c = pos.shape
    g = math.isqrt(n - 1)
    if (g, g) == tuple(grid):
        return pos
    spatial = pos[1:].reshape(g, g, c).permute(2, 0, 1).unsqueeze(0).float()
    spatial = F.interpolate(spatial, size=tuple(grid), mode="bicubic", align_corners=False)
    spatial = spatial[0].permute(1, 2, 0).reshape(grid[0] * grid[1], c).to(pos.dtype)
    return torch.cat([pos[:1], spatial], dim=0)


class VisualTower(nn.Module):
    """Base class of :class:`~vecsketch.clip.ModifiedResNet` and
    :class:`~vecsketch.clip.VisionTransformer`.

    Subclasses define ``_stages()`` (the named stages in order), ``_enter()`` (work needed before
    the first named stage), ``config`` and ``_known_configs``.

    Input: ``images: (B, 3, H, W)`` floating tensor, already :func:`~vecsketch.clip.normalize`-d,
    on the tower's device. Computation runs in the tower's dtype (``tower.dtype``); results are
    cast back to ``images.dtype``, so an fp16 tower can be fed float32 images.
    """

    #: Ordered names accepted by :meth:`forward_features`.
    layer_names: tuple[str, ...]
    #: Width D of the image embedding returned by ``tower(images)``.
    embed_dim: int
    #: Native square input size in pixels (224 for the published towers).
    input_resolution: int
    # Height and width must be multiples of this (32 for ResNets, the patch size for ViTs).
    _size_multiple: int
    # name -> config of the published towers of this class (for ``name``).
    _known_configs: dict[str, dict[str, Any]] = {}

    @property
    def config(self) -> dict[str, Any]:  # pragma: no cover - overridden
        """Constructor keyword arguments that rebuild this architecture: ``type(t)(**t.config)``."""
        raise NotImplementedError

    @property
    def name(self) -> str:
        """Published name of the architecture ("RN50", "ViT-B/32", ...) or a description."""
        cfg = {k: v for k, v in self.config.items() if k != "activation"}
        for known, kcfg in self._known_configs.items():
            if kcfg == cfg:
                return known
        args = ", ".join(f"{k}={v!r}" for k, v in cfg.items())
        return f"{type(self).__name__}({args})"

    @property
    def dtype(self) -> torch.dtype:
        """dtype of the weights (the dtype the tower computes in)."""
        return next(self.parameters()).dtype

    def extra_repr(self) -> str:
        return f"name={self.name!r}"

    # -- to be provided by subclasses -------------------------------------------------------
    def _enter(self, x: torch.Tensor) -> torch.Tensor:
        return x

    def _stages(self) -> list[tuple[str, Callable[[torch.Tensor], torch.Tensor]]]:
        raise NotImplementedError  # pragma: no cover

    # -- shared -------------------------------------------------------------------------------
    def _check_images(self, images: object) -> torch.Tensor:
        require_tensor("images", images)
        assert isinstance(images, torch.Tensor)
        if not images.is_floating_point():
            raise TypeError(
                f"images must be a floating-point tensor (normalised RGB), got dtype "
                f"{images.dtype}; for 8-bit images use normalize(images.float() / 255)"
            )
        require_shape("images", images, (None, 3, None, None), "(B, 3, H, W) RGB")
        h, w = images.shape[-2:]
        m = self._size_multiple
        if h < m or w < m or h % m or w % m:
            raise ValueError(
                f"images height and width must be positive multiples of {m} for {self.name} "
                f"(native size {self.input_resolution}x{self.input_resolution}), got {h}x{w}"
            )
        weight = next(self.parameters())
        same_device("images", images, "the tower's weights", weight)
        return images

    def _parse_layers(self, layers: object) -> list[str]:
        if isinstance(layers, str):
            names = [layers]
        elif isinstance(layers, Sequence) and all(isinstance(n, str) for n in layers):
            names = list(layers)
        else:
            raise TypeError(
                f"layers must be a layer name or a sequence of names, got {describe(layers)}"
            )
        if not names:
            raise ValueError(f"layers must name at least one of {self.layer_names}")
        unknown = [n for n in names if n not in self.layer_names]
        if unknown:
            raise ValueError(
                f"layers contains unknown name(s) {unknown} for {self.name}; "
                f"valid names: {', '.join(self.layer_names)}"
            )
        return names

    def forward_features(
        self, images: torch.Tensor, layers: str | Sequence[str]
    ) -> dict[str, torch.Tensor]:
        """Intermediate features by name, computing no further than the deepest one asked for.

        Args:
            images: ``(B, 3, H, W)`` normalised RGB images (see :func:`normalize`); H and W
                multiples of 32 (ResNets) or of the patch size (ViTs).
            layers: one name or a sequence of names from ``tower.layer_names``.

        Returns:
            ``{name: feature}`` for the requested names (in the order requested), dtype of
            ``images``. Shapes are listed in the subclass docstrings and in ``docs/clip.md``.

        Example:
            >>> import torch
            >>> from vecsketch.clip import create_visual
            >>> tower = create_visual("RN50")
            >>> feats = tower.forward_features(torch.zeros(1, 3, 224, 224), ["layer2"])
            >>> feats["layer2"].shape
            torch.Size([1, 512, 28, 28])
        """
        names = self._parse_layers(layers)
        images = self._check_images(images)
        wanted = set(names)
        last = max(self.layer_names.index(n) for n in names)
        x = self._enter(images.to(self.dtype))
        found: dict[str, torch.Tensor] = {}
        for index, (stage_name, stage) in enumerate(self._stages()):
            x = stage(x)
            if stage_name in wanted:
                found[stage_name] = x.to(images.dtype)
            if index == last:  # the early stop the semantic losses rely on
                break
        return {n: found[n] for n in names}

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """CLIP image embedding.

        Args:
            images: ``(B, 3, H, W)`` normalised RGB images (native size
                ``input_resolution``; other multiples of 32 / the patch size use resampled
                positional embeddings).

        Returns:
            ``(B, embed_dim)`` image embedding (not L2-normalised), dtype of ``images``.
        """
        return self.forward_features(images, "embedding")["embedding"]

"""CLIP's Vision Transformer image tower (ViT-B/32, ViT-B/16).

Patchify with a strided convolution (no bias), prepend a learned class (CLS) token, add learned
positional embeddings, layer-norm ("ln_pre"), a stack of pre-norm residual attention blocks with
QuickGELU MLPs, then layer-norm the CLS token ("ln_post") and project it with ``proj``.

Parameter names match the published state dicts (without the ``visual.`` prefix); in particular
the attention weights use ``nn.MultiheadAttention``'s names (``attn.in_proj_weight``,
``attn.in_proj_bias``, ``attn.out_proj.weight``, ``attn.out_proj.bias``).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from .._checks import require_positive_int
from .tower import LayerNorm, VisualTower, resize_positional_embedding

VIT_CONFIGS: dict[str, dict[str, Any]] = {
    "ViT-B/32": dict(
        input_resolution=224, patch_size=32, width=768, layers=12, heads=12, output_dim=512
    ),
    "ViT-B/16": dict(
        input_resolution=224, patch_size=16, width=768, layers=12, heads=12, output_dim=512
    ),
}

_ACTIVATIONS = ("quick_gelu", "gelu")


class QuickGELU(nn.Module):
    """``x * sigmoid(1.702 x)``, the GELU approximation the OpenAI models were trained with."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.sigmoid(1.702 * x)


class SelfAttention(nn.Module):
    """Multi-head self-attention with ``nn.MultiheadAttention``'s parameter names.

    Shapes: ``x: (B, T, C)`` (batch first) -> ``(B, T, C)``; with ``need_cls=True`` also the
    softmax weights of query token 0 (CLS) over all T keys, ``(B, heads, T)``.
    """

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        if width % heads:
            raise ValueError(f"width ({width}) must be divisible by heads ({heads})")
        self.heads = heads
        self.in_proj_weight = nn.Parameter(torch.empty(3 * width, width))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * width))
        self.out_proj = nn.Linear(width, width)

    def forward(
        self, x: torch.Tensor, need_cls: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        b, t, c = x.shape
        hd = c // self.heads
        qkv = F.linear(x, self.in_proj_weight, self.in_proj_bias)
        q, k, v = (
            part.reshape(b, t, self.heads, hd).transpose(1, 2) for part in qkv.chunk(3, dim=-1)
        )
        out = F.scaled_dot_product_attention(q, k, v)  # (B, heads, T, hd)
        out = self.out_proj(out.transpose(1, 2).reshape(b, t, c))
        cls = None
        if need_cls:
            # Recomputed for the single CLS query only: cheap, and the fused kernel above
            # never materialises the weights.
            logits = (q[:, :, 0:1] @ k.transpose(-2, -1)) / math.sqrt(hd)  # (B, heads, 1, T)
            # Softmax in at least float32: fp16 rounding would skew the saliency weights.
            work = torch.promote_types(logits.dtype, torch.float32)
            cls = torch.softmax(logits.to(work), dim=-1).to(x.dtype)[:, :, 0]
        return out, cls


class ResidualAttentionBlock(nn.Module):
    """Pre-norm transformer block: ``x + attn(ln_1(x))``, then ``+ mlp(ln_2(.))``.

    Shapes: ``(B, T, C)`` -> ``(B, T, C)``.
    """

    def __init__(self, width: int, heads: int, activation: str = "quick_gelu") -> None:
        super().__init__()
        self.ln_1 = LayerNorm(width)
        self.attn = SelfAttention(width, heads)
        self.ln_2 = LayerNorm(width)
        act: nn.Module = QuickGELU() if activation == "quick_gelu" else nn.GELU()
        self.mlp = nn.Sequential(
            OrderedDict(
                [
                    ("c_fc", nn.Linear(width, 4 * width)),
                    ("gelu", act),
                    ("c_proj", nn.Linear(4 * width, width)),
                ]
            )
        )

    def forward(
        self, x: torch.Tensor, need_cls: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        attn, cls = self.attn(self.ln_1(x), need_cls)
        x = x + attn
        return x + self.mlp(self.ln_2(x)), cls


class Transformer(nn.Module):
    """Container for the blocks (``transformer.resblocks.N`` in the key names)."""

    def __init__(self, width: int, layers: int, heads: int, activation: str) -> None:
        super().__init__()
        self.width = width
        self.layers = layers
        self.resblocks = nn.ModuleList(
            ResidualAttentionBlock(width, heads, activation) for _ in range(layers)
        )


class VisionTransformer(VisualTower):
    """CLIP's ViT image tower.

    Args:
        input_resolution: native square input size (224 for the published towers).
        patch_size: patch side in pixels (32 for ViT-B/32).
        width: token width C.
        layers: number of residual attention blocks L.
        heads: attention heads (CLIP uses ``width // 64``).
        output_dim: embedding width D returned by ``tower(images)``.
        activation: MLP activation, ``"quick_gelu"`` (the OpenAI models) or ``"gelu"``
            (open_clip models trained without the ``-quickgelu`` suffix). Not stored in the
            weights, so choose it to match their training.

    Feature names (``layer_names``) and shapes for input ``(B, 3, H, W)`` with
    ``P = (H / patch_size) * (W / patch_size)`` patches:

    =================== ==============================================================
    block0 .. block{L-1} ``(B, 1 + P, C)``: residual stream after the block; token 0 is
                         CLS, then the patches in row-major order
    embedding           ``(B, output_dim)``
    =================== ==============================================================

    H and W must be multiples of ``patch_size``; away from the native size the positional
    embeddings are resampled bicubically.

    Example:
        >>> import torch
        >>> from vecsketch.clip import VisionTransformer
        >>> tower = VisionTransformer(64, patch_size=16, width=128, layers=2, heads=2,
        ...                           output_dim=32).eval()
        >>> tower.cls_attention(torch.zeros(1, 3, 64, 64)).shape
        torch.Size([1, 2, 2, 16])
    """

    _known_configs = VIT_CONFIGS

    def __init__(
        self,
        input_resolution: int,
        patch_size: int,
        width: int,
        layers: int,
        heads: int,
        output_dim: int,
        activation: str = "quick_gelu",
    ) -> None:
        super().__init__()
        require_positive_int("patch_size", patch_size)
        require_positive_int("input_resolution", input_resolution)
        require_positive_int("width", width)
        require_positive_int("layers", layers)
        require_positive_int("heads", heads)
        require_positive_int("output_dim", output_dim)
        if input_resolution % patch_size:
            raise ValueError(
                f"input_resolution ({input_resolution}) must be a multiple of "
                f"patch_size ({patch_size})"
            )
        if activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {_ACTIVATIONS}, got {activation!r}")
        self.input_resolution = input_resolution
        self.patch_size = patch_size
        self.width = width
        self.heads = heads
        self.output_dim = output_dim
        self.activation = activation
        self.embed_dim = output_dim
        self._size_multiple = patch_size
        self.layer_names = tuple(f"block{i}" for i in range(layers)) + ("embedding",)

        grid = input_resolution // patch_size
        scale = width**-0.5
        self.conv1 = nn.Conv2d(3, width, patch_size, stride=patch_size, bias=False)
        self.class_embedding = nn.Parameter(scale * torch.randn(width))
        self.positional_embedding = nn.Parameter(scale * torch.randn(grid * grid + 1, width))
        self.ln_pre = LayerNorm(width)
        self.transformer = Transformer(width, layers, heads, activation)
        self.ln_post = LayerNorm(width)
        self.proj = nn.Parameter(scale * torch.randn(width, output_dim))
        self._init_weights()

    def _init_weights(self) -> None:
        # Residual-branch outputs shrink with depth so the random tower stays well scaled.
        layers = self.transformer.layers
        attn_std = self.width**-0.5
        proj_std = attn_std * (2 * layers) ** -0.5
        fc_std = (2 * self.width) ** -0.5
        blocks: list[Any] = list(self.transformer.resblocks)  # submodules reached by name
        for block in blocks:
            nn.init.normal_(block.attn.in_proj_weight, std=attn_std)
            nn.init.normal_(block.attn.out_proj.weight, std=proj_std)
            nn.init.zeros_(block.attn.out_proj.bias)
            nn.init.normal_(block.mlp.c_fc.weight, std=fc_std)
            nn.init.normal_(block.mlp.c_proj.weight, std=proj_std)

    @property
    def config(self) -> dict[str, Any]:
        """Keyword arguments that rebuild this architecture: ``VisionTransformer(**t.config)``."""
        return dict(
            input_resolution=self.input_resolution,
            patch_size=self.patch_size,
            width=self.width,
            layers=self.transformer.layers,
            heads=self.heads,
            output_dim=self.output_dim,
            activation=self.activation,
        )

    def _enter(self, x: torch.Tensor) -> torch.Tensor:
        # Patchify, prepend CLS, add positional embeddings: (B, 3, H, W) -> (B, 1 + P, C).
        x = self.conv1(x)
        b, c, gh, gw = x.shape
        x = x.flatten(2).transpose(1, 2)
        cls = self.class_embedding.to(x.dtype).expand(b, 1, c)
        x = torch.cat([cls, x], dim=1)
        pos = resize_positional_embedding(self.positional_embedding, (gh, gw))
        return self.ln_pre(x + pos.to(x.dtype))

    def _embed(self, x: torch.Tensor) -> torch.Tensor:
        return self.ln_post(x[:, 0]) @ self.proj

    def _stages(self) -> list[tuple[str, Callable[[torch.Tensor], torch.Tensor]]]:
        def run(block: nn.Module) -> Callable[[torch.Tensor], torch.Tensor]:
            return lambda x: block(x)[0]

        stages = [(f"block{i}", run(b)) for i, b in enumerate(self.transformer.resblocks)]
        return stages + [("embedding", self._embed)]

    def cls_attention(self, images: torch.Tensor, *, include_cls: bool = False) -> torch.Tensor:
        """Attention weights from the CLS token to the patch tokens in every layer.

        Used for CLIPasso's saliency map: average over heads and layers, then reshape the last
        axis to the ``(H / patch_size, W / patch_size)`` patch grid (row-major).

        Args:
            images: ``(B, 3, H, W)`` normalised RGB images.
            include_cls: also return the CLS token's weight on itself, as entry 0 of the last
                axis (then each ``[b, l, h, :]`` sums to 1).

        Returns:
            ``(B, L, heads, P)`` softmax weights (``(B, L, heads, 1 + P)`` with
            ``include_cls``), dtype of ``images``; stays in the autograd graph.

        Example:
            >>> import torch
            >>> from vecsketch.clip import create_visual
            >>> tower = create_visual("ViT-B/32")
            >>> att = tower.cls_attention(torch.zeros(1, 3, 224, 224))
            >>> att.shape
            torch.Size([1, 12, 12, 49])
            >>> saliency = att.mean(dim=(1, 2)).reshape(1, 7, 7)
        """
        images = self._check_images(images)
        x = self._enter(images.to(self.dtype))
        maps = []
        for block in self.transformer.resblocks:
            x, cls = block(x, need_cls=True)
            maps.append(cls)
        att = torch.stack(maps, dim=1).to(images.dtype)  # (B, L, heads, 1 + P)
        return att if include_cls else att[..., 1:]

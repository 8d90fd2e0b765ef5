"""CLIP's modified ResNet image tower (RN50, RN101).

Differences from a torchvision ResNet, all reproduced here because the published weights depend
on them:

* a stem of three 3x3 convolutions (the first with stride 2) followed by a 2x2 average pool,
  instead of one 7x7 convolution and a max pool;
* anti-aliased downsampling: every convolution has stride 1 and a stride-s bottleneck average
  pools by s after its 3x3 convolution; the shortcut average pools before its 1x1 convolution;
* attention pooling instead of global average pooling: the mean feature vector queries every
  spatial position (plus itself) with multi-head attention, with learned positional
  embeddings for a ``(input_resolution / 32)^2`` grid.

Parameter and buffer names match the published state dicts (without the ``visual.`` prefix).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from .._checks import require_positive_int
from .tower import VisualTower, resize_positional_embedding

_EXPANSION = 4

RESNET_CONFIGS: dict[str, dict[str, Any]] = {
    "RN50": dict(layers=(3, 4, 6, 3), output_dim=1024, heads=32, input_resolution=224, width=64),
    "RN101": dict(layers=(3, 4, 23, 3), output_dim=512, heads=32, input_resolution=224, width=64),
}


class Bottleneck(nn.Module):
    """Bottleneck block with average-pool downsampling.

    Shapes: ``(B, inplanes, H, W)`` -> ``(B, 4*planes, H/stride, W/stride)``.
    """

    def __init__(self, inplanes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu1 = nn.ReLU()
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu2 = nn.ReLU()
        # Pooling instead of a strided convolution: downsampling without aliasing.
        self.avgpool = nn.AvgPool2d(stride) if stride > 1 else nn.Identity()
        self.conv3 = nn.Conv2d(planes, planes * _EXPANSION, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * _EXPANSION)
        self.relu3 = nn.ReLU()
        self.downsample: nn.Module | None = None
        if stride > 1 or inplanes != planes * _EXPANSION:
            # The "-1" name is part of the published key names (downsample.0 / downsample.1).
            self.downsample = nn.Sequential(
                OrderedDict(
                    [
                        ("-1", nn.AvgPool2d(stride)),
                        ("0", nn.Conv2d(inplanes, planes * _EXPANSION, 1, bias=False)),
                        ("1", nn.BatchNorm2d(planes * _EXPANSION)),
                    ]
                )
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu1(self.bn1(self.conv1(x)))
        out = self.relu2(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(self.avgpool(out)))
        shortcut = x if self.downsample is None else self.downsample(x)
        return self.relu3(out + shortcut)


class AttentionPool2d(nn.Module):
    """Attention pooling: the mean of the feature map attends over all positions.

    Shapes: ``(B, embed_dim, h, w)`` -> ``(B, output_dim)``. The positional embedding holds
    ``spacial_dim^2 + 1`` entries (mean token first, then the grid row-major); other grid sizes
    use a bicubically resampled copy (see :func:`resize_positional_embedding`).
    """

    def __init__(
        self, spacial_dim: int, embed_dim: int, num_heads: int, output_dim: int | None = None
    ) -> None:
        super().__init__()
        if embed_dim % num_heads:
            raise ValueError(f"embed_dim ({embed_dim}) must be divisible by heads ({num_heads})")
        self.positional_embedding = nn.Parameter(
            torch.randn(spacial_dim**2 + 1, embed_dim) / embed_dim**0.5
        )
        self.k_proj = nn.Linear(embed_dim, embed_dim)
        self.q_proj = nn.Linear(embed_dim, embed_dim)
        self.v_proj = nn.Linear(embed_dim, embed_dim)
        self.c_proj = nn.Linear(embed_dim, output_dim or embed_dim)
        self.num_heads = num_heads

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        tokens = x.flatten(2).transpose(1, 2)  # (B, h*w, C), row-major positions
        tokens = torch.cat([tokens.mean(dim=1, keepdim=True), tokens], dim=1)
        pos = resize_positional_embedding(self.positional_embedding, (h, w))
        tokens = tokens + pos.to(tokens.dtype)
        heads, hd = self.num_heads, c // self.num_heads

        def split(t: torch.Tensor) -> torch.Tensor:  # (B, T, C) -> (B, heads, T, hd)
            return t.reshape(b, t.shape[1], heads, hd).transpose(1, 2)

        # Only the mean token is a query: one output vector per image.
        q = split(self.q_proj(tokens[:, :1]))
        k, v = split(self.k_proj(tokens)), split(self.v_proj(tokens))
        pooled = F.scaled_dot_product_attention(q, k, v)  # (B, heads, 1, hd)
        return self.c_proj(pooled.transpose(1, 2).reshape(b, c))


class ModifiedResNet(VisualTower):
    """CLIP's ResNet image tower.

    Args:
        layers: number of bottleneck blocks in each of the four stages, e.g. ``(3, 4, 6, 3)``.
        output_dim: embedding width D returned by ``tower(images)``.
        heads: attention-pooling heads (CLIP uses ``width * 32 // 64``).
        input_resolution: native square input size; fixes the pooling grid
            (``input_resolution // 32``).
        width: channels after the stem; stage k outputs ``width * 4 * 2**(k-1)`` channels.

    Feature names (``layer_names``) and shapes for input ``(B, 3, H, W)``:

    ========== ====================================
    stem       ``(B, width, H/4, W/4)``
    layer1     ``(B, 4*width, H/4, W/4)``
    layer2     ``(B, 8*width, H/8, W/8)``
    layer3     ``(B, 16*width, H/16, W/16)``
    layer4     ``(B, 32*width, H/32, W/32)``
    embedding  ``(B, output_dim)``
    ========== ====================================

    H and W must be multiples of 32. Away from the native size only ``embedding`` depends on
    the size through the pooling positional embedding, which is then resampled bicubically.

    Example:
        >>> import torch
        >>> from vecsketch.clip import ModifiedResNet
        >>> tower = ModifiedResNet((1, 1, 1, 1), output_dim=64, heads=4, input_resolution=64,
        ...                        width=8).eval()
        >>> tower(torch.zeros(2, 3, 64, 64)).shape
        torch.Size([2, 64])
    """

    _size_multiple = 32
    _known_configs = RESNET_CONFIGS

    def __init__(
        self,
        layers: Sequence[int],
        output_dim: int,
        heads: int,
        input_resolution: int = 224,
        width: int = 64,
    ) -> None:
        super().__init__()
        layers = tuple(layers)
        if len(layers) != 4:
            raise ValueError(f"layers must hold 4 block counts, got {layers}")
        for i, n in enumerate(layers):
            require_positive_int(f"layers[{i}]", n)
        require_positive_int("output_dim", output_dim)
        require_positive_int("heads", heads)
        require_positive_int("width", width, minimum=2)
        require_positive_int("input_resolution", input_resolution, minimum=32)
        if input_resolution % 32:
            raise ValueError(f"input_resolution must be a multiple of 32, got {input_resolution}")
        self._layers = layers
        self.output_dim = output_dim
        self.heads = heads
        self.width = width
        self.input_resolution = input_resolution
        self.embed_dim = output_dim
        self.layer_names = ("stem", "layer1", "layer2", "layer3", "layer4", "embedding")

        # Stem: three 3x3 convolutions, then a 2x2 average pool (total stride 4).
        self.conv1 = nn.Conv2d(3, width // 2, 3, stride=2, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(width // 2)
        self.relu1 = nn.ReLU()
        self.conv2 = nn.Conv2d(width // 2, width // 2, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(width // 2)
        self.relu2 = nn.ReLU()
        self.conv3 = nn.Conv2d(width // 2, width, 3, padding=1, bias=False)
        self.bn3 = nn.BatchNorm2d(width)
        self.relu3 = nn.ReLU()
        self.avgpool = nn.AvgPool2d(2)

        inplanes = width
        stages = []
        for i, blocks in enumerate(layers):
            planes = width * 2**i
            stride = 1 if i == 0 else 2
            stage = [Bottleneck(inplanes, planes, stride)]
            inplanes = planes * _EXPANSION
            stage += [Bottleneck(inplanes, planes) for _ in range(blocks - 1)]
            stages.append(nn.Sequential(*stage))
        self.layer1, self.layer2, self.layer3, self.layer4 = stages

        self.attnpool = AttentionPool2d(input_resolution // 32, width * 32, heads, output_dim)
        self._init_weights()

    def _init_weights(self) -> None:
        std = self.attnpool.c_proj.in_features**-0.5
        for proj in (self.attnpool.q_proj, self.attnpool.k_proj, self.attnpool.v_proj):
            nn.init.normal_(proj.weight, std=std)
        nn.init.normal_(self.attnpool.c_proj.weight, std=std)

    @property
    def config(self) -> dict[str, Any]:
        """Keyword arguments that rebuild this architecture: ``ModifiedResNet(**t.config)``."""
        return dict(
            layers=self._layers,
            output_dim=self.output_dim,
            heads=self.heads,
            input_resolution=self.input_resolution,
            width=self.width,
        )

    def _stem(self, x: torch.Tensor) -> torch.Tensor:
        x = self.relu1(self.bn1(self.conv1(x)))
        x = self.relu2(self.bn2(self.conv2(x)))
        x = self.relu3(self.bn3(self.conv3(x)))
        return self.avgpool(x)

    def _stages(self) -> list[tuple[str, Callable[[torch.Tensor], torch.Tensor]]]:
        return [
            ("stem", self._stem),
            ("layer1", self.layer1),
            ("layer2", self.layer2),
            ("layer3", self.layer3),
            ("layer4", self.layer4),
            ("embedding", self.attnpool),
        ]

"""The atlas color network: atlas point (u, v) -> RGB, one texture per layer.

(Formerly ``vecsketch.atlas.colour``; that name still imports, with a DeprecationWarning.)
"""

from __future__ import annotations

import torch
from torch import nn

from vecsketch.atlas.encoding import GridEncoding, PositionalEncoding, level_resolutions
from vecsketch.atlas.mlp import MLP

COLOR_KINDS = ("grid", "mlp")
FOREGROUND, BACKGROUND = 0, 1


class AtlasColor(nn.Module):
    """Atlas (u, v) (N, 2) in [-1, 1]^2 of layer 0 (foreground) or 1 (background) -> RGB (N, 3).

    - ``"mlp"`` (NLA): one MLP for both layers, the foreground atlas read at (u, v)/2 + 1/2 and
      the background at (u, v)/2 - 1/2 (disjoint quarters of one domain), positional encoding
      with ``pe_frequencies`` frequencies, skip connections, tanh output mapped to (0, 1).
    - ``"grid"`` (CPU default): per layer, a multiresolution grid over [-1, 1]^2 whose summed
      values are the color (0.5 + sum: a texture pyramid, no decoder). Colors are not clamped
      while training (clamping would stop gradients); :meth:`LayeredAtlas.reconstruct` clamps.
    """

    def __init__(
        self,
        *,
        kind: str = "grid",
        hidden: int = 256,
        layers: int = 8,
        pe_frequencies: int = 10,
        skips: tuple[int, ...] = (4, 7),
        grid_coarsest: int = 16,
        grid_finest: int = 512,
        grid_levels: int = 6,
    ) -> None:
        super().__init__()
        if kind not in COLOR_KINDS:
            raise ValueError(f"atlas color kind must be one of {COLOR_KINDS}, got {kind!r}")
        self.kind = kind
        if kind == "mlp":
            self.encoding = PositionalEncoding(2, pe_frequencies)
            self.mlp = MLP(self.encoding.out_dim, 3, hidden, layers, skips)
        else:
            res = [
                (n + 1, n + 1) for n in level_resolutions(grid_coarsest, grid_finest, grid_levels)
            ]
            self.textures = nn.ModuleList(
                GridEncoding(res, 3, (1.0, 1.0), reduce="sum") for _ in range(2)
            )

    def forward(self, uv: torch.Tensor, layer: int) -> torch.Tensor:
        if layer not in (FOREGROUND, BACKGROUND):
            raise ValueError(f"layer must be 0 (foreground) or 1 (background), got {layer!r}")
        if self.kind == "mlp":
            shift = 0.5 if layer == FOREGROUND else -0.5
            h = self.encoding(uv * 0.5 + shift)
            return 0.5 * (torch.tanh(self.mlp(h)) + 1.0)
        return 0.5 + self.textures[layer](uv)

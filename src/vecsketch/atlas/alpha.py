"""The alpha network: video point (x, y, t) -> foreground opacity in (0, 1)."""

from __future__ import annotations

import torch
from torch import nn

from vecsketch.atlas.coords import Normalizer
from vecsketch.atlas.encoding import GridEncoding, PositionalEncoding
from vecsketch.atlas.mapping import frame_grid_resolutions
from vecsketch.atlas.mlp import MLP

ALPHA_KINDS = ("grid", "mlp")
# alpha is kept inside [EPS, 1 - EPS] (as NLA does) so that the bootstrapping BCE stays finite.
EPS = 0.001


class AlphaNetwork(nn.Module):
    """Normalised (x_n, y_n, t_n) (N, 3) -> alpha (N, 1) in [0.001, 0.999].

    - ``"mlp"`` (NLA): positional encoding with ``pe_frequencies`` frequencies, an MLP of
      ``layers`` x ``hidden``, tanh output mapped to (0, 1).
    - ``"grid"`` (CPU default): the sum of a multiresolution grid over (x, y, t) is a logit,
      alpha = sigmoid(logit). A logit that is linear inside a cell crosses zero at a sub-cell
      position, so the finest level can be coarser than the pixels and edges stay sharp.
    """

    def __init__(
        self,
        norm: Normalizer,
        *,
        kind: str = "grid",
        hidden: int = 256,
        layers: int = 8,
        pe_frequencies: int = 5,
        grid_coarsest: int = 8,
        grid_finest: int = 64,
        grid_levels: int = 4,
        time_nodes: int | None = None,
    ) -> None:
        super().__init__()
        if kind not in ALPHA_KINDS:
            raise ValueError(f"alpha kind must be one of {ALPHA_KINDS}, got {kind!r}")
        self.kind = kind
        if kind == "mlp":
            self.encoding = PositionalEncoding(3, pe_frequencies)
            self.mlp = MLP(self.encoding.out_dim, 1, hidden, layers)
        else:
            res = frame_grid_resolutions(norm, grid_coarsest, grid_finest, grid_levels, time_nodes)
            ex, ey = norm.extent
            self.grid = GridEncoding(res, 1, (ex, ey, 1.0), reduce="sum")

    def forward(self, xyt: torch.Tensor) -> torch.Tensor:
        if self.kind == "mlp":
            a = 0.5 * (torch.tanh(self.mlp(self.encoding(xyt))) + 1.0)
        else:
            a = torch.sigmoid(self.grid(xyt))
        return a * (1 - 2 * EPS) + EPS

"""A plain ReLU MLP with optional skip connections (NLA's implicit networks)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn


class MLP(nn.Module):
    """``layers`` linear layers (the last one is the output), ReLU between them.

    ``skips`` lists hidden-layer indices whose input is concatenated with the network's input
    (NLA's atlas network uses layers 4 and 7). Input (..., in_dim), output (..., out_dim).
    """

    def __init__(
        self, in_dim: int, out_dim: int, hidden: int, layers: int, skips: Sequence[int] = ()
    ) -> None:
        super().__init__()
        if layers < 2:
            raise ValueError(f"an MLP needs at least 2 layers (hidden + output), got {layers}")
        self.skips = tuple(int(s) for s in skips)
        dims_in = []
        for i in range(layers):
            d = in_dim if i == 0 else hidden
            if i in self.skips and i > 0:
                d += in_dim
            dims_in.append(d)
        self.layers = nn.ModuleList(
            nn.Linear(dims_in[i], hidden if i < layers - 1 else out_dim) for i in range(layers)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            if i in self.skips and i > 0:
                h = torch.cat((h, x), dim=-1)
            h = layer(h)
            if i < last:
                h = torch.relu(h)
        return h

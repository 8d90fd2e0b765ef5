"""Input encodings: NLA's positional encoding and multiresolution dense grids.

:class:`GridEncoding` is the CPU-friendly alternative to an MLP: a stack of dense grids of
increasing resolution over a 2D or 3D box, read with (bi/tri)linear interpolation
(``torch.nn.functional.grid_sample``, pure torch, no compiled extension) and either summed (the
grid values are the output, e.g. a texture or a displacement field) or concatenated (features for
a small MLP). Dense rather than hashed grids: at the resolutions a short clip needs they fit in a
few MB, have no collisions and their interpolation is differentiable in the input coordinates,
which the sketch losses need.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


class PositionalEncoding(nn.Module):
    """x -> [x, sin(2^k pi x), cos(2^k pi x) for k < num_frequencies] (NLA's encoding).

    Input (..., in_dim), output (..., out_dim) with out_dim = in_dim (1 + 2 num_frequencies)
    (without the raw input when ``include_input`` is False).
    """

    # buffers (register_buffer): typed here for type checkers, which read Module.__getattr__
    freqs: torch.Tensor

    def __init__(self, in_dim: int, num_frequencies: int, include_input: bool = True) -> None:
        super().__init__()
        for name, v, low in (("in_dim", in_dim, 1), ("num_frequencies", num_frequencies, 0)):
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < low:
                raise ValueError(f"{name} must be an int >= {low}, got {v!r}")
        if num_frequencies == 0 and not include_input:
            raise ValueError("num_frequencies=0 with include_input=False encodes nothing "
                             "(out_dim would be 0)")  # fmt: skip
        self.in_dim = int(in_dim)
        self.num_frequencies = int(num_frequencies)
        self.include_input = bool(include_input)
        freqs = (2.0 ** torch.arange(self.num_frequencies, dtype=torch.float64)) * math.pi
        self.register_buffer("freqs", freqs.float(), persistent=False)

    @property
    def out_dim(self) -> int:
        return self.in_dim * (int(self.include_input) + 2 * self.num_frequencies)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.num_frequencies == 0:
            return x
        arg = x[..., None, :] * self.freqs.to(x.dtype)[:, None]  # (..., F, D)
        parts = [torch.sin(arg).flatten(-2), torch.cos(arg).flatten(-2)]
        if self.include_input:
            parts.insert(0, x)
        return torch.cat(parts, dim=-1)


def level_resolutions(coarsest: int, finest: int, levels: int) -> list[int]:
    """``levels`` node counts growing geometrically from ``coarsest`` to ``finest``."""
    if levels == 1:
        return [int(finest)]
    g = (finest / coarsest) ** (1.0 / (levels - 1))
    return [max(2, round(coarsest * g**i)) for i in range(levels)]


class GridEncoding(nn.Module):
    """Multiresolution dense grids over the box ``[-b_k, b_k]`` of each input axis k.

    Args:
        resolutions: per level, the node counts along each axis, in input-axis order (x, y) or
            (x, y, t); nodes sit at both ends of every axis (``align_corners=True``).
        features: values per node.
        bounds: half-extent b_k of the box along each axis (inputs outside are clamped).
        reduce: ``"sum"`` (output (..., features)) or ``"concat"`` (output (..., L features)).
        init_std: standard deviation of the initial node values (0 = zeros).

    Input (..., D) with D = 2 or 3; output as described for ``reduce``. Differentiable in the
    input (piecewise (bi/tri)linear) and in the node values.
    """

    # buffers (register_buffer): typed here for type checkers, which read Module.__getattr__
    inv_bounds: torch.Tensor

    def __init__(
        self,
        resolutions: Sequence[Sequence[int]],
        features: int,
        bounds: Sequence[float],
        *,
        reduce: str = "sum",
        init_std: float = 0.0,
    ) -> None:
        super().__init__()
        if reduce not in ("sum", "concat"):
            raise ValueError(f"reduce must be 'sum' or 'concat', got {reduce!r}")
        dims = {len(r) for r in resolutions}
        if len(dims) != 1 or next(iter(dims)) not in (2, 3) or len(bounds) not in dims:
            raise ValueError(
                f"resolutions must all be 2D or 3D and match bounds, got {resolutions} / {bounds}"
            )
        self.dim = len(bounds)
        self.features = int(features)
        self.reduce = reduce
        self.resolutions = [tuple(int(n) for n in r) for r in resolutions]
        self.register_buffer(
            "inv_bounds", torch.tensor([1.0 / float(b) for b in bounds]), persistent=False
        )
        grids = []
        for r in self.resolutions:
            shape = (1, self.features) + tuple(reversed(r))  # grid_sample wants (..., [D], H, W)
            g = torch.zeros(shape) if init_std == 0 else torch.randn(shape) * init_std
            grids.append(nn.Parameter(g))
        self.grids = nn.ParameterList(grids)

    @property
    def out_dim(self) -> int:
        return self.features * (1 if self.reduce == "sum" else len(self.grids))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-1]
        g = (x.reshape(-1, self.dim) * self.inv_bounds.to(x.dtype)).clamp(-1, 1)
        n = g.shape[0]
        g = g.view(1, 1, n, self.dim) if self.dim == 2 else g.view(1, 1, 1, n, self.dim)
        outs = []
        for grid in self.grids:
            o = F.grid_sample(grid, g, mode="bilinear", padding_mode="border", align_corners=True)
            outs.append(o.reshape(self.features, n))
        out = torch.stack(outs).sum(0) if self.reduce == "sum" else torch.cat(outs, 0)
        return out.t().reshape(*lead, -1)

"""The mapping networks M_f and M_b: video point (x, y, t) -> atlas point (u, v)."""

from __future__ import annotations

import torch
from torch import nn

from vecsketch.atlas.coords import Normalizer
from vecsketch.atlas.encoding import GridEncoding, PositionalEncoding, level_resolutions
from vecsketch.atlas.mlp import MLP

MAPPING_KINDS = ("grid", "mlp")


def frame_grid_resolutions(
    norm: Normalizer, coarsest: int, finest: int, levels: int, time_nodes: int | None
) -> list[tuple[int, int, int]]:
    """Node counts (x, y, t) per level of a grid over the video box.

    ``coarsest``/``finest`` count cells along the frame's longer side; the other side gets
    proportionally fewer. Along t there are ``time_nodes`` nodes (default: one per frame, so a
    node sits exactly on every frame).
    """
    nt = norm.num_frames if time_nodes is None else max(1, min(norm.num_frames, int(time_nodes)))
    out = []
    for c in level_resolutions(coarsest, finest, levels):
        nx = max(2, round(c * norm.width / norm.long_side) + 1)
        ny = max(2, round(c * norm.height / norm.long_side) + 1)
        out.append((nx, ny, nt))
    return out


class AtlasMapping(nn.Module):
    """A mapping network: normalised (x_n, y_n, t_n) (N, 3) -> atlas (u, v) (N, 2).

    Two kinds:

    - ``"mlp"`` (NLA): an MLP of ``layers`` x ``hidden`` on the raw coordinates (or their
      positional encoding with ``pe_frequencies`` > 0), tanh output, so (u, v) in (-1, 1)^2.
    - ``"grid"`` (the CPU default): a per-frame affine map of (x_n, y_n), linearly interpolated
      between frames for fractional t, plus a residual displacement from a multiresolution grid
      over (x, y, t). The affine part captures the bulk (camera pan, object translation, rotation,
      scale) with 6 numbers per frame, the residual the non-rigid rest. Starts exactly at the
      scaled identity (affine = s I, residual = 0).
    """

    def __init__(
        self,
        norm: Normalizer,
        *,
        kind: str = "grid",
        hidden: int = 256,
        layers: int = 6,
        pe_frequencies: int = 0,
        grid_coarsest: int = 4,
        grid_finest: int = 32,
        grid_levels: int = 3,
        time_nodes: int | None = None,
    ) -> None:
        super().__init__()
        if kind not in MAPPING_KINDS:
            raise ValueError(f"mapping kind must be one of {MAPPING_KINDS}, got {kind!r}")
        self.kind = kind
        self.norm = norm
        if kind == "mlp":
            self.encoding = PositionalEncoding(3, pe_frequencies) if pe_frequencies else None
            in_dim = self.encoding.out_dim if self.encoding is not None else 3
            self.mlp = MLP(in_dim, 2, hidden, layers)
        else:
            s = norm.uv_scale
            eye = torch.tensor([[s, 0.0, 0.0], [0.0, s, 0.0]])
            self.affine = nn.Parameter(eye.repeat(norm.num_frames, 1, 1))  # (T, 2, 3)
            res = frame_grid_resolutions(norm, grid_coarsest, grid_finest, grid_levels, time_nodes)
            ex, ey = norm.extent
            self.residual = GridEncoding(res, 2, (ex, ey, 1.0), reduce="sum")

    def frame_affine(self, tn: torch.Tensor) -> torch.Tensor:
        """Per-point affine (N, 2, 3), interpolated between the two nearest frames."""
        f = self.norm.frame_index(tn)
        i0 = f.floor().long().clamp(0, self.norm.num_frames - 1)
        i1 = (i0 + 1).clamp(max=self.norm.num_frames - 1)
        w = (f - i0.to(f.dtype))[:, None, None]
        # index_select, not self.affine[i0]: the backward of advanced indexing (index_put_ with
        # accumulate) adds with atomics in parallel on CPU, in an order that changes from run to
        # run with 2+ threads; index_select's (index_add_) adds in index order, the same bits
        # as indexing gives with 1 thread.
        a0, a1 = self.affine.index_select(0, i0), self.affine.index_select(0, i1)
        return a0 * (1 - w) + a1 * w

    def forward(self, xyt: torch.Tensor) -> torch.Tensor:
        return self.split(xyt)[0]

    def split(self, xyt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(uv (N, 2), residual displacement (N, 2) or None for "mlp")."""
        if self.kind == "mlp":
            h = self.encoding(xyt) if self.encoding is not None else xyt
            return torch.tanh(self.mlp(h)), None
        a = self.frame_affine(xyt[:, 2])
        xy = xyt[:, :2]
        uv = (a[:, :, :2] @ xy[:, :, None])[:, :, 0] + a[:, :, 2]
        res = self.residual(xyt)
        return uv + res, res

    def identity_target(self, xyt: torch.Tensor) -> torch.Tensor:
        """The pretraining target: the scaled identity s (x_n, y_n), (N, 2)."""
        return self.norm.uv_scale * xyt[:, :2]

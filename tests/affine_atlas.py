"""A stand-in atlas for sketcher tests: the synthetic clip's exact correspondence."""

import torch
from torch import nn


class AffineAtlas(nn.Module):
    """The synthetic clip's ground-truth correspondence as an 'atlas': a pixel x of frame t maps to
    where it is in frame 0, A_0 A_t^-1 x, scaled to [-1, 1] like an atlas' uv."""

    def __init__(self, clip):
        super().__init__()
        A = clip.foreground_affine.double()
        full = torch.cat(
            [A, torch.tensor([0.0, 0.0, 1.0], dtype=A.dtype).expand(A.shape[0], 1, 3)], 1
        )
        to_first = full[0] @ torch.linalg.inv(full)  # (T, 3, 3): frame t pixels -> frame 0 pixels
        self.register_buffer("map", to_first[:, :2])
        self.scale = 2.0 / max(clip.height, clip.width)

    def map_foreground(self, xy, t):
        t = torch.as_tensor(t, device=xy.device).long().expand(xy.shape[:-1])
        M = self.map.to(xy.dtype)[t]  # (..., 2, 3)
        uv = (M[..., :2] @ xy[..., None])[..., 0] + M[..., 2]
        return uv * self.scale - 1.0

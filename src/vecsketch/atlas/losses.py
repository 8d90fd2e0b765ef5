"""The Layered Neural Atlas losses as plain functions of tensors.

Shapes: N sample points; colours (N, 3) in [0, 1]; alpha (N, 1); atlas points (N, 2); Jacobians
(N, 2, 2) of M with respect to pixels, divided by the identity's ``uv_per_pixel`` so that the
initial scaled identity has J = I. ``docs/atlas.md`` lists every formula with its weight.
"""

from __future__ import annotations

import math

import torch

_RIGID_MIN = 2.0 * math.sqrt(2.0)  # value of the rigidity term for a rotation (J^T J = I)


def rgb_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """mean_p ||C(p) - I(p)||^2 over (N, 3) colours."""
    return ((pred - target) ** 2).sum(-1).mean()


def gradient_loss(pred_d: torch.Tensor, target_d: torch.Tensor) -> torch.Tensor:
    """mean ||dC - dI||^2 over finite differences (N, K, 3) (K differences per point)."""
    return ((pred_d - target_d) ** 2).sum(-1).mean()


def sparsity_loss(rgb_fg: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """mean_p ||(1 - alpha(p)) A(M_f(p))||^2: the foreground atlas is empty (black) wherever the
    foreground is not seen, so it does not copy the background."""
    return (((1.0 - alpha) * rgb_fg) ** 2).sum(-1).mean()


def jacobian(
    uv0: torch.Tensor,
    uv_x: torch.Tensor,
    uv_y: torch.Tensor,
    hx: torch.Tensor | float,
    hy: torch.Tensor | float,
    uv_per_pixel: float,
) -> torch.Tensor:
    """Finite-difference Jacobian (N, 2, 2) of a mapping from M at p, p + (hx, 0), p + (0, hy)
    (each (N, 2)); steps in pixels (scalars or (N,)), result in units of the scaled identity."""
    hx = torch.as_tensor(hx, dtype=uv0.dtype, device=uv0.device).reshape(-1, 1)
    hy = torch.as_tensor(hy, dtype=uv0.dtype, device=uv0.device).reshape(-1, 1)
    dx = (uv_x - uv0) / (hx * uv_per_pixel)
    dy = (uv_y - uv0) / (hy * uv_per_pixel)
    return torch.stack((dx, dy), dim=-1)  # columns: d/dx, d/dy


def rigidity_loss(jac: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """mean ( ||J^T J||_F + ||(J^T J)^-1||_F ) - 2 sqrt(2) (NLA's symmetric rigidity term; 0 for a
    rotation, grows for stretch, shrink and shear). ``eps`` regularises the inverse."""
    jtj = jac.transpose(1, 2) @ jac
    a = jtj[:, 0, 0] + eps
    b = jtj[:, 0, 1]
    c = jtj[:, 1, 0]
    d = jtj[:, 1, 1] + eps
    det = a * d - b * c
    inv_norm = torch.sqrt(a * a + b * b + c * c + d * d) / det.abs().clamp_min(1e-12)
    return (jtj.flatten(1).norm(dim=1) + inv_norm).mean() - _RIGID_MIN


def flow_loss(
    uv_p: torch.Tensor, uv_q: torch.Tensor, weight: torch.Tensor, uv_per_pixel: float
) -> torch.Tensor:
    """sum_p w_p ||M(p) - M(p + flow(p))|| / sum_p w_p, distances in pixels of the identity.

    ``weight`` (N,) is the consistency mask times the layer's opacity (alpha for M_f, 1 - alpha
    for M_b).
    """
    d = (uv_p - uv_q).norm(dim=-1) / uv_per_pixel
    return (weight * d).sum() / weight.sum().clamp_min(1.0)


def alpha_flow_loss(
    alpha_p: torch.Tensor, alpha_q: torch.Tensor, valid: torch.Tensor
) -> torch.Tensor:
    """sum_p v_p |alpha(p) - alpha(p + flow(p))| / sum_p v_p over consistent flow (v in {0, 1})."""
    d = (alpha_p.reshape(-1) - alpha_q.reshape(-1)).abs()
    return (valid * d).sum() / valid.sum().clamp_min(1.0)


def bootstrap_loss(alpha: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of alpha against the masks: mean -(m log a + (1 - m) log(1 - a))."""
    a = alpha.reshape(-1)
    m = mask.reshape(-1).to(a.dtype)
    return -(m * torch.log(a) + (1 - m) * torch.log(1 - a)).mean()


def identity_loss(uv: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Pretraining: mean ||M(p) - s (x_n, y_n)||^2."""
    return ((uv - target) ** 2).sum(-1).mean()

"""The Layered Neural Atlas losses as plain functions of tensors.

Shapes: N sample points; colours (N, 3) in [0, 1]; alpha (N, 1); atlas points (N, 2); Jacobians
(N, 2, 2) of M with respect to pixels, divided by the identity's ``uv_per_pixel`` so that the
initial scaled identity has J = I. ``docs/atlas.md`` lists every formula with its weight.

Data-parallel training splits a step's samples over processes and sums the gradients, so every
term can also be evaluated on a share of the samples: the means take ``count`` (the number of
samples over all processes; the result is the share's sum / count) and the weighted means are
split with :func:`ratio_share`. Summed over the processes, the shares have the value and the
gradient of the term over all samples.
"""

from __future__ import annotations

import math

import torch

_RIGID_MIN = 2.0 * math.sqrt(2.0)  # value of the rigidity term for a rotation (J^T J = I)


def sample_mean(values: torch.Tensor, count: int | None = None) -> torch.Tensor:
    """The mean of ``values`` (any shape), or ``values.sum() / count`` when they are one
    process's share of ``count`` values in all."""
    if count is None:
        return values.mean()
    return values.sum() / count


def rgb_loss(pred: torch.Tensor, target: torch.Tensor, count: int | None = None) -> torch.Tensor:
    """mean_p ||C(p) - I(p)||^2 over (N, 3) colours (``count``: see :func:`sample_mean`)."""
    return sample_mean(((pred - target) ** 2).sum(-1), count)


def gradient_loss(
    pred_d: torch.Tensor, target_d: torch.Tensor, count: int | None = None
) -> torch.Tensor:
    """mean ||dC - dI||^2 over finite differences (N, K, 3) (K differences per point;
    ``count`` counts differences, N K over all processes)."""
    return sample_mean(((pred_d - target_d) ** 2).sum(-1), count)


def sparsity_loss(
    rgb_fg: torch.Tensor, alpha: torch.Tensor, count: int | None = None
) -> torch.Tensor:
    """mean_p ||(1 - alpha(p)) A(M_f(p))||^2: the foreground atlas is empty (black) wherever the
    foreground is not seen, so it does not copy the background."""
    return sample_mean((((1.0 - alpha) * rgb_fg) ** 2).sum(-1), count)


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


def rigidity_loss(jac: torch.Tensor, eps: float = 1e-3, count: int | None = None) -> torch.Tensor:
    """mean ( ||J^T J||_F + ||(J^T J)^-1||_F ) - 2 sqrt(2) (NLA's symmetric rigidity term; 0 for a
    rotation, grows for stretch, shrink and shear). ``eps`` regularises the inverse; with
    ``count`` the share of the mean and of the constant of these N of ``count`` Jacobians."""
    jtj = jac.transpose(1, 2) @ jac
    a = jtj[:, 0, 0] + eps
    b = jtj[:, 0, 1]
    c = jtj[:, 1, 0]
    d = jtj[:, 1, 1] + eps
    det = a * d - b * c
    inv_norm = torch.sqrt(a * a + b * b + c * c + d * d) / det.abs().clamp_min(1e-12)
    per = jtj.flatten(1).norm(dim=1) + inv_norm
    if count is None:
        return per.mean() - _RIGID_MIN
    return (per.sum() - _RIGID_MIN * per.shape[0]) / count


def weighted_mean(num: torch.Tensor, den: torch.Tensor) -> torch.Tensor:
    """``num / max(den, 1)``: a weighted mean from its sums sum(w d) and sum(w) (the sum itself
    where the weights add up to less than 1)."""
    return num / den.clamp_min(1.0)


def flow_loss_sums(
    uv_p: torch.Tensor, uv_q: torch.Tensor, weight: torch.Tensor, uv_per_pixel: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """(sum_p w_p ||M(p) - M(p + flow(p))||, sum_p w_p): the two sums of :func:`flow_loss`."""
    d = (uv_p - uv_q).norm(dim=-1) / uv_per_pixel
    return (weight * d).sum(), weight.sum()


def flow_loss(
    uv_p: torch.Tensor, uv_q: torch.Tensor, weight: torch.Tensor, uv_per_pixel: float
) -> torch.Tensor:
    """sum_p w_p ||M(p) - M(p + flow(p))|| / sum_p w_p, distances in pixels of the identity.

    ``weight`` (N,) is the consistency mask times the layer's opacity (alpha for M_f, 1 - alpha
    for M_b).
    """
    return weighted_mean(*flow_loss_sums(uv_p, uv_q, weight, uv_per_pixel))


def alpha_flow_loss_sums(
    alpha_p: torch.Tensor, alpha_q: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(sum_p v_p |alpha(p) - alpha(p + flow(p))|, sum_p v_p): the sums of :func:`alpha_flow_loss`."""
    d = (alpha_p.reshape(-1) - alpha_q.reshape(-1)).abs()
    return (valid * d).sum(), valid.sum()


def alpha_flow_loss(
    alpha_p: torch.Tensor, alpha_q: torch.Tensor, valid: torch.Tensor
) -> torch.Tensor:
    """sum_p v_p |alpha(p) - alpha(p + flow(p))| / sum_p v_p over consistent flow (v in {0, 1})."""
    return weighted_mean(*alpha_flow_loss_sums(alpha_p, alpha_q, valid))


def ratio_share(
    num: torch.Tensor, den: torch.Tensor, num_total: torch.Tensor, den_total: torch.Tensor
) -> torch.Tensor:
    """This process's share of :func:`weighted_mean` ``(num_total, den_total)``.

    ``num`` and ``den`` are the sums over this process's samples (with their graph),
    ``num_total`` and ``den_total`` the sums over all processes (detached scalars, e.g. from an
    all-reduce). Summed over the processes the shares equal the weighted mean, and so do their
    gradients, including the part through the weights (for weights that carry a gradient):
    d(N / D) = (dN - (N / D) dD) / D, and dN, dD are sums of the processes' dn, dd.
    """
    d = den_total.clamp_min(1.0)
    through_den = (den_total >= 1.0).to(num.dtype) * (num_total / d)  # 0 where the 1 clamps
    return (num - through_den * (den - den.detach())) / d


def bootstrap_loss(
    alpha: torch.Tensor, mask: torch.Tensor, count: int | None = None
) -> torch.Tensor:
    """Binary cross-entropy of alpha against the masks: mean -(m log a + (1 - m) log(1 - a))."""
    a = alpha.reshape(-1)
    m = mask.reshape(-1).to(a.dtype)
    return -sample_mean(m * torch.log(a) + (1 - m) * torch.log(1 - a), count)


def identity_loss(uv: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Pretraining: mean ||M(p) - s (x_n, y_n)||^2."""
    return ((uv - target) ** 2).sum(-1).mean()

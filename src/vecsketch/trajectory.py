"""Smooth trajectories: each control point's path over time as a polynomial in the Bernstein basis.

With ``SketchConfig(trajectory="bernstein")`` the optimiser moves, instead of every frame's
control points, the Bernstein coefficients of each point's path (Zhu et al., "Vector sketch
animation generation with differentiable motion trajectories", 2025): a semantic gradient on one
frame then moves the whole trajectory, and a path can only bend as much as its degree allows.

One window of frames ``t = 0 .. L-1`` at times ``u_t = t / (L - 1)``, degree ``d``::

    b_{i,d}(u) = C(d, i) u^i (1 - u)^(d - i),   i = 0 .. d       (sum_i b_{i,d}(u) = 1)
    p_t = sum_i b_{i,d}(u_t) c_i                                  (B: (L, d+1), p = B @ c)

A long clip is cut into windows of ``window`` frames that share their end frames (frame
``a_j + window - 1`` ends window j and starts window j+1). Bernstein polynomials interpolate
their end coefficients (``p(0) = c_0``, ``p(1) = c_d``), so making window j's last coefficient
window j+1's first gives C0 continuity at every join (no jump) with ``K = J d + 1``
coefficients for J windows. :func:`trajectory_basis` is that (T, K) matrix, rows summing to 1
with non-negative entries: every ``p_t`` is a convex combination of coefficients, so clamping
the coefficients to a box keeps every point in it. The coefficients start as the least-squares
fit to the tracked initial points (:func:`fit_trajectory`: ``c = pinv(B) p``), and
``p = B c`` (:func:`evaluate_trajectory`) is linear, so the gradient of the points gives the
coefficients' by the chain rule, ``dL/dc = B^T dL/dp`` (what :class:`BernsteinTrajectory`
does between a step's backward and Adam).
"""

from __future__ import annotations

import math

import torch

from vecsketch._checks import describe, require_float, require_positive_int, require_tensor

__all__ = [
    "bernstein_basis",
    "trajectory_windows",
    "trajectory_basis",
    "fit_trajectory",
    "evaluate_trajectory",
    "BernsteinTrajectory",
]


def bernstein_basis(
    T: int,
    degree: int,
    *,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """The Bernstein basis of ``degree`` sampled at ``T`` evenly spaced times of [0, 1].

    ``B[t, i] = C(d, i) u_t^i (1 - u_t)^(d - i)`` with ``u_t = t / (T - 1)`` (``u_0 = 0`` when
    T = 1).

    Args:
        T: number of frames (>= 1).
        degree: the polynomial degree d (>= 0).
        dtype, device: of the result.
    Returns:
        (T, degree + 1); every row sums to 1.

    Example:
        >>> from vecsketch.trajectory import bernstein_basis
        >>> bernstein_basis(3, 2)
        tensor([[1.0000, 0.0000, 0.0000],
                [0.2500, 0.5000, 0.2500],
                [0.0000, 0.0000, 1.0000]], dtype=torch.float64)
    """
    T = require_positive_int("T", T)
    degree = require_positive_int("degree", degree, minimum=0)
    u = torch.arange(T, dtype=torch.float64) / max(T - 1, 1)
    i = torch.arange(degree + 1, dtype=torch.float64)
    binom = torch.tensor([math.comb(degree, k) for k in range(degree + 1)], dtype=torch.float64)
    # u^0 and (1-u)^0 are 1 even at u = 0 or 1 (torch.pow(0, 0) = 1): the ends are exact.
    basis = binom * u[:, None].pow(i) * (1.0 - u[:, None]).pow(degree - i)
    return basis.to(dtype=dtype, device=device)


def trajectory_windows(T: int, degree: int, window: int | None = None) -> list[tuple[int, int]]:
    """The windows of a piecewise trajectory: ``(first, last)`` frame of each, inclusive.

    Windows of ``window`` frames share their end frames: ``(0, w-1), (w-1, 2w-2), ...``; the
    last ends at frame T-1, and one that would have fewer than ``degree + 1`` frames (too few
    to pin a degree-d polynomial) joins the previous window. ``window=None``: one window.

    Args:
        T: number of frames (>= degree + 1).
        degree: polynomial degree of each window (>= 0).
        window: frames per window (>= degree + 1), or None.
    Returns:
        a list of (first, last) pairs covering 0 .. T-1.

    Example:
        >>> from vecsketch.trajectory import trajectory_windows
        >>> trajectory_windows(20, 3, 8)
        [(0, 7), (7, 14), (14, 19)]
    """
    T = require_positive_int("T", T)
    degree = require_positive_int("degree", degree, minimum=0)
    if T < degree + 1:
        raise ValueError(f"a degree-{degree} trajectory needs at least {degree + 1} frames, got T={T}")
    if window is None or window >= T:
        return [(0, T - 1)]
    window = require_positive_int("window", window, minimum=2)
    if window < degree + 1:
        raise ValueError(f"window must have at least degree + 1 = {degree + 1} frames, got {window}")
    out: list[tuple[int, int]] = []
    first = 0
    while first < T - 1:
        last = min(first + window - 1, T - 1)
        if out and last - first < degree:  # too short to pin the polynomial: extend the previous
            out[-1] = (out[-1][0], last)
        else:
            out.append((first, last))
        first = last
    return out


def trajectory_basis(
    T: int,
    degree: int,
    window: int | None = None,
    *,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """The piecewise Bernstein basis of a clip: ``points = basis @ coeffs`` (module docstring).

    Window j (:func:`trajectory_windows`) uses coefficients ``j d .. j d + d``; its last is the
    next window's first, so the trajectory is continuous at every join.

    Args:
        T, degree, window: as :func:`trajectory_windows`.
        dtype, device: of the result.
    Returns:
        (T, K) with K = J degree + 1 for J windows; rows sum to 1, entries >= 0.

    Example:
        >>> from vecsketch.trajectory import trajectory_basis
        >>> B = trajectory_basis(20, 3, 8)
        >>> tuple(B.shape), bool(B.sum(1).allclose(B.new_ones(20)))
        ((20, 10), True)
    """
    windows = trajectory_windows(T, degree, window)
    out = torch.zeros(T, len(windows) * degree + 1, dtype=torch.float64)
    for j, (first, last) in enumerate(windows):
        out[first : last + 1, j * degree : j * degree + degree + 1] = bernstein_basis(
            last - first + 1, degree
        )
    return out.to(dtype=dtype, device=device)


def _check_basis(basis: object) -> torch.Tensor:
    basis = require_float("basis", require_tensor("basis", basis))
    if basis.dim() != 2 or basis.shape[0] < basis.shape[1]:
        raise ValueError(f"basis must be a (T, K) matrix with T >= K, got {describe(basis)}")
    return basis


def fit_trajectory(points: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """The least-squares coefficients of paths: ``argmin_c |basis @ c - points|^2``.

    Args:
        points: (T, ...) float, e.g. (T, N, 4, 2) control points, pixels.
        basis: (T, K) (:func:`trajectory_basis`), full column rank.
    Returns:
        (K, ...) in points' dtype and device (solved in float64 through the pseudo-inverse).

    Example:
        >>> import torch
        >>> from vecsketch.trajectory import evaluate_trajectory, fit_trajectory, trajectory_basis
        >>> t = torch.arange(12, dtype=torch.float64)
        >>> path = torch.stack([t ** 2, 3 - t], dim=1)                # (12, 2): degree <= 2
        >>> B = trajectory_basis(12, 2)
        >>> bool(evaluate_trajectory(fit_trajectory(path, B), B).allclose(path))
        True
    """
    points = require_float("points", require_tensor("points", points))
    basis = _check_basis(basis)
    if points.dim() < 1 or points.shape[0] != basis.shape[0]:
        raise ValueError(
            f"points must have basis' {basis.shape[0]} frames first, got {describe(points)}"
        )
    pinv = torch.linalg.pinv(basis.to(torch.float64))
    flat = points.reshape(points.shape[0], -1).to(device=basis.device, dtype=torch.float64)
    coeffs = (pinv @ flat).reshape(basis.shape[1], *points.shape[1:])
    return coeffs.to(dtype=points.dtype, device=points.device)


def evaluate_trajectory(coeffs: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """Every frame's points from the coefficients: ``p_t = sum_k basis[t, k] coeffs[k]``.

    Differentiable in ``coeffs`` (and ``basis``).

    Args:
        coeffs: (K, ...) float.
        basis: (T, K), coeffs' dtype and device.
    Returns:
        (T, ...).

    Example:
        >>> import torch
        >>> from vecsketch.trajectory import bernstein_basis, evaluate_trajectory
        >>> c = torch.tensor([[0.0, 0.0], [10.0, 20.0]], dtype=torch.float64)   # a line
        >>> evaluate_trajectory(c, bernstein_basis(3, 1))[1]
        tensor([ 5., 10.], dtype=torch.float64)
    """
    coeffs = require_float("coeffs", require_tensor("coeffs", coeffs))
    basis = require_float("basis", require_tensor("basis", basis))
    if basis.dim() != 2 or coeffs.dim() < 1 or coeffs.shape[0] != basis.shape[1]:
        raise ValueError(
            f"coeffs must be (K, ...) for a (T, K) basis, got coeffs {describe(coeffs)} and "
            f"basis {describe(basis)}"
        )
    flat = basis @ coeffs.reshape(coeffs.shape[0], -1)
    return flat.reshape(basis.shape[0], *coeffs.shape[1:])


class BernsteinTrajectory:
    """The parameter of a run with ``trajectory="bernstein"``: coefficients (K, N, 4, 2), a
    leaf that Adam moves, and the (T, K) basis that turns them into every frame's points.

    The step is evaluated on a points leaf as with free points (chunks of frames, distributed
    reduction, re-anchoring all see (T, N, 4, 2)); :meth:`pull_gradient` then gives the
    coefficients ``B^T dL/dp`` (exact: the map is linear) and :meth:`write_points` puts
    ``B c`` back into the points after Adam.

    Args:
        basis: (T, K) (:func:`trajectory_basis`).
        coeffs: (K, N, 4, 2) initial coefficients (copied, made a leaf that requires grad).

    Example:
        >>> import torch
        >>> from vecsketch.trajectory import BernsteinTrajectory
        >>> points = torch.rand(9, 2, 4, 2, dtype=torch.float64) * 32
        >>> traj = BernsteinTrajectory.fit(points, degree=2, window=5)
        >>> tuple(traj.coeffs.shape), tuple(traj.points().shape)
        ((5, 2, 4, 2), (9, 2, 4, 2))
    """

    def __init__(self, basis: torch.Tensor, coeffs: torch.Tensor) -> None:
        self.basis = _check_basis(basis)
        coeffs = require_float("coeffs", require_tensor("coeffs", coeffs))
        if coeffs.dim() < 1 or coeffs.shape[0] != basis.shape[1]:
            raise ValueError(
                f"coeffs must have the basis' {basis.shape[1]} coefficients first, got "
                f"{describe(coeffs)}"
            )
        self.coeffs = coeffs.detach().clone().requires_grad_(True)

    @classmethod
    def fit(cls, points: torch.Tensor, *, degree: int, window: int | None = None) -> BernsteinTrajectory:
        """Coefficients fitted to ``points`` (T, ...) by least squares; the degree is lowered
        to T-1 for a clip of fewer than ``degree + 1`` frames (its points are then exact)."""
        points = require_float("points", require_tensor("points", points))
        T = points.shape[0]
        d = min(require_positive_int("degree", degree, minimum=0), T - 1)
        basis = trajectory_basis(T, d, window, dtype=points.dtype, device=points.device)
        return cls(basis, fit_trajectory(points.detach(), basis))

    def points(self) -> torch.Tensor:
        """(T, ...) ``basis @ coeffs``, detached."""
        with torch.no_grad():
            return evaluate_trajectory(self.coeffs, self.basis)

    def pull_gradient(self, points: torch.Tensor) -> None:
        """Set ``coeffs.grad = B^T points.grad`` (the chain rule through ``p = B c``); a points
        leaf without a gradient gives zeros. Clears ``points.grad``."""
        grad = points.grad
        if grad is None:
            grad = torch.zeros_like(points)
        flat = self.basis.T @ grad.reshape(grad.shape[0], -1)
        self.coeffs.grad = flat.reshape(self.coeffs.shape).to(self.coeffs.dtype)
        points.grad = None

    def clamp_(self, lo: torch.Tensor, hi: torch.Tensor) -> None:
        """Clamp the coefficients into [lo, hi] (per coordinate): the points follow (each is a
        convex combination of coefficients)."""
        with torch.no_grad():
            self.coeffs.copy_(torch.maximum(torch.minimum(self.coeffs, hi), lo))

    def write_points(self, points: torch.Tensor) -> None:
        """Overwrite the points leaf with ``basis @ coeffs`` (in place, no gradient)."""
        with torch.no_grad():
            points.copy_(self.points())

    def refit(self, points: torch.Tensor, strokes: torch.Tensor,
              optimizer: torch.optim.Optimizer | None = None) -> None:
        """Strokes ``strokes`` (M,) int64 were moved in ``points`` (T, N, 4, 2) (re-anchoring):
        refit their coefficients, clear their Adam moments and write ``basis @ coeffs`` back."""
        with torch.no_grad():
            idx = strokes.to(self.coeffs.device)
            self.coeffs[:, idx] = fit_trajectory(points.detach()[:, idx], self.basis)
            state = {} if optimizer is None else optimizer.state.get(self.coeffs, {})
            for key in ("exp_avg", "exp_avg_sq"):
                if state.get(key) is not None:
                    state[key][:, idx] = 0
            self.write_points(points)

"""Bernstein trajectories (vecsketch.trajectory) and the sketcher's ``trajectory="bernstein"``."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from affine_atlas import AffineAtlas
from vecsketch import SketchConfig, VideoSketcher
from vecsketch.checkpoint import load_checkpoint
from vecsketch.data import synthetic_clip
from vecsketch.trajectory import (
    BernsteinTrajectory,
    bernstein_basis,
    evaluate_trajectory,
    fit_trajectory,
    trajectory_basis,
    trajectory_windows,
)


def _de_casteljau(coeffs: np.ndarray, u: float) -> np.ndarray:
    """A Bezier curve of any degree at u by repeated interpolation: an algorithm independent
    of the basis formula (no binomials, no powers)."""
    pts = [np.asarray(c, dtype=np.float64) for c in coeffs]
    while len(pts) > 1:
        pts = [(1 - u) * a + u * b for a, b in zip(pts[:-1], pts[1:], strict=True)]
    return pts[0]


@pytest.mark.parametrize("degree", [0, 1, 3, 5])
def test_basis_is_a_partition_of_unity_matching_de_casteljau(degree):
    T = 11
    B = bernstein_basis(T, degree)
    assert B.shape == (T, degree + 1) and B.dtype == torch.float64
    assert bool((B >= 0).all())
    torch.testing.assert_close(B.sum(1), torch.ones(T, dtype=torch.float64), atol=1e-14, rtol=0)
    coeffs = np.random.default_rng(degree).normal(size=(degree + 1, 2))
    want = np.stack([_de_casteljau(coeffs, t / (T - 1)) for t in range(T)])
    np.testing.assert_allclose(B.numpy() @ coeffs, want, atol=1e-12)
    assert bernstein_basis(1, degree).shape == (1, degree + 1)  # one frame: u = 0
    assert bernstein_basis(4, 2, dtype=torch.float32).dtype == torch.float32


@pytest.mark.parametrize("window", [None, 6, 9])
def test_polynomials_of_degree_at_most_d_are_reproduced_exactly(window):
    T, d = 25, 3
    B = trajectory_basis(T, d, window)
    t = torch.arange(T, dtype=torch.float64)
    # a cubic and a line of time, as (T, 2) paths: every piece of them is of degree <= 3
    paths = torch.stack([0.01 * t**3 - 0.3 * t**2 + 2 * t + 5, 40 - 1.5 * t], dim=1)
    torch.testing.assert_close(evaluate_trajectory(fit_trajectory(paths, B), B), paths,
                               atol=1e-9, rtol=0)  # fmt: skip
    torch.testing.assert_close(B.sum(1), torch.ones(T, dtype=torch.float64), atol=1e-14, rtol=0)
    assert bool((B >= 0).all())


def test_single_window_fit_equals_numpy_polyfit():
    T, d = 17, 3
    t = np.arange(T) / (T - 1)
    y = np.random.default_rng(0).normal(size=(T, 3))
    got = evaluate_trajectory(fit_trajectory(torch.from_numpy(y), bernstein_basis(T, d)),
                              bernstein_basis(T, d)).numpy()  # fmt: skip
    want = np.stack([np.polyval(np.polyfit(t, y[:, k], d), t) for k in range(3)], axis=1)
    np.testing.assert_allclose(got, want, atol=1e-10)


def test_windows_share_their_end_frame_and_the_path_is_continuous():
    assert trajectory_windows(20, 3, 8) == [(0, 7), (7, 14), (14, 19)]
    assert trajectory_windows(16, 3, 8) == [(0, 7), (7, 15)]  # (14, 15) alone is too short
    assert trajectory_windows(5, 3, None) == [(0, 4)]
    B = trajectory_basis(20, 3, 8)
    assert B.shape == (20, 3 * 3 + 1)
    # at a join frame only the shared coefficient counts: both pieces pass through it
    for join, k in ((7, 3), (14, 6)):
        assert B[join, k] == 1 and float(B[join].abs().sum()) == 1
    c = torch.randn(10, 2, dtype=torch.float64)
    p = evaluate_trajectory(c, B)
    torch.testing.assert_close(p[7], c[3]) and torch.testing.assert_close(p[14], c[6])
    with pytest.raises(ValueError, match="at least 4 frames"):
        trajectory_windows(3, 3)
    with pytest.raises(ValueError, match="window"):
        trajectory_windows(20, 3, 3)


def test_the_map_passes_gradcheck_and_the_trajectory_gradient_is_the_chain_rule():
    B = trajectory_basis(9, 2, 5)
    c = torch.randn(B.shape[1], 2, 4, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: evaluate_trajectory(x, B), (c,))
    # BernsteinTrajectory.pull_gradient = autograd through p = B c
    traj = BernsteinTrajectory(B, c.detach())
    points = traj.points().requires_grad_(True)
    weights = torch.randn_like(points)
    (points * weights).sum().backward()
    traj.pull_gradient(points)
    (evaluate_trajectory(c, B) * weights).sum().backward()
    torch.testing.assert_close(traj.coeffs.grad, c.grad)
    assert points.grad is None


def test_bad_input_names_the_argument():
    with pytest.raises(ValueError, match="degree"):
        bernstein_basis(4, -1)
    with pytest.raises(ValueError, match="points"):
        fit_trajectory(torch.zeros(5, 2, dtype=torch.float64), bernstein_basis(4, 2))
    with pytest.raises(ValueError, match="coeffs"):
        evaluate_trajectory(torch.zeros(2, 2, dtype=torch.float64), bernstein_basis(4, 2))
    with pytest.raises(ValueError, match="trajectory_window"):
        SketchConfig(trajectory="bernstein", trajectory_degree=4, trajectory_window=4)
    with pytest.raises(ValueError, match="frame_wise"):
        SketchConfig(trajectory="bernstein", frame_wise=True)
    with pytest.raises(ValueError, match="trajectory"):
        SketchConfig(trajectory="spline")


# ---------------------------------------------------------------------------------- the sketcher


@pytest.fixture(scope="module")
def clip():
    return synthetic_clip(frames=9, size=48, seed=2)


def _cfg(**kw):
    base = dict(num_strokes=6, steps=8, frames_per_step=3, progress=False, reanchor_every=3,
                reanchor_until=1.0, reanchor_fraction=0.5, checkpoint_every=2,
                trajectory="bernstein", trajectory_degree=2, trajectory_window=5)  # fmt: skip
    return SketchConfig(**{**base, **kw})


def _residual(points: torch.Tensor, degree: int, window: int) -> float:
    """How far every point's path is from the nearest piecewise polynomial (pixels)."""
    B = trajectory_basis(points.shape[0], degree, window, dtype=points.dtype)
    return float((evaluate_trajectory(fit_trajectory(points, B), B) - points).abs().max())


def test_bernstein_run_keeps_every_path_a_piecewise_polynomial(clip):
    smooth = VideoSketcher(_cfg()).fit(clip, atlas=AffineAtlas(clip))
    free = VideoSketcher(_cfg(trajectory="free")).fit(clip, atlas=AffineAtlas(clip))
    assert smooth.meta["reanchored"], "re-anchoring never ran: its refit is untested"
    assert _residual(smooth.points.double(), 2, 5) < 1e-3  # float32 points
    assert _residual(free.points.double(), 2, 5) > 0.05  # free points are not: the check can fail
    # the optimisation did move the coefficients (not only the initial fit)
    first = VideoSketcher(_cfg(steps=0)).fit(clip, atlas=AffineAtlas(clip))
    assert float((smooth.points - first.points).abs().max()) > 0.1
    assert math.isfinite(float(smooth.widths.sum()))


def test_bernstein_resume_is_exact_and_a_changed_trajectory_is_refused(clip, tmp_path):
    cfg = _cfg()
    whole = VideoSketcher(cfg).fit(clip, atlas=AffineAtlas(clip))

    def stop(info):
        if info.step == 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        VideoSketcher(cfg).fit(clip, atlas=AffineAtlas(clip), checkpoint_dir=tmp_path, callback=stop)
    state = load_checkpoint(tmp_path / "sketch.pt")
    assert tuple(state["coeffs"].shape) == (2 * 2 + 1, 6, 4, 2)
    with pytest.raises(ValueError, match=r"trajectory") as exc:
        VideoSketcher(_cfg(trajectory="free")).fit(clip, atlas=AffineAtlas(clip),
                                                   checkpoint_dir=tmp_path, resume=True)  # fmt: skip
    assert "\n" not in str(exc.value)
    resumed = VideoSketcher(cfg).fit(clip, atlas=AffineAtlas(clip), checkpoint_dir=tmp_path,
                                     resume=True)  # fmt: skip
    torch.testing.assert_close(resumed.points, whole.points, atol=0, rtol=0)
    torch.testing.assert_close(resumed.widths, whole.widths, atol=0, rtol=0)

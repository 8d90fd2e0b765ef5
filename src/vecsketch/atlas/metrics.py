"""How good is an atlas: reconstruction PSNR, alpha/mask IoU and correspondence error.

:func:`correspondence_error` measures what the sketcher relies on: that M_f gives the same atlas
point to the same physical point in every frame. For foreground pixels x of frame t it compares
their true position in frame t' (from a synthetic clip's ``foreground_affine``:
``A_t' A_t^-1 x``) with where the atlas says they are: the point y of frame t' whose M_f(y, t') is
nearest to M_f(x, t) - found by a nearest-neighbour search over the pixel centres of frame t'
and refined to sub-pixel precision by Gauss-Newton steps on M_f(y, t') = M_f(x, t).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import torch

from vecsketch._checks import describe, require_positive_int
from vecsketch.imaging import pixel_centres

if TYPE_CHECKING:  # the model imports this module (LayeredAtlas.psnr); only its type is used
    from vecsketch.atlas.model import LayeredAtlas
    from vecsketch.video import Clip

DEFAULT_PAIRS: tuple[tuple[int, int], ...] = ((0, 6), (0, 12), (0, 23), (10, 20))


def psnr(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Peak signal-to-noise ratio in dB of images in [0, 1] (any equal shapes) -> scalar."""
    if pred.shape != target.shape:
        raise ValueError(
            f"pred and target must have equal shapes, got {describe(pred)} and {describe(target)}"
        )
    mse = ((pred - target) ** 2).mean().clamp_min(1e-12)
    return -10.0 * torch.log10(mse)


def mask_iou(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Intersection over union of two bool masks of equal shape -> scalar (1 if both empty)."""
    if pred.shape != target.shape:
        raise ValueError(
            f"pred and target must have equal shapes, got {describe(pred)} and {describe(target)}"
        )
    pred, target = pred.bool(), target.bool()
    inter = (pred & target).sum().double()
    union = (pred | target).sum().double()
    return torch.where(union > 0, inter / union.clamp_min(1), torch.ones((), dtype=torch.float64))


@dataclass
class PairError:
    """Correspondence error (pixels) of one frame pair (t, t')."""

    t: int
    t2: int
    mean: float
    median: float
    p90: float
    max: float
    count: int


@dataclass
class CorrespondenceResult:
    """Per-pair errors and the pooled mean/median over all pairs' points (pixels)."""

    pairs: list[PairError]
    mean: float
    median: float
    errors: torch.Tensor  # all points' errors (pooled), float64

    def table(self) -> str:
        rows = [f"{'pair':>9} {'mean':>7} {'median':>7} {'p90':>7} {'max':>7} {'points':>7}"]
        for p in self.pairs:
            rows.append(
                f"{f'({p.t},{p.t2})':>9} {p.mean:7.3f} {p.median:7.3f} {p.p90:7.3f} "
                f"{p.max:7.2f} {p.count:7d}"
            )
        rows.append(f"{'all':>9} {self.mean:7.3f} {self.median:7.3f}")
        return "\n".join(rows)

    def to_dict(self) -> dict[str, Any]:
        return {"mean": self.mean, "median": self.median, "pairs": [asdict(p) for p in self.pairs]}


def _dilate(mask: torch.Tensor, radius: int) -> torch.Tensor:
    if radius <= 0:
        return mask
    k = 2 * radius + 1
    m = torch.nn.functional.max_pool2d(mask[None, None].float(), k, stride=1, padding=radius)
    return m[0, 0] > 0


def _affine3(a: torch.Tensor) -> torch.Tensor:
    out = torch.eye(3, dtype=torch.float64)
    out[:2] = a.to("cpu", torch.float64)
    return out


@torch.no_grad()
def _nearest(uv_q: torch.Tensor, uv_c: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
    idx = []
    for q in uv_q.split(chunk):
        idx.append(torch.cdist(q, uv_c).argmin(dim=1))
    return torch.cat(idx)


def _refine(
    atlas: LayeredAtlas, y: torch.Tensor, t2: int, uv_q: torch.Tensor, iters: int
) -> torch.Tensor:
    """Gauss-Newton on M_f(y, t2) = uv_q, steps clamped to 1 px, best iterate kept."""
    best = y.clone()
    with torch.no_grad():
        best_r = (atlas.map_foreground(best, t2) - uv_q).norm(dim=1)
    hi = torch.tensor([atlas.width, atlas.height], dtype=y.dtype, device=y.device)
    for _ in range(iters):
        yy = y.detach().requires_grad_(True)
        uv = atlas.map_foreground(yy, t2)
        r = (uv - uv_q).detach()
        gu = torch.autograd.grad(uv[:, 0].sum(), yy, retain_graph=True)[0]
        gv = torch.autograd.grad(uv[:, 1].sum(), yy)[0]
        jac = torch.stack((gu, gv), dim=1)  # (N, 2, 2): d(u, v) / d(x, y)
        det = jac[:, 0, 0] * jac[:, 1, 1] - jac[:, 0, 1] * jac[:, 1, 0]
        ok = det.abs() > 1e-12
        inv = torch.stack(
            (
                torch.stack((jac[:, 1, 1], -jac[:, 0, 1]), -1),
                torch.stack((-jac[:, 1, 0], jac[:, 0, 0]), -1),
            ),
            1,
        )
        inv = inv / torch.where(ok, det, torch.ones_like(det))[:, None, None]
        step = -(inv @ r[:, :, None])[:, :, 0]
        step = torch.where(ok[:, None], step, torch.zeros_like(step))
        n = step.norm(dim=1, keepdim=True)
        step = step * torch.clamp(1.0 / n.clamp_min(1e-12), max=1.0)
        y = torch.minimum(torch.maximum(y + step, torch.zeros_like(hi)), hi).detach()
        with torch.no_grad():
            res = (atlas.map_foreground(y, t2) - uv_q).norm(dim=1)
        better = res < best_r
        best = torch.where(better[:, None], y, best)
        best_r = torch.where(better, res, best_r)
    return best


def correspondence_error(
    atlas: LayeredAtlas,
    clip: Clip,
    pairs: Sequence[tuple[int, int]] = DEFAULT_PAIRS,
    *,
    max_points: int | None = None,
    search: str = "mask",
    refine: bool = True,
    refine_iters: int = 5,
    seed: int = 0,
) -> CorrespondenceResult:
    """Correspondence error of the foreground mapping M_f against ground-truth motion.

    Args:
        atlas: a :class:`~vecsketch.atlas.LayeredAtlas` trained on ``clip``.
        clip: a clip with ``masks`` and ``foreground_affine`` (e.g. :func:`synthetic_clip`).
        pairs: frame pairs (t, t'); each foreground pixel centre x of frame t (``clip.masks``)
            whose true position ``A_t' A_t^-1 x`` lies inside frame t' is a query point.
        max_points: at most this many query points per pair (a seeded random subset).
        search: where in frame t' to look: ``"mask"`` (the true mask of t' dilated by 2 px),
            ``"alpha"`` (the atlas' own alpha > 0.5, dilated by 2 px) or ``"all"`` pixels.
        refine: refine the nearest pixel centre by Gauss-Newton steps on M_f (sub-pixel).
        refine_iters: Gauss-Newton iterations.
        seed: seed of the subset drawn for ``max_points``.

    Returns:
        a :class:`CorrespondenceResult`: per pair mean/median/p90/max error in pixels and the
        number of points, and the pooled mean and median.
    """
    if clip.foreground_affine is None or clip.masks is None:
        raise ValueError(
            "correspondence_error needs ground-truth motion: a clip with masks and "
            "foreground_affine (e.g. vecsketch.data.synthetic_clip)"
        )
    atlas._check_clip(clip)
    if search not in ("mask", "alpha", "all"):
        raise ValueError(f"search must be 'mask', 'alpha' or 'all', got {search!r}")
    if max_points is not None:
        max_points = require_positive_int("max_points", max_points)
    pairs = [tuple(int(v) for v in p) for p in pairs]  # type: ignore[misc]  # length checked below
    for p in pairs:
        if len(p) != 2 or not all(0 <= v < len(clip) for v in p):
            raise ValueError(
                f"pairs must be (t, t') frame indices in [0, {len(clip) - 1}], got {p}"
            )

    p0 = next(atlas.parameters())
    dtype, device = p0.dtype, p0.device
    h, w = clip.height, clip.width
    centres = pixel_centres(h, w, dtype=dtype, device=device)  # (H, W, 2)
    gen = torch.Generator().manual_seed(seed)
    results: list[PairError] = []
    pooled: list[torch.Tensor] = []
    for t, t2 in pairs:
        q = centres[clip.masks[t, 0]]  # (N, 2)
        m = _affine3(clip.foreground_affine[t2]) @ torch.linalg.inv(
            _affine3(clip.foreground_affine[t])
        )
        qh = torch.cat((q.to("cpu", torch.float64), torch.ones(len(q), 1, dtype=torch.float64)), 1)
        truth = (qh @ m.t())[:, :2]
        inside = (truth[:, 0] >= 0) & (truth[:, 0] <= w) & (truth[:, 1] >= 0) & (truth[:, 1] <= h)
        q, truth = q[inside.to(device)], truth[inside]
        if max_points is not None and len(q) > max_points:
            sel = torch.randperm(len(q), generator=gen)[:max_points]
            q, truth = q[sel.to(device)], truth[sel]
        if len(q) == 0:
            results.append(PairError(t, t2, math.nan, math.nan, math.nan, math.nan, 0))
            continue
        if search == "mask":
            region = _dilate(clip.masks[t2, 0], 2)
        elif search == "alpha":
            region = _dilate(atlas.alpha(t2)[0] > 0.5, 2)
        else:
            region = torch.ones(h, w, dtype=torch.bool, device=device)
        cand = centres[region]
        with torch.no_grad():
            uv_q = atlas.map_foreground(q, t)
            uv_c = atlas.map_foreground(cand, t2)
        y = cand[_nearest(uv_q, uv_c)]
        if refine:
            y = _refine(atlas, y, t2, uv_q, refine_iters)
        err = (y.to("cpu", torch.float64) - truth).norm(dim=1)
        pooled.append(err)
        results.append(
            PairError(
                t,
                t2,
                float(err.mean()),
                float(err.median()),
                float(torch.quantile(err, 0.9)),
                float(err.max()),
                int(len(err)),
            )
        )
    allerr = torch.cat(pooled) if pooled else torch.zeros(0, dtype=torch.float64)
    return CorrespondenceResult(
        pairs=results,
        mean=float(allerr.mean()) if len(allerr) else math.nan,
        median=float(allerr.median()) if len(allerr) else math.nan,
        errors=allerr,
    )

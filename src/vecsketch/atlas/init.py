"""Initialising the per-frame affine part of the "grid" mappings from the video.

Gradient descent from the identity finds the moving solution slowly: the atlas colours adapt
faster than the mappings, and motion has to travel frame by frame through the flow term. So
before training, the affine part of M_f (and M_b) is estimated from the clip:

1. for each consecutive pair an affine map F_t (frame t pixels -> frame t+1 pixels) is fitted to
   the consistent flow vectors inside the (eroded) masks (outside the dilated masks for M_b) by
   iteratively reweighted least squares;
2. the maps are chained to the reference (middle) frame r: G_t: frame t -> frame r;
3. chained flow drifts (DIS smooths the flow near the object's edge and under-estimates rotation
   by tens of percent over a clip), so each G_t is then refined by direct image registration of
   frame t to frame r (OpenCV's ECC, masked, affine), starting from the already refined
   neighbour composed with F; a registration that fails or jumps far is not used;
4. the mapping of frame t becomes the scaled identity of frame r composed with G_t:

    M(x, t) = s n(G_t(x)),  n(x) = (2 x - (W, H)) / L   (see :mod:`vecsketch.atlas.coords`).

The reference frame keeps exactly the scaled identity. Pairs with too few usable vectors get the
identity.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from vecsketch._opencv import require_cv2
from vecsketch.atlas.coords import Normalizer
from vecsketch.imaging import luma, pixel_centres

if TYPE_CHECKING:  # annotations only
    from vecsketch.flow import FlowField

MIN_POINTS = 50


def _erode(mask: torch.Tensor, r: int) -> torch.Tensor:
    if r <= 0:
        return mask
    m = torch.nn.functional.max_pool2d((~mask)[None].float(), 2 * r + 1, 1, r)[0]
    return m == 0


def _dilate(mask: torch.Tensor, r: int) -> torch.Tensor:
    if r <= 0:
        return mask
    return torch.nn.functional.max_pool2d(mask[None].float(), 2 * r + 1, 1, r)[0] > 0


def fit_affine(
    src: torch.Tensor, dst: torch.Tensor, iters: int = 4, scale: float = 1.0
) -> torch.Tensor:
    """Robust affine fit dst ~ F [src; 1]: src, dst (N, 2) float64 -> F (3, 3) (last row 0 0 1).

    Iteratively reweighted least squares with Cauchy weights of scale ``scale`` pixels, so
    vectors from other motions (the other layer, flow errors) lose their say.
    """
    x = torch.cat((src, torch.ones(len(src), 1, dtype=src.dtype)), 1)
    w = torch.ones(len(src), dtype=src.dtype)
    f = torch.eye(3, dtype=src.dtype)
    for _ in range(iters):
        xw = x * w[:, None]
        a = xw.t() @ x + 1e-9 * torch.eye(3, dtype=src.dtype)
        sol = torch.linalg.solve(a, xw.t() @ dst)  # (3, 2)
        f[:2] = sol.t()
        r = ((x @ sol) - dst).norm(dim=1)
        w = 1.0 / (1.0 + (r / scale) ** 2)
    return f


def chain_to_reference(pair_maps: list[torch.Tensor], reference: int) -> list[torch.Tensor]:
    """Pair maps F_t (frame t -> t+1, (3, 3)) -> G_t (frame t -> reference frame) for every t."""
    n = len(pair_maps) + 1
    g = [torch.eye(3, dtype=torch.float64) for _ in range(n)]
    for t in range(reference + 1, n):
        g[t] = g[t - 1] @ torch.linalg.inv(pair_maps[t - 1])
    for t in range(reference - 1, -1, -1):
        g[t] = g[t + 1] @ pair_maps[t]
    return g


def _gray(frame: torch.Tensor):
    """(3, H, W) float in [0, 1] -> (H, W) float32 numpy luma (:func:`vecsketch.imaging.luma`)."""
    return luma(frame.detach().to("cpu", torch.float32)[None])[0, 0].numpy()


# OpenCV puts pixel (i, j)'s centre at (j, i); vecsketch at (j + 0.5, i + 0.5).
_CV_TO_PX = torch.tensor([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1.0]], dtype=torch.float64)


def register_ecc(
    template: torch.Tensor,
    image: torch.Tensor,
    mask: torch.Tensor,
    init: torch.Tensor,
    *,
    iters: int = 200,
    blur: int = 5,
) -> torch.Tensor | None:
    """Affine G with image(G x) ~ template(x) for x in ``mask`` (ECC), or None if it fails.

    template, image: (3, H, W) frames in [0, 1]; mask: (H, W) bool on the template; init and the
    result: (3, 3) float64 in vecsketch pixel coordinates.
    """
    import numpy as np

    cv2 = require_cv2("affine initialisation")
    if int(mask.sum()) < MIN_POINTS:
        return None
    w_cv = (torch.linalg.inv(_CV_TO_PX) @ init @ _CV_TO_PX)[:2].numpy().astype(np.float32)
    m8 = mask.cpu().numpy().astype(np.uint8) * 255
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, iters, 1e-6)
    try:
        _, w_cv = cv2.findTransformECC(
            _gray(template), _gray(image), w_cv, cv2.MOTION_AFFINE, crit, m8, blur
        )
    except cv2.error:
        return None
    if not np.all(np.isfinite(w_cv)):
        return None
    g = torch.eye(3, dtype=torch.float64)
    g[:2] = torch.from_numpy(w_cv.astype(np.float64))
    return _CV_TO_PX @ g @ torch.linalg.inv(_CV_TO_PX)


def _max_shift(a: torch.Tensor, b: torch.Tensor, pts: torch.Tensor) -> float:
    """Largest distance between a(p) and b(p) over points (N, 2)."""
    ph = torch.cat((pts, torch.ones(len(pts), 1, dtype=pts.dtype)), 1)
    return float(((ph @ a.t()) - (ph @ b.t()))[:, :2].norm(dim=1).max())


def _refine_chain(
    frames, masks, maps, g, ref: int, layer: str, progress: bool = False
) -> list[torch.Tensor]:
    """Step 3 of the module doc: register every frame directly to the reference frame."""
    from tqdm.auto import tqdm

    t_count, _, h, w = frames.shape
    corners = torch.tensor([[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]], dtype=torch.float64)
    out = list(g)
    order = [(t, t + 1) for t in range(ref - 1, -1, -1)] + [
        (t, t - 1) for t in range(ref + 1, t_count)
    ]
    # One registration per frame: the slow part of the initialisation (seconds on 50 frames).
    bar = tqdm(order, desc=f"atlas init ({layer})", unit="frame", leave=False,
               disable=not progress)  # fmt: skip
    for t, nb in bar:
        # start from the (refined) neighbour composed with the flow's pair map
        init = out[nb] @ (maps[t] if nb == t + 1 else torch.linalg.inv(maps[nb]))
        if masks is not None:
            m = masks[t, 0].cpu()
            region = _erode(m, 1) if layer == "foreground" else ~_dilate(m, 3)
        else:
            region = torch.ones(h, w, dtype=torch.bool)
        if layer == "background" and masks is not None:
            # drop template pixels that land on the foreground of the reference frame
            xy = pixel_centres(h, w, dtype=torch.float64)
            p = torch.cat((xy, torch.ones(h, w, 1, dtype=torch.float64)), -1) @ init.t()
            j = p[..., 0].floor().long().clamp(0, w - 1)
            i = p[..., 1].floor().long().clamp(0, h - 1)
            region = region & ~_dilate(masks[ref, 0].cpu(), 3)[i, j]
        g_ref = register_ecc(frames[t], frames[ref], region, init)
        if g_ref is None or _max_shift(g_ref, init, corners) > 0.25 * max(h, w):
            out[t] = init  # keep the flow's estimate where registration fails or jumps
        else:
            out[t] = g_ref
    return out


def affine_from_flow(
    flow: FlowField,
    masks: torch.Tensor | None,
    norm: Normalizer,
    *,
    layer: str,
    reference: int | None = None,
    frames: torch.Tensor | None = None,
    progress: bool = False,
) -> torch.Tensor | None:
    """Per-frame affine (T, 2, 3) float64 for the ``"foreground"`` or ``"background"`` mapping.

    Args:
        flow: a :class:`~vecsketch.flow.FlowField` of the T-frame clip.
        masks: (T, 1, H, W) bool or None (then the foreground cannot be initialised: None is
            returned, and the background uses every consistent vector).
        norm: the atlas' :class:`Normalizer`.
        layer: which mapping.
        reference: the frame that keeps the identity (default: the middle frame).
        frames: (T, 3, H, W) frames in [0, 1]: when given, each frame is also registered
            directly to the reference frame (step 3 of the module doc).
        progress: show a tqdm bar (stderr) over those registrations.

    Returns:
        (T, 2, 3) in normalised coordinates (what ``AtlasMapping.affine`` holds), or None.
    """
    t_count = norm.num_frames
    if layer == "foreground" and masks is None:
        return None
    ref = t_count // 2 if reference is None else int(reference)
    h, w = norm.height, norm.width
    grid = pixel_centres(h, w, dtype=torch.float64)
    maps = []
    for t in range(t_count - 1):
        ok = flow.forward_mask[t, 0].cpu()
        if masks is not None:
            m = masks[t, 0].cpu()
            ok = ok & (_erode(m, 2) if layer == "foreground" else ~_dilate(m, 3))
        src = grid[ok]
        if len(src) < MIN_POINTS:
            maps.append(torch.eye(3, dtype=torch.float64))
            continue
        dst = src + flow.forward[t].cpu().permute(1, 2, 0).to(torch.float64)[ok]
        maps.append(fit_affine(src, dst))
    g = chain_to_reference(maps, ref)
    if frames is not None and t_count > 1:
        g = _refine_chain(frames, masks, maps, g, ref, layer, progress)
    # n: pixels -> normalised, as a 3x3 matrix; affine_t = s * n G_t n^-1.
    L = norm.long_side
    n_mat = torch.tensor(
        [[2.0 / L, 0, -w / L], [0, 2.0 / L, -h / L], [0, 0, 1]], dtype=torch.float64
    )
    n_inv = torch.linalg.inv(n_mat)
    out = torch.stack([(norm.uv_scale * (n_mat @ gt @ n_inv))[:2] for gt in g])
    return out

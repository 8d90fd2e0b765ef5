"""Where the object and its contours are: contour maps, silhouettes, regions, distances to them.

The one home of these maps, which several stages read: the initialisation places strokes on
contours (:func:`vecsketch.init.contour_strokes`), re-anchoring and visibility measure how far a
stroke is from the nearest contour (:func:`distance_to_region` of a :func:`contour_map`), and the
losses keep the ink on the object (:class:`vecsketch.losses.ObjectRegionLoss`) or compare the
sketch with the contours (:class:`vecsketch.losses.EdgeStructureLoss`).

- :func:`contour_map`: thin contours of images, as a person would draw them (Canny with
  per-image thresholds, plus the masks' silhouette).
- :func:`hed_maps`: the same kind of map from HED (:mod:`vecsketch.edges`): its 1-px contours
  plus the silhouette, and its soft map, from one forward pass
  (``SketchConfig(contour_target="hed")``).
- :func:`silhouette`: the outline of bool masks.
- :func:`texture_contours_in_frames`: contours drawn once on a texture (an atlas's foreground)
  carried into every frame through per-pixel texture coordinates, plus the silhouettes
  (:func:`vecsketch.atlas.atlas_contour_maps` does it for a trained atlas).
- :func:`distance_to_region`: Euclidean distance in pixels to a region (0 on it).
- :func:`region_from_alpha`: the object's region from a foreground alpha;
  :func:`object_region`: a clip's region, from its masks or else its atlas.

Maps are ``(T, 1, H, W)``; pixel (i, j) has its centre at (x, y) = (j + 0.5, i + 0.5), distances
are in pixels. :mod:`vecsketch.losses` re-exports ``distance_to_region`` and
``region_from_alpha``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F

from vecsketch._checks import describe, require_float, require_shape, require_tensor
from vecsketch._opencv import require_cv2
from vecsketch.imaging import gaussian_blur, luma

if TYPE_CHECKING:  # annotations only: no import of the atlas at run time
    import os

    from vecsketch.atlas import LayeredAtlas
    from vecsketch.edges import HED

#: What a run's contour maps are made of (``SketchConfig.contour_target``): Canny's
#: (:func:`contour_map`), HED's (:func:`hed_maps`), or HED's with the edge loss on its soft map.
CONTOUR_TARGETS = ("contours", "hed", "hed_soft")

__all__ = [
    "CONTOUR_TARGETS",
    "contour_map",
    "hed_maps",
    "distance_to_region",
    "object_region",
    "region_from_alpha",
    "silhouette",
    "texture_contours_in_frames",
]


def silhouette(masks: torch.Tensor) -> torch.Tensor:
    """The outline of bool masks (B, 1, H, W): mask pixels with a 4-neighbour outside the mask
    (the frame's border does not count as outside). Returns (B, 1, H, W) bool."""
    require_tensor("masks", masks)
    if masks.dim() != 4 or masks.shape[1] != 1:
        raise ValueError(f"masks must have shape (B, 1, H, W), got {tuple(masks.shape)}")
    m = masks.bool()
    p = F.pad(m.to(torch.uint8), (1, 1, 1, 1), mode="replicate").bool()
    inner = p[..., 1:-1, :-2] & p[..., 1:-1, 2:] & p[..., :-2, 1:-1] & p[..., 2:, 1:-1]
    return m & ~inner


def contour_map(
    images: torch.Tensor,
    masks: torch.Tensor | None = None,
    *,
    sigma: float = 1.0,
    quantile: float = 0.8,
    low_ratio: float = 0.4,
) -> torch.Tensor:
    """Thin contours of images, as a person would draw them: 1 on a contour, 0 elsewhere.

    Canny edges (OpenCV) of the blurred luma with thresholds chosen per image, so that faint
    objects (a white dog on white paper) get their contours as well as contrasty ones: the high
    threshold is the ``quantile`` of the Sobel gradient magnitude over the pixels that have any
    gradient (inside the masks, when given), the low one ``low_ratio`` times it. With masks the
    silhouette (:func:`silhouette`) is added, and edges are kept only on the masks grown by two
    pixels.

    Args:
        images: (B, 3, H, W) or (B, 1, H, W) in [0, 1].
        masks: (B, 1, H, W) bool object masks, or None.
        sigma: Gaussian blur before the edge detector, pixels.
        quantile: in (0, 1): the share of gradient pixels below the high threshold.
        low_ratio: in (0, 1]: low threshold / high threshold (hysteresis).
    Returns:
        (B, 1, H, W) in {0, 1}, the images' dtype and device (no gradient).
    """
    cv2 = require_cv2("contour maps")

    x = require_float("images", require_tensor("images", images))
    require_shape("images", x, (None, None, None, None), "(B, C, H, W)")
    if not (0.0 < quantile < 1.0):
        raise ValueError(f"quantile must be in (0, 1), got {quantile!r}")
    if not (0.0 < low_ratio <= 1.0):
        raise ValueError(f"low_ratio must be in (0, 1], got {low_ratio!r}")
    b, _, h, w = x.shape
    if masks is not None:
        require_tensor("masks", masks)
        if tuple(masks.shape) != (b, 1, h, w):
            raise ValueError(f"masks must have shape {(b, 1, h, w)}, got {tuple(masks.shape)}")
        masks = masks.bool()
    with torch.no_grad():
        grey = gaussian_blur(luma(x.detach().to(torch.float64)), sigma) if sigma > 0 else luma(x)
        u8 = (grey[:, 0].clamp(0, 1) * 255.0 + 0.5).floor().to(torch.uint8).cpu().numpy()
        region = None
        if masks is not None:
            grown = F.max_pool2d(masks.to(torch.float32), 5, stride=1, padding=2) > 0
            region = grown[:, 0].cpu().numpy()
        out = np.zeros((b, h, w), dtype=bool)
        for i in range(b):
            g = u8[i]
            gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
            gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
            mag = np.hypot(gx, gy)
            sel = mag > 4.0  # more than about one grey level per pixel: any gradient at all
            if region is not None:
                sel &= region[i]
            if not sel.any():
                continue
            # below the strongest edge: on clean step edges every edge pixel has the maximum
            high = max(min(float(np.quantile(mag[sel], quantile)), 0.75 * float(mag.max())), 8.0)
            edges = cv2.Canny(g, low_ratio * high, high, L2gradient=True) > 0
            out[i] = edges if region is None else edges & region[i]
        result = torch.from_numpy(out)[:, None].to(x.device)
        if masks is not None:
            result |= silhouette(masks)
    return result.to(x.dtype)


def _near_object(masks: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W) bool: the masks grown by two pixels (where contour maps keep edges)."""
    return F.max_pool2d(masks.to(torch.float32), 5, stride=1, padding=2) > 0


def hed_maps(
    images: torch.Tensor,
    masks: torch.Tensor | None = None,
    *,
    threshold: float = 0.5,
    model: HED | None = None,
    path: str | os.PathLike | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """HED's contour map and soft edge map of images, from one forward pass.

    The contours are HED's 1-px ridges (:func:`vecsketch.edges.hed_contours`: non-maximum
    suppression across the edge, then ``>= threshold``); with masks, as :func:`contour_map`,
    they are kept on the masks grown by two pixels and the silhouette is added, and the soft
    map is zeroed outside that region. About 0.5 s per 224x224 frame on one core: compute it
    once per clip (:meth:`vecsketch.init.Contours.of` does, for every consumer of a run).

    Args:
        images: (B, 3, H, W) RGB in [0, 1], float32/float64.
        masks: (B, 1, H, W) bool object masks, or None.
        threshold: minimum edge probability of a contour pixel.
        model, path: the :class:`~vecsketch.edges.HED` (on the images' device and dtype) or
            its weights file (:func:`vecsketch.edges.load_hed`; a missing file raises one line
            naming the install command).
    Returns:
        ``(contours, soft)``: (B, 1, H, W) each, the images' dtype and device; contours in
        {0, 1}, soft in [0, 1]; no gradient.
    """
    # vecsketch.edges holds the network (torch.nn, h5py on load): imported when HED is asked for.
    from vecsketch import edges

    x = require_float("images", require_tensor("images", images))
    if x.dim() != 4 or x.shape[1] != 3:
        raise ValueError(f"images must have shape (B, 3, H, W) RGB, got {describe(x)}")
    if masks is not None:
        require_tensor("masks", masks)
        if tuple(masks.shape) != (x.shape[0], 1, *x.shape[2:]):
            raise ValueError(
                f"masks must have shape {(x.shape[0], 1, *x.shape[2:])}, got {tuple(masks.shape)}"
            )
        masks = masks.bool()
    soft = edges.hed_edges(x.detach(), model=model, path=path).to(x.dtype)
    ridges = edges.edge_nms(soft, threshold)
    if masks is not None:
        near = _near_object(masks).to(x.device)
        ridges = (ridges & near) | silhouette(masks)
        soft = soft * near.to(soft.dtype)
    return ridges.to(x.dtype), soft


def distance_to_region(masks: torch.Tensor) -> torch.Tensor:
    """Euclidean distance in pixels from every pixel centre to the nearest region pixel.

    Args:
        masks: (T, 1, H, W) or (T, H, W) bool (or 0/1) region masks.
    Returns:
        (T, 1, H, W) float32 on the masks' device: 0 on the region, elsewhere the distance from
        the pixel centre to the region's nearest pixel edge (centre-to-centre distance minus half
        a pixel); frames with an empty region get 0 everywhere (nothing to pull towards).
    """
    # Imported here: scipy.ndimage costs a noticeable part of a second and only this needs it.
    from scipy.ndimage import distance_transform_edt

    require_tensor("masks", masks)
    if masks.dim() == 3:
        masks = masks[:, None]
    if masks.dim() != 4 or masks.shape[1] != 1:
        raise ValueError(f"masks must have shape (T, 1, H, W) or (T, H, W), got {describe(masks)}")
    m = masks.detach().cpu().numpy() > 0.5
    out = np.zeros(m.shape, dtype=np.float32)
    for t in range(m.shape[0]):
        if m[t, 0].any():
            # The transform measures centre to centre; the region ends half a pixel before the
            # nearest region pixel's centre (exact along the axes).
            out[t, 0] = np.maximum(distance_transform_edt(~m[t, 0]) - 0.5, 0.0)
    return torch.from_numpy(out).to(masks.device)


def region_from_alpha(alpha: torch.Tensor, threshold: float = 0.5) -> torch.Tensor:
    """(T, 1, H, W) foreground alpha (e.g. stacked ``LayeredAtlas.alpha(t)``) -> bool region."""
    require_tensor("alpha", alpha)
    if not 0.0 < threshold < 1.0:
        raise ValueError(f"threshold must be in (0, 1), got {threshold!r}")
    return alpha > threshold


def object_region(
    masks: torch.Tensor | None, atlas: LayeredAtlas | None = None, num_frames: int | None = None
) -> torch.Tensor | None:
    """The object's region of a clip: its ``masks`` (T, 1, H, W) bool when it has them, else
    the atlas's alpha > 0.5 in each of ``num_frames`` frames (:func:`region_from_alpha` of
    ``atlas.alpha(t)`` stacked to (T, 1, H, W)), else None (no region known).

    Example:
        >>> import torch
        >>> from vecsketch.contours import object_region
        >>> masks = torch.zeros(2, 1, 8, 8, dtype=torch.bool)
        >>> object_region(masks) is masks, object_region(None) is None
        (True, True)
    """
    if masks is not None:
        return masks
    if atlas is None or not hasattr(atlas, "alpha") or num_frames is None:
        return None
    alpha = torch.stack([atlas.alpha(t) for t in range(num_frames)])
    return region_from_alpha(alpha)


def texture_contours_in_frames(
    texture_contours: torch.Tensor,
    uv: torch.Tensor,
    masks: torch.Tensor | None = None,
    *,
    max_spread: int = 3,
) -> torch.Tensor:
    """Contours drawn once on a texture, seen in every frame: pixel x of frame t is a contour
    where its texture coordinates ``uv[t, x]`` land on a contour texel.

    The texture map is read bilinearly (>= 0.5 where a pixel spans a texel or less); where a
    pixel spans more texels (from the differences of ``uv`` between neighbouring pixels: the
    object shrank) the threshold is lowered and the lines spread over up to ``max_spread``
    texels each side, so that they stay unbroken and about one pixel wide. With ``masks``, contours are kept on the masks grown by two pixels and the
    silhouette (:func:`silhouette`) is added, as :func:`contour_map` does. The result is
    consistent in time by construction: a contour moves exactly as the texture coordinates do.

    Args:
        texture_contours: (1, 1, R, R) or (R, R) in [0, 1] over [-1, 1]^2 (row = v, texel
            (i, j) centred at (u, v) = ((j + 0.5) 2 / R - 1, (i + 0.5) 2 / R - 1)).
        uv: (T, H, W, 2) texture coordinates of every pixel centre of every frame.
        masks: (T, 1, H, W) bool object masks, or None.
        max_spread: the widest spread of a contour texel, texels each side (>= 0).
    Returns:
        (T, 1, H, W) in {0, 1}, uv's dtype and device.

    Example:
        >>> import torch
        >>> from vecsketch.contours import texture_contours_in_frames
        >>> tex = torch.zeros(8, 8); tex[:, 2] = 1                    # a vertical line at u = -0.375
        >>> from vecsketch.imaging import pixel_centres
        >>> xy = pixel_centres(8, 8, dtype=torch.float32)           # (8, 8, 2)
        >>> uv = torch.stack([xy * 0.25 - 1, (xy + torch.tensor([1.0, 0.0])) * 0.25 - 1])
        >>> maps = texture_contours_in_frames(tex, uv)               # frame 1: shifted by 1 px
        >>> maps[0, 0, 0].tolist(), maps[1, 0, 0].tolist()
        ([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    """
    tex = require_float("texture_contours", require_tensor("texture_contours", texture_contours))
    if tex.dim() == 2:
        tex = tex[None, None]
    require_shape("texture_contours", tex, (1, 1, None, None), "(1, 1, R, R) or (R, R)")
    uv = require_float("uv", require_tensor("uv", uv))
    require_shape("uv", uv, (None, None, None, 2), "(T, H, W, 2)")
    if isinstance(max_spread, bool) or not isinstance(max_spread, int) or max_spread < 0:
        raise ValueError(f"max_spread must be an int >= 0, got {describe(max_spread)}")
    t_count, h, w, _ = uv.shape
    if masks is not None:
        require_shape("masks", require_tensor("masks", masks), (t_count, 1, h, w), str((t_count, 1, h, w)))
    with torch.no_grad():
        tex = (tex.detach() > 0.5).to(uv.dtype).to(uv.device)
        texel = 2.0 / tex.shape[-1]
        # the texels one pixel spans, across either axis of the frame
        dx = (uv[:, :, 1:] - uv[:, :, :-1]).norm(dim=-1)
        dy = (uv[:, 1:] - uv[:, :-1]).norm(dim=-1)
        dx = torch.cat([dx, dx[:, :, -1:]], 2)
        dy = torch.cat([dy, dy[:, -1:]], 1)
        # A pixel spanning rho texels reads a 1-texel line at an offset of up to rho / 2 texels
        # from its centre: bilinearly, 1 - rho / 2 or more. Lower the threshold to that (not
        # below 0.25) and beyond, spread the line by r texels each side (value >= 1 - (rho / 2
        # - r)): an unbroken line of about one pixel at any scale. (A footprint of one texel,
        # give or take rounding, needs neither.)
        rho = torch.maximum(dx, dy) / texel
        spread = (rho * 0.5 - 0.75 - 1e-6).ceil().clamp(0, max_spread).long()
        level_of = (1.0 - (rho * 0.5 - spread)).clamp(0.25, 0.5)
        grid = uv.detach()
        out = torch.zeros(t_count, h, w, dtype=torch.bool, device=uv.device)
        for r in spread.unique().tolist():
            level = F.max_pool2d(tex, 2 * r + 1, stride=1, padding=r) if r else tex
            value = F.grid_sample(level.expand(t_count, -1, -1, -1), grid, mode="bilinear",
                                  padding_mode="zeros", align_corners=False)[:, 0]  # fmt: skip
            out |= (value >= level_of - 1e-6) & (spread == r)
        out = out[:, None]
        if masks is not None:
            m = masks.bool().to(uv.device)
            grown = F.max_pool2d(m.to(torch.float32), 5, stride=1, padding=2) > 0
            out = (out & grown) | silhouette(m)
    return out.to(uv.dtype)

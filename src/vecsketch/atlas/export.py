"""Pictures and videos of a trained atlas: what people look at.

:func:`export_atlas` writes into ``out_dir``:

- ``reconstruction.mp4``: the reconstructed clip; ``comparison.mp4``: input | reconstruction
  (when the clip is given);
- ``alpha.mp4``: the foreground alpha as grey levels (the videos are H.264 with the ``video``
  extra, like the sketch's: :func:`vecsketch.export.write_mp4`);
- ``atlas_foreground.png`` / ``atlas_background.png``: the atlas textures over [-1, 1]^2, and
  ``atlas_foreground_used.png``: the foreground texture where some foreground pixel of the clip
  lands (alpha > 0.5), checkerboard elsewhere;
- ``frame_XXXX_reconstruction.png`` / ``frame_XXXX_alpha.png`` for a few frames;
- ``psnr.json``: per-frame PSNR (and mask IoU) when the clip is given.

Every file is written atomically (:mod:`vecsketch.atomic`): an interrupted export leaves the
previous version of each file, never a shortened one.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from vecsketch.atomic import write_text_atomic
from vecsketch.imaging import pixel_centres
from vecsketch.video import Clip, write_image

if TYPE_CHECKING:  # the model imports this module (LayeredAtlas.export); only its type is used
    from vecsketch.atlas.model import LayeredAtlas


@torch.no_grad()
def atlas_texture(
    atlas: LayeredAtlas, layer: str = "foreground", resolution: int = 512
) -> torch.Tensor:
    """The atlas texture of ``layer`` rendered over [-1, 1]^2: (3, R, R) in [0, 1], row = v."""
    p = next(atlas.parameters())
    c = (torch.arange(resolution, dtype=p.dtype, device=p.device) + 0.5) * (2.0 / resolution) - 1
    v, u = torch.meshgrid(c, c, indexing="ij")
    uv = torch.stack((u, v), -1).reshape(-1, 2)
    rgb = torch.cat([atlas.atlas_color(ch, layer) for ch in uv.split(65536)])
    return rgb.t().reshape(3, resolution, resolution).clamp(0, 1)


@torch.no_grad()
def atlas_coverage(
    atlas: LayeredAtlas, resolution: int = 512, threshold: float = 0.5
) -> torch.Tensor:
    """Where foreground pixels (alpha > threshold) land in the foreground atlas: (1, R, R) bool."""
    p = next(atlas.parameters())
    cover = torch.zeros(resolution * resolution, dtype=torch.bool, device=p.device)
    xy = pixel_centres(atlas.height, atlas.width, dtype=p.dtype, device=p.device).reshape(-1, 2)
    for t in range(atlas.num_frames):
        fg = atlas.alpha(t).reshape(-1) > threshold
        if not fg.any():
            continue
        uv = atlas.map_foreground(xy[fg], t)
        ij = ((uv + 1) * (resolution / 2)).floor().long().clamp(0, resolution - 1)
        cover[ij[:, 1] * resolution + ij[:, 0]] = True
    # Close the one-texel gaps left between splatted pixels.
    c = cover.view(1, 1, resolution, resolution).float()
    c = torch.nn.functional.max_pool2d(c, 3, 1, 1)
    return c[0] > 0


@torch.no_grad()
def atlas_contour_maps(
    atlas: LayeredAtlas,
    masks: torch.Tensor | None = None,
    *,
    resolution: int | None = None,
) -> torch.Tensor:
    """Contour maps of every frame that agree over time by construction: the contours of the
    foreground texture, taken once, mapped into each frame through the atlas, plus each frame's
    silhouette (:func:`~vecsketch.contours.texture_contours_in_frames`).

    The texture (:func:`atlas_texture`) gets :func:`~vecsketch.contours.contour_map` within the
    texels some foreground pixel of the clip lands on (:func:`atlas_coverage`; the outline of
    that region is not a contour); pixel x of frame t is on a contour where ``M_f(x, t)`` lands
    on one.

    Args:
        atlas: a trained :class:`~vecsketch.atlas.LayeredAtlas` (anything with
            ``map_foreground``, ``atlas_color``, ``alpha``, ``height``, ``width``,
            ``num_frames``).
        masks: (T, 1, H, W) bool object masks (the silhouettes, and where contours are kept);
            None: the atlas's alpha > 0.5.
        resolution: texels per side of the texture; None: one texel per pixel of the mapping's
            initial scale (the frame's longer side / ``uv_scale``).
    Returns:
        (T, 1, H, W) in {0, 1}, the atlas's dtype and device.

    Example:
        >>> import torch
        >>> from vecsketch.atlas import AtlasConfig, LayeredAtlas, atlas_contour_maps
        >>> atlas = LayeredAtlas(AtlasConfig.from_preset("default"), 24, 24, 3).eval()
        >>> masks = torch.zeros(3, 1, 24, 24, dtype=torch.bool); masks[:, :, 6:18, 6:18] = True
        >>> maps = atlas_contour_maps(atlas, masks)
        >>> tuple(maps.shape), bool(maps[:, 0, 6, 6:18].all())      # the silhouette is there
        ((3, 1, 24, 24), True)
    """
    from vecsketch.contours import contour_map, silhouette, texture_contours_in_frames

    p = next(atlas.parameters())
    T, H, W = atlas.num_frames, atlas.height, atlas.width
    if masks is None:
        masks = torch.stack([atlas.alpha(t) for t in range(T)]) > 0.5
    if tuple(masks.shape) != (T, 1, H, W):
        raise ValueError(f"masks must have shape {(T, 1, H, W)}, got {tuple(masks.shape)}")
    if resolution is None:
        scale = getattr(getattr(atlas, "norm", None), "uv_scale", 0.8)
        resolution = max(int(math.ceil(max(H, W) / scale)), 8)
    if isinstance(resolution, bool) or not isinstance(resolution, int) or resolution < 8:
        raise ValueError(f"resolution must be an int >= 8, got {resolution!r}")
    tex = atlas_texture(atlas, "foreground", resolution)
    used = atlas_coverage(atlas, resolution)
    inner = contour_map(tex[None], used[None]).bool() & ~silhouette(used[None])
    xy = pixel_centres(H, W, dtype=p.dtype, device=p.device)
    uv = torch.stack([atlas.map_foreground(xy, t) for t in range(T)])
    return texture_contours_in_frames(inner.to(p.dtype), uv, masks.to(p.device))


def _checker(res: int, dtype, device) -> torch.Tensor:
    i = torch.arange(res, device=device) // 16
    board = ((i[:, None] + i[None, :]) % 2).to(dtype)
    return (0.8 + 0.15 * board).expand(3, res, res)


def export_atlas(
    atlas: LayeredAtlas,
    out_dir: str | os.PathLike,
    clip: Clip | None = None,
    *,
    frames: Sequence[int] | None = None,
    atlas_resolution: int = 512,
    fps: float | None = None,
    videos: bool = True,
    progress: bool = False,
) -> dict[str, Path]:
    """Write reconstruction/alpha videos, atlas textures, a few frames and PSNR (see module doc).

    ``progress`` shows a tqdm bar (stderr) with an ETA; its steps are frames' worth of work (each
    pass over the T frames counts T, each file one), so that the ETA follows the slow passes.

    Returns a dict name -> path of everything written.
    """
    from tqdm.auto import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    if clip is not None:
        atlas._check_clip(clip)
    T = atlas.num_frames
    if frames is None:
        frames = sorted({0, T // 2, T - 1})
    # Passes over every frame: the renders, the coverage, and with the clip PSNR (and mask IoU).
    passes = 2 + (0 if clip is None else 1 + (clip.masks is not None))
    files = (3 if videos and clip is not None else 2 if videos else 0) + 2 * len(frames) + 3
    files += clip is not None
    with tqdm(total=passes * T + files, desc="atlas export", unit="step",
              disable=not progress) as bar:  # fmt: skip
        bar.set_postfix_str("frames")
        rec, alp = [], []
        for t in range(T):
            r = atlas.render(t)
            rec.append(r["rgb"].cpu())
            alp.append(r["alpha"].cpu())
            bar.update()
        rec_t, alp_t = torch.stack(rec), torch.stack(alp)
        rate = fps if fps is not None else (clip.fps if clip is not None else 24.0)

        def wrote(name: str, path: Path, steps: int = 1) -> None:
            written[name] = path
            bar.set_postfix_str(name)
            bar.update(steps)

        if videos:
            # The sketch's own MP4 writer: H.264 (browsers play it) with the ``video`` extra.
            from vecsketch.export.previews import write_mp4

            wrote("reconstruction.mp4", write_mp4(rec_t, out / "reconstruction.mp4", fps=rate))
            alpha3 = alp_t.expand(-1, 3, -1, -1)
            wrote("alpha.mp4", write_mp4(alpha3, out / "alpha.mp4", fps=rate))
            if clip is not None:
                both = torch.cat((clip.frames.detach().cpu().to(rec_t.dtype), rec_t), dim=3)
                wrote("comparison.mp4", write_mp4(both, out / "comparison.mp4", fps=rate))
        for t in frames:
            name = f"frame_{t:04d}_reconstruction.png"
            wrote(name, write_image(out / name, rec_t[t]))
            name = f"frame_{t:04d}_alpha.png"
            wrote(name, write_image(out / name, alp_t[t]))
        fg = atlas_texture(atlas, "foreground", atlas_resolution).cpu()
        wrote("atlas_foreground.png", write_image(out / "atlas_foreground.png", fg))
        bg = atlas_texture(atlas, "background", atlas_resolution).cpu()
        wrote("atlas_background.png", write_image(out / "atlas_background.png", bg))
        cov = atlas_coverage(atlas, atlas_resolution).cpu()
        bar.update(T)
        used = torch.where(cov, fg, _checker(atlas_resolution, fg.dtype, fg.device))
        wrote("atlas_foreground_used.png", write_image(out / "atlas_foreground_used.png", used))
        if clip is not None:
            bar.set_postfix_str("psnr")
            report = {"psnr": [float(v) for v in atlas.psnr(clip)]}
            bar.update(T)
            if clip.masks is not None:
                report["mask_iou"] = [float(v) for v in atlas.mask_iou(clip)]
                bar.update(T)
            text = json.dumps(report, indent=1)
            wrote("psnr.json", write_text_atomic(out / "psnr.json", text))
    return written

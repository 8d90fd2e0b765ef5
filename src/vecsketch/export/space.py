"""Disk space: what a run writes, estimated before it starts, against what its folder has free.

:func:`estimate_run_bytes` adds up generous upper bounds per output (the formats of
:func:`vecsketch.export.export_all`, the atlas outputs and the checkpoints), so a run refused by
:func:`require_free_space` could not have finished, and one let through rarely meets a full disk
(it then fails with :class:`~vecsketch.atomic.DiskFullError`, every file complete or absent).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from vecsketch._checks import require_positive_int
from vecsketch._file_errors import DiskFullError

__all__ = ["estimate_run_bytes", "require_free_space"]

_PAGE = 4096  # a file takes whole blocks: every file costs at least this
_PNG_OVERHEAD = 1024  # signature, header, end and zlib's block headers, over 3 bytes a pixel


def _png(h: int, w: int) -> int:
    # Deflate never grows data by more than a few bytes per 16 kB block; one filter byte a row.
    return max(_PAGE, 3 * h * w + h + _PNG_OVERHEAD)


def estimate_run_bytes(
    num_frames: int,
    height: int,
    width: int,
    *,
    num_strokes: int,
    clip: bool = True,
    gif: bool = True,
    atlas_parameters: int = 0,
    background: bool = False,
    checkpoints: bool = True,
) -> int:
    """Bytes a run writes into its folder, an upper bound for ordinary content.

    Args:
        num_frames, height, width: T frames of H x W (the sketch's canvas).
        num_strokes: N strokes a frame.
        clip: the input and overlay movies are written (a clip was given).
        gif: the GIFs are written (not for long clips, exported a chunk at a time).
        atlas_parameters: the atlas's parameter count (0: no atlas); its file, its checkpoints
            (with the optimiser's two moments) and its outputs (movies and a PNG pair a frame).
        background: the ``on_background`` outputs are written.
        checkpoints: the sketch's checkpoint is written.
    Returns:
        bytes, counted per file rounded up to whole 4 kB blocks, plus the largest file once
        (an atomic write holds the old and the new file together for a moment).
    """
    T = require_positive_int("num_frames", num_frames)
    H = require_positive_int("height", height)
    W = require_positive_int("width", width)
    N = require_positive_int("num_strokes", num_strokes)
    px = H * W
    movie = max(_PAGE, T * px)  # ~1 byte a pixel: far above H.264, mp4v or VP8 at our quality
    gif_file = max(_PAGE, T * (px * 3 // 2 + 800))  # 12-bit LZW codes, a palette per frame
    sizes = [
        max(_PAGE, T * N * 48 + 8192),  # sketch.npz: points, widths, colours
        max(_PAGE, T * N * 200 + 4096),  # sketch.svg: a path's data per stroke and frame
        *[max(_PAGE, N * 250 + 2048)] * T,  # svg/frame_*.svg
        *[_png(H, W)] * T,  # png/frame_*.png
        _png(3 * H + 8, 3 * W + 8),  # preview.png: 3 x 3 panels
        max(_PAGE, 64 * 1024 + 300 * T),  # index.html
    ]
    movies = 3 if clip else 1  # sketch, input, overlay
    sizes += [movie] * (2 * movies) + ([gif_file] * movies if gif else [])
    if background:
        sizes += [_png(H, W)] * T + [movie] + ([gif_file] if gif else [])
    if atlas_parameters:
        weights = max(_PAGE, 4 * int(atlas_parameters) + 65536)
        # atlas.pt here and in checkpoints/, and the training checkpoint: model and 2 moments
        sizes += [weights, weights, 3 * weights]
        sizes += [movie * 3, movie, movie]  # reconstruction (side by side), comparison, alpha
        sizes += [_png(H, W)] * (2 * T) + [_png(1024, 1024)] * 3  # per frame; the textures
    if checkpoints:
        sizes.append(max(_PAGE, T * N * 48 * 3 + 65536))  # points, widths and Adam moments
    blocks = [-(-s // _PAGE) * _PAGE for s in sizes]
    return sum(blocks) + max(blocks)


def require_free_space(folder: str | os.PathLike, needed: int, *, reclaimable: int = 0) -> int:
    """Refuse a run whose ``needed`` bytes cannot fit in ``folder``'s file system.

    ``reclaimable``: bytes of earlier outputs the run replaces (removed before it writes).
    Returns the free bytes (``shutil.disk_usage``). Raises :class:`DiskFullError` (an
    ``OSError``, ENOSPC) whose ``needed`` and ``free`` say by how much it falls short.
    """
    folder = Path(folder)
    free = shutil.disk_usage(folder).free
    if free + reclaimable < needed:
        raise DiskFullError(folder, needed=needed, free=free + reclaimable)
    return free

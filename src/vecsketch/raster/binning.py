"""Tile binning: which pieces can touch which 4x4 pixel tiles, in compositing order.

Each piece's bounding box, grown by its stroke's reach (half width + filter radius), selects the
tiles it may touch; tiles whose centre is farther from the piece's chord than the reach plus the
hull deviation plus the tile's half diagonal are dropped. The surviving (tile, piece) *entries*
are sorted by (frame, tile, stroke index), so that the entries of one tile appear in the order the
strokes are composited, and grouped into (tile, stroke) *pairs*: a pair is one stroke's layer
inside one tile, and its *rank* is its depth among the tile's layers.

Everything here is per entry or per pair, never per pixel: it is what the forward pass keeps for
the backward pass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from vecsketch.raster.pieces import Pieces, box_meets_canvas

TILE = 4
TILE_BITS = TILE.bit_length() - 1
assert 1 << TILE_BITS == TILE
#: Distance from a tile's centre to its farthest pixel centre (the half diagonal), plus slack:
#: a piece farther than reach + hull deviation + this from the centre touches none of its pixels.
TILE_CENTRE_RADIUS = (TILE - 1) * math.sqrt(0.5) + 1e-3


@dataclass
class Bins:
    """The binning of one render call. Shapes: E entries, P pairs, A active tiles, K max depth.

    entry_piece: (E,) piece of each entry; entry_pair: (E,) its pair.
    pair_stroke: (P,) flattened stroke index of each pair; pair_tile: (P,) index into the active
        tiles; pair_rank: (P,) depth of the pair within its tile (0 = composited first).
    tile_batch, tile_y0, tile_x0: (A,) frame and pixel origin of each active tile.
    rank_offsets: (K + 1,) python ints delimiting each rank.

    Tiles are numbered by decreasing depth and pairs rank-major: the pairs of rank r are
    ``rank_offsets[r]:rank_offsets[r + 1]`` and lie, in that order, in tiles
    ``0 .. rank_offsets[r + 1] - rank_offsets[r] - 1``.
    """

    entry_piece: torch.Tensor
    entry_pair: torch.Tensor
    pair_stroke: torch.Tensor
    pair_tile: torch.Tensor
    pair_rank: torch.Tensor
    tile_batch: torch.Tensor
    tile_y0: torch.Tensor
    tile_x0: torch.Tensor
    rank_offsets: list[int]

    @property
    def num_pairs(self) -> int:
        return self.pair_stroke.shape[0]

    @property
    def num_tiles(self) -> int:
        return self.tile_batch.shape[0]


def bin_pieces(
    pieces: Pieces, reach: torch.Tensor, num_strokes: int, batch: int, height: int, width: int
) -> Bins:
    """Bin pieces into tiles. ``reach``: (S,) per flattened stroke; strokes are ``b * N + n``."""
    device = pieces.ctrl.device
    tx_count = (width + TILE - 1) // TILE
    ty_count = (height + TILE - 1) // TILE
    dtype = pieces.ctrl.dtype
    r = reach.index_select(0, pieces.stroke)
    lo = pieces.ctrl.amin(1) - r[:, None]
    hi = pieces.ctrl.amax(1) + r[:, None]
    # pixel j is reachable iff its centre j + 0.5 lies in [lo, hi]
    jx0 = torch.ceil(lo[:, 0] - 0.5).clamp(0, width - 1).long()
    jx1 = torch.floor(hi[:, 0] - 0.5).clamp(-1, width - 1).long()
    jy0 = torch.ceil(lo[:, 1] - 0.5).clamp(0, height - 1).long()
    jy1 = torch.floor(hi[:, 1] - 0.5).clamp(-1, height - 1).long()
    inside = box_meets_canvas(lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1], height, width)
    inside &= (jx1 >= jx0) & (jy1 >= jy0)
    tx0, ty0 = jx0 >> TILE_BITS, jy0 >> TILE_BITS  # shifts: int64 // is slow on CPU
    nx = ((jx1 >> TILE_BITS) - tx0 + 1) * inside
    ny = ((jy1 >> TILE_BITS) - ty0 + 1) * inside
    count = nx * ny
    piece = torch.repeat_interleave(torch.arange(len(pieces), device=device), count)
    # per-piece columns gathered once per entry: chord start and vector, 1/|e|^2, the reach
    # test's limit (reach + hull deviation + the tile's half diagonal), tile range, sort key base
    a, e, inv, dev = pieces.chord()
    lim = r + dev + TILE_CENTRE_RADIUS
    fcols = torch.stack((a[:, 0], a[:, 1], e[:, 0], e[:, 1], inv, lim * lim), 1)
    stroke = pieces.stroke
    key_base = (stroke // num_strokes) * (ty_count * tx_count * num_strokes) + stroke % num_strokes
    icols = torch.stack((tx0, ty0, nx, torch.cumsum(count, 0) - count, key_base), 1)
    fe = fcols.index_select(0, piece)
    ie = icols.index_select(0, piece)
    # the k-th tile of a piece's box, row-major: floor((k + 1/2) / nx) in float64 (exact here)
    k = torch.arange(piece.shape[0], device=device) - ie[:, 3]
    row = ((k.double() + 0.5) / ie[:, 2].double()).floor_().long()
    tx = ie[:, 0] + (k - row * ie[:, 2])
    ty = ie[:, 1] + row
    # drop tiles the piece cannot reach: distance from the tile centre to the chord is too large
    cx = (tx.to(dtype) + 0.5).mul_(TILE).sub_(fe[:, 0])
    cy = (ty.to(dtype) + 0.5).mul_(TILE).sub_(fe[:, 1])
    u = torch.addcmul(cx * fe[:, 2], cy, fe[:, 3]).mul_(fe[:, 4]).clamp_(0.0, 1.0)
    dx = torch.addcmul(cx, u, fe[:, 2], value=-1.0)
    dy = torch.addcmul(cy, u, fe[:, 3], value=-1.0)
    keep = (torch.addcmul(dx * dx, dy, dy) <= fe[:, 5]).nonzero().view(-1)
    piece = piece.index_select(0, keep)
    key = (ty * tx_count + tx).mul_(num_strokes).add_(ie[:, 4]).index_select(0, keep)
    key, order = torch.sort(key)
    piece = piece.index_select(0, order)
    pair_key, entry_pair = torch.unique_consecutive(key, return_inverse=True)
    pair_tile_id = pair_key // num_strokes
    pair_b = pair_tile_id // (ty_count * tx_count)
    pair_stroke = pair_b * num_strokes + pair_key % num_strokes
    tile_ids, pair_tile, tile_counts = torch.unique_consecutive(
        pair_tile_id, return_inverse=True, return_counts=True
    )
    starts = torch.cumsum(tile_counts, 0) - tile_counts
    pair_rank = torch.arange(pair_key.shape[0], device=device) - torch.repeat_interleave(
        starts, tile_counts
    )
    # Number the tiles by decreasing depth and the pairs rank-major: then the pairs of rank r
    # are one contiguous block whose tiles are exactly tiles 0 .. A_r - 1, in order, and the
    # compositing loops work on slices instead of gathering and scattering.
    A = tile_ids.shape[0]
    tile_order = torch.sort(tile_counts, descending=True, stable=True).indices
    tile_pos = torch.empty_like(tile_order)
    tile_pos[tile_order] = torch.arange(A, device=device)
    pair_tile = tile_pos.index_select(0, pair_tile)
    perm = torch.sort(pair_rank * A + pair_tile).indices
    pair_pos = torch.empty_like(perm)
    pair_pos[perm] = torch.arange(perm.shape[0], device=device)
    entry_pair = pair_pos.index_select(0, entry_pair)
    pair_stroke = pair_stroke.index_select(0, perm)
    pair_tile = pair_tile.index_select(0, perm)
    pair_rank = pair_rank.index_select(0, perm)
    tile_ids = tile_ids.index_select(0, tile_order)
    tile_b = tile_ids // (ty_count * tx_count)
    rem = tile_ids % (ty_count * tx_count)
    tile_y0 = (rem // tx_count) * TILE
    tile_x0 = (rem % tx_count) * TILE
    depth = int(tile_counts.max()) if tile_counts.numel() else 0
    rank_counts = torch.bincount(pair_rank, minlength=depth)
    offsets = [0] + torch.cumsum(rank_counts, 0).tolist()
    return Bins(
        entry_piece=piece,
        entry_pair=entry_pair,
        pair_stroke=pair_stroke,
        pair_tile=pair_tile,
        pair_rank=pair_rank,
        tile_batch=tile_b,
        tile_y0=tile_y0,
        tile_x0=tile_x0,
        rank_offsets=offsets,
    )

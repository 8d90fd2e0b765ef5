"""The fast rasterizer: a ``torch.autograd.Function`` with a hand-written backward.

Forward, for all strokes of all frames at once:

1. split strokes into simple pieces (:mod:`vecsketch.raster.pieces`) and bin them into 4x4 tiles
   in compositing order (:mod:`vecsketch.raster.binning`);
2. for every (tile, piece) entry, test its 16 pixels against the piece's chord (exact culling:
   a pixel farther than reach + hull deviation cannot be touched) and keep the survivors;
3. for each survivor, find the closest point on the piece by Newton's method from the chord
   projection (a few steps suffice on a simple piece) and its distance;
4. per (tile, stroke) pair and pixel, keep the smallest distance over the stroke's pieces, turn it
   into coverage (:mod:`vecsketch.raster.profile`) and alpha;
5. composite the layers of every tile with "over", looping over *depth* (the most strokes that
   share one tile), each step handling, as one slice, every tile of every frame that has a layer
   at that depth.

Backward recomputes steps 2-4 (the forward keeps only per-piece and per-pair data, never per
pixel), re-runs the depth loop to get each layer's backdrop (the composite beneath it) and its
transmittance (the product of ``1 - alpha`` above it), and applies

    d out / d alpha_n = T_n (c_n - S_n),   d distance / d P_k = B_k(t*) (c(t*) - q) / |c(t*) - q|,

the latter from the envelope theorem at the closest point t*.
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from vecsketch.raster.binning import TILE, Bins, bin_pieces
from vecsketch.raster.pieces import Pieces, make_pieces
from vecsketch.raster.profile import FILTER_RADIUS, coverage_fast, coverage_grads_fast

#: Newton iterations per candidate pixel (from the chord projection, on a simple piece), by dtype:
#: enough to converge to rounding error (the tests compare against the float64 reference).
NEWTON_STEPS = {torch.float32: 3, torch.float64: 6}
#: Bracketed Newton steps after the sampled search (from the best of 9 samples), by dtype.
SEARCH_STEPS = {torch.float32: 3, torch.float64: 8}
#: Entries processed at once (x 16 pixels): bounds transient memory.
CHUNK_ENTRIES = 1 << 14
#: float32 control points beyond this |coordinate| (pixels) are rendered in float64 here, the
#: image returned in float32 (:func:`needs_float64`): float32's spacing there, 2^-10 px, would
#: start to show in the distances (the compiled kernels compute geometry in float64 always).
FLOAT32_COORDINATE_LIMIT = 2.0**13
# Shared with the compiled kernels (cpu_kernels), which run the same search one pixel at a time:
#: Samples of the sampled search (tight pieces and unconverged candidates).
SEARCH_SAMPLES = 9
#: Newton steps on the chord-projection cubic sigma for the initial guess ...
SIGMA_STEPS = 2
#: ... whose slope is taken as at least this (sigma is increasing on a simple piece).
MIN_SIGMA_SLOPE = 1e-6
#: Floor of |second derivative| in the Newton steps on the distance.
MIN_CURVATURE = 1e-30
#: Slack (pixels) of the chord test, beyond reach + hull deviation.
CULL_SLACK = 1e-4
_PIX = TILE * TILE
_PIX_BITS = _PIX.bit_length() - 1
assert 1 << _PIX_BITS == _PIX
_FAR = 1e30  # "no candidate": far beyond any reach, but finite (0 * inf would be NaN)

_OFFSETS: dict[tuple[torch.dtype, torch.device], tuple[torch.Tensor, torch.Tensor]] = {}


def _pixel_offsets(dtype, device):
    key = (dtype, device)
    if key not in _OFFSETS:
        i = torch.arange(_PIX, device=device)
        _OFFSETS[key] = ((i % TILE).to(dtype) + 0.5, (i // TILE).to(dtype) + 0.5)
    return _OFFSETS[key]


class _Geometry:
    """Per-piece data the candidate search gathers from (no per-pixel state).

    ``chord`` (M, 6) rows (a_x, a_y, e_x, e_y, 1/|e|^2, (reach + hull deviation)^2) for culling;
    ``coef`` (_NCOEF, M) columns gathered per candidate in one ``index_select``: the piece in the
    power basis relative to its start, c(s) - c(0) = ((A s + B) s + C) s, with the multiples the
    Newton steps need (3A, 2B, 6A), its end vector A + B + C, the chord-projection cubic
    sigma(s) = (c(s) - c(0)) . e / |e|^2 and the tight flag. x and y sit in adjacent rows so that
    every step works on (2, C) blocks: half the tensor operations of separate x and y columns.
    """

    def __init__(self, pieces: Pieces, reach: torch.Tensor):
        a, e, inv, dev = pieces.chord()
        lim = reach[pieces.stroke] + dev + CULL_SLACK
        self.chord = torch.stack((a[:, 0], a[:, 1], e[:, 0], e[:, 1], inv, lim * lim), 1)
        pw = pieces.power()  # (M, 4, 2): a, b, c, d
        A, B, C = pw[:, 0], pw[:, 1], pw[:, 2]
        # sigma(s): where the piece point c(s) projects on the chord; strictly increasing on a
        # simple piece (c' . e > 0), from 0 to 1.
        sig = (pw[:, :3] * e[:, None, :]).sum(-1) * inv[:, None]  # (M, 3): s^3, s^2, s coefs
        cols = (A, B, C, 3.0 * A, 2.0 * B, 6.0 * A, A + B + C)
        self.coef = torch.cat(
            [x.t() for x in cols]
            + [
                sig.t(),
                (3.0 * sig[:, 0:1]).t(),
                (2.0 * sig[:, 1:2]).t(),
                pieces.tight[None].to(A.dtype),
            ]
        ).contiguous()  # (_NCOEF, M)
        self.t0 = pieces.t0
        self.dt = pieces.dt
        self.stroke = pieces.stroke
        self.any_tight = bool(pieces.tight.any())


# rows of _Geometry.coef
_A, _B, _C, _A3, _B2, _A6, _E1 = (slice(2 * i, 2 * i + 2) for i in range(7))
_SA, _SB, _SC, _SA3, _SB2, _TIGHT = 14, 15, 16, 17, 18, 19
_NCOEF = 20


class _Rows:
    """Views of the coefficient rows of a batch of candidates, sliced once (each slice is a
    Python-level call; the Newton loops would otherwise repeat them every step)."""

    def __init__(self, cf: torch.Tensor, nq: torch.Tensor):
        self.A, self.B, self.C = cf[_A], cf[_B], cf[_C]
        self.A3, self.B2, self.A6 = cf[_A3], cf[_B2], cf[_A6]
        self.nq = nq  # (2, C): -(q - c(0))


def _offset(r: _Rows, s: torch.Tensor) -> torch.Tensor:
    """(2, C) c(s) - q."""
    p = torch.addcmul(r.B, r.A, s)
    p = torch.addcmul(r.C, p, s)
    return torch.addcmul(r.nq, p, s)


def _g_h(r: _Rows, s):
    """Half the first and second derivatives of |c(s) - q|^2: g = (c - q) . c', h = |c'|^2 +
    (c - q) . c''. Returns (g, h), each (C,)."""
    p0, p1 = _offset(r, s).unbind(0)
    v0, v1 = torch.addcmul(r.C, torch.addcmul(r.B2, r.A3, s), s).unbind(0)
    w0, w1 = torch.addcmul(r.B2, r.A6, s).unbind(0)
    g = torch.addcmul(p0 * v0, p1, v1)
    h = v0 * v0
    h.addcmul_(v1, v1).addcmul_(p0, w0).addcmul_(p1, w1)
    return g, h


def _dist2(p: torch.Tensor) -> torch.Tensor:
    p0, p1 = p.unbind(0)
    return torch.addcmul(p0 * p0, p1, p1)


def _bracketed_newton(r: _Rows, s, lo, hi, steps: int):
    """Safeguarded Newton on g: the bracket [lo, hi] shrinks toward the sign change of g (a
    minimum), and a step that leaves it, or meets non-positive curvature, becomes a bisection."""
    for _ in range(steps):
        g, h = _g_h(r, s)
        up = g > 0
        hi = torch.where(up, s, hi)
        lo = torch.where(up, lo, s)
        step = s - g / h.clamp_min(MIN_CURVATURE)
        ok = (h > 0) & (step >= lo) & (step <= hi)
        # a degenerate piece (c' = 0) has g = 0 and stays where it is
        s = torch.where(ok, step, torch.where(g == 0, s, 0.5 * (lo + hi)))
    return s


def _sampled_search(r: _Rows, steps: int):
    """Global search: the best of evenly spaced samples, then the bracketed Newton between its
    neighbours (which hold a local minimum of the distance, as both are no better)."""
    k = SEARCH_SAMPLES - 1
    grid = torch.linspace(0.0, 1.0, k + 1, dtype=r.A.dtype, device=r.A.device)
    p = torch.addcmul(r.B[..., None], r.A[..., None], grid)
    p = torch.addcmul(r.C[..., None], p, grid)
    p = torch.addcmul(r.nq[..., None], p, grid)  # (2, C, k + 1)
    i = _dist2(p).argmin(1)
    s = i.to(r.A.dtype) / k
    lo = (s - 1.0 / k).clamp_min_(0.0)
    hi = (s + 1.0 / k).clamp_max_(1.0)
    return _bracketed_newton(r, s, lo, hi, steps)


def _candidates(
    geo: _Geometry, bins: Bins, e0: int, e1: int, height: int, width: int, want_point=True
):
    """Surviving (pair, pixel) candidates of entries [e0, e1) and their closest points.

    Returns flat (C,) = pair * 16 + pixel, piece (C,), s (C,) local parameter, rx, ry (C,) the
    vector from the pixel centre to its closest point, and d (C,) its length (s, rx and ry are
    None unless ``want_point``: the forward pass needs only d).
    """
    dtype = geo.coef.dtype
    device = geo.coef.device
    steps = NEWTON_STEPS[dtype]
    offx, offy = _pixel_offsets(dtype, device)
    pc = bins.entry_piece[e0:e1]
    E = pc.shape[0]
    tile = bins.pair_tile.index_select(0, bins.entry_pair[e0:e1])
    ch = geo.chord.index_select(0, pc)
    # chord test on the tile's pixels: exact culling (see pieces.chord_geometry)
    buf = torch.empty((3, E, _PIX), dtype=dtype, device=device)  # u, rx, ry: q - c(0)
    ox = bins.tile_x0.index_select(0, tile).to(dtype).sub_(ch[:, 0])
    oy = bins.tile_y0.index_select(0, tile).to(dtype).sub_(ch[:, 1])
    rx = torch.add(offx, ox[:, None], out=buf[1])
    ry = torch.add(offy, oy[:, None], out=buf[2])
    ex, ey = ch[:, 2:3], ch[:, 3:4]
    u = torch.mul(rx, ex, out=buf[0]).addcmul_(ry, ey).mul_(ch[:, 4:5]).clamp_(0.0, 1.0)
    dx = torch.addcmul(rx, u, ex, value=-1.0)
    dy = torch.addcmul(ry, u, ey, value=-1.0)
    keep = torch.addcmul(dx * dx, dy, dy) <= ch[:, 5:6]
    if width % TILE or height % TILE:
        keep &= (ox[:, None] + ch[:, 0:1] + offx < width) & (
            oy[:, None] + ch[:, 1:2] + offy < height
        )
    idx = keep.view(-1).nonzero().view(-1)
    entry = idx >> _PIX_BITS  # shifts: int64 // and % cost 20x more on CPU
    flat = (bins.entry_pair[e0:e1] << _PIX_BITS).index_select(0, entry).add_(idx & (_PIX - 1))
    piece = pc.index_select(0, entry)
    g = buf.view(3, -1).index_select(1, idx)
    u, nq = g[0], g[1:].neg_()
    cf = geo.coef.index_select(1, piece)  # (_NCOEF, C)
    # Initial guess: the piece point whose chord projection is the pixel's, sigma(s) = u (two
    # Newton steps on the monotone cubic sigma; this absorbs uneven speed along the piece).
    s = u
    sa, sb, sc, sa3, sb2 = cf[_SA], cf[_SB], cf[_SC], cf[_SA3], cf[_SB2]
    for _ in range(SIGMA_STEPS):
        val = torch.addcmul(sc, torch.addcmul(sb, sa, s), s).mul_(s).sub_(u)
        der = torch.addcmul(sc, torch.addcmul(sb2, sa3, s), s)
        s = torch.addcdiv(s, val, der.clamp_min_(MIN_SIGMA_SLOPE), value=-1.0).clamp_(0.0, 1.0)
    # Plain Newton converges in a few steps from there on the usual, convex case. Where the
    # curvature is negative it steps downhill by |h| instead (no branch: torch.where costs here
    # what ten arithmetic operations do).
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    rows = _Rows(cf, nq)
    for i in range(steps):
        gd, h = _g_h(rows, s)
        new = torch.addcdiv(s, gd, h.abs().clamp_min(MIN_CURVATURE), value=-1.0).clamp_(0.0, 1.0)
        if i == steps - 1:
            # not converged: concave here, or still moving (an end just reached included)
            unsure = (h <= 0) | ((new - s).abs_() > tol)
        s = new
    d2 = _dist2(_offset(rows, s))
    # Candidates left unsure, and all those of tight pieces (where a pixel may see two local
    # minima), get the sampled search; the better of the two answers wins.
    sub_mask = unsure | (cf[_TIGHT] > 0.5) if geo.any_tight else unsure
    si = sub_mask.nonzero().view(-1)
    if si.numel():
        sub = _Rows(cf[: _E1.start].index_select(1, si), nq.index_select(1, si))
        ss = _sampled_search(sub, SEARCH_STEPS[dtype])
        d2s = _dist2(_offset(sub, ss))
        old = d2.index_select(0, si)
        better = d2s < old
        s.index_copy_(0, si, torch.where(better, ss, s.index_select(0, si)))
        d2.index_copy_(0, si, torch.minimum(d2s, old))
    # Away from a tight piece the squared distance has at most one interior minimum, so the
    # answer is the search's point or an end of the piece: compare with both ends.
    d2_0 = _dist2(nq)
    d2_1 = _dist2(cf[_E1] + nq)
    best = torch.minimum(torch.minimum(d2, d2_0), d2_1)
    if not want_point:
        return flat, piece, None, None, None, best.sqrt_()
    use0 = d2_0 < d2
    use1 = d2_1 < torch.minimum(d2, d2_0)
    s = torch.where(use1, 1.0, torch.where(use0, 0.0, s))
    px, py = _offset(rows, s).unbind(0)
    return flat, piece, s, px, py, best.sqrt_()


def _all_candidates(geo, bins, height, width, want_point=True):
    E = bins.entry_piece.shape[0]
    outs = [
        _candidates(geo, bins, e0, min(e0 + CHUNK_ENTRIES, E), height, width, want_point)
        for e0 in range(0, E, CHUNK_ENTRIES)
    ]
    if not outs:
        z = geo.coef.new_zeros(0)
        zl = bins.entry_pair.new_zeros(0)
        return (zl, zl) + ((z, z, z) if want_point else (None, None, None)) + (z,)
    if len(outs) == 1:
        return outs[0]
    return tuple(None if x[0] is None else torch.cat(x) for x in zip(*outs, strict=True))


class _TilePixels:
    """Where the active tiles' pixels are in the (B, C, H, W) images.

    ``index`` (3, A * 16) flat indices of channels 0, 1, 2 into a contiguous (B, 3, H, W) image
    for the valid pixels, ``valid`` (A * 16,) bool or None when every tile pixel is inside.
    """

    def __init__(self, bins: Bins, height: int, width: int):
        device = bins.tile_batch.device
        i = torch.arange(_PIX, device=device)
        y = bins.tile_y0[:, None] + i // TILE
        x = bins.tile_x0[:, None] + i % TILE
        self.valid = None
        if height % TILE or width % TILE:
            valid = ((y < height) & (x < width)).reshape(-1)
            self.valid = valid
            y, x = y.reshape(-1)[valid], x.reshape(-1)[valid]
            b = bins.tile_batch[:, None].expand(-1, _PIX).reshape(-1)[valid]
        else:
            b = bins.tile_batch[:, None].expand(-1, _PIX).reshape(-1)
            y, x = y.reshape(-1), x.reshape(-1)
        hw = height * width
        base = b * (3 * hw) + y * width + x
        self.index = torch.stack((base, base + hw, base + 2 * hw))
        self.count = bins.num_tiles * _PIX

    def gather(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) contiguous -> (A, 16, 3) values at the tile pixels (0 outside the image)."""
        vals = image.reshape(-1).index_select(0, self.index.reshape(-1)).view(3, -1).t()
        if self.valid is not None:
            full = vals.new_zeros((self.count, 3))
            full[self.valid] = vals
            vals = full
        return vals.reshape(-1, _PIX, 3)

    def scatter(self, image: torch.Tensor, values: torch.Tensor) -> None:
        """Write (A, 16, 3) ``values`` into the contiguous (B, 3, H, W) ``image`` in place."""
        v = values.reshape(-1, 3)
        if self.valid is not None:
            v = v[self.valid]
        image.view(-1).index_copy_(0, self.index.reshape(-1), v.t().reshape(-1))


def _composite_forward(bins: Bins, alpha: torch.Tensor, rgb: torch.Tensor, state: torch.Tensor):
    """Over-composite every tile's layers in depth order, in place on ``state`` (A, 16, 3).

    alpha: (P, 16) per pair and pixel; rgb: (P, 3) per pair. Rank r's pairs are a contiguous
    block over tiles 0 .. A_r - 1 (see :class:`Bins`), so each step works on slices.
    """
    off = bins.rank_offsets
    for r in range(len(off) - 1):
        a_r = alpha[off[r] : off[r + 1]].unsqueeze(-1)
        st = state[: off[r + 1] - off[r]]
        st.addcmul_(a_r, rgb[off[r] : off[r + 1]].unsqueeze(1) - st)
    return state


def background_canvas(bg_color, bg_image, batch: int, height: int, width: int) -> torch.Tensor:
    """A new contiguous (B, 3, H, W) image holding the background (``bg_image`` if given, else
    ``bg_color`` (3,) everywhere): the output both backends composite into."""
    if bg_image is not None:
        return bg_image.contiguous().clone()
    return bg_color.view(1, 3, 1, 1).expand(batch, 3, height, width).contiguous()


def _background_state(bins, pix, bg_color, bg_image):
    if bg_image is not None:
        return pix.gather(bg_image)
    return bg_color.view(1, 1, 3).expand(bins.num_tiles, _PIX, 3).clone()


def _winners(flat: torch.Tensor, d: torch.Tensor, reach: torch.Tensor, size: int) -> torch.Tensor:
    """Indices of the candidates that carry the gradient: for every (pair, pixel) ``flat`` the
    nearest piece (ties: the first candidate), if it lies within the stroke's ``reach``."""
    C = flat.shape[0]
    cand = torch.arange(C, device=flat.device)
    if d.dtype == torch.float32 and C < 2**31:
        # One pass: a non-negative float's bit pattern orders like the float, so (bits << 32 |
        # index) is a key whose minimum is the nearest candidate, and among equals the first.
        key = (d.view(torch.int32).to(torch.int64) << 32) | cand
        best = torch.full((size,), torch.iinfo(torch.int64).max, device=flat.device)
        best.scatter_reduce_(0, flat, key, reduce="amin", include_self=True)
        won = best.index_select(0, flat) == key
    else:
        dd = torch.full((size,), _FAR, dtype=d.dtype, device=d.device)
        dd.scatter_reduce_(0, flat, d, reduce="amin", include_self=True)
        won = d == dd.index_select(0, flat)
        first = torch.full((size,), C, dtype=torch.long, device=flat.device)
        first.scatter_reduce_(0, flat[won], cand[won], reduce="amin", include_self=True)
        won &= first.index_select(0, flat) == cand
    return (won & (d < reach)).nonzero().view(-1)


def needs_float64(points: torch.Tensor) -> bool:
    """Whether float32 ``points`` (..., 4, 2) reach beyond ``FLOAT32_COORDINATE_LIMIT``, so that
    this path must compute them in float64 to agree with the reference (a curve crossing the
    canvas from 1e9 px away would be off by tens of pixels in float32)."""
    return (
        points.dtype == torch.float32
        and points.numel() > 0
        and bool(points.detach().abs().amax() > FLOAT32_COORDINATE_LIMIT)
    )


class RenderStrokesFunction(torch.autograd.Function):
    """Autograd function behind :func:`vecsketch.render_strokes` (batched, validated inputs).

    Inputs: points (B, N, 4, 2), widths (B, N), colors (B, N, 4), bg_color (3,) or None,
    bg_image (B, 3, H, W) or None, height, width. Output (B, 3, H, W), contiguous.
    """

    @staticmethod
    def forward(ctx, points, widths, colors, bg_color, bg_image, height, width):
        B, N = points.shape[:2]
        dtype, device = points.dtype, points.device
        S = B * N
        pts = points.reshape(S, 4, 2)
        w = widths.reshape(S)
        col = colors.reshape(S, 4)
        reach = 0.5 * w + FILTER_RADIUS
        pieces = make_pieces(pts, reach, height=height, width=width)
        bins = bin_pieces(pieces, reach, N, B, height, width)
        geo = _Geometry(pieces, reach)
        flat, piece, _, _, _, d = _all_candidates(geo, bins, height, width, want_point=False)
        # max coverage over a stroke's pieces = coverage of the nearest piece (monotone in d)
        cov = coverage_fast(d, w.index_select(0, geo.stroke.index_select(0, piece)))
        ps = bins.pair_stroke
        alpha = torch.zeros(bins.num_pairs * _PIX, dtype=dtype, device=device)
        alpha.scatter_reduce_(0, flat, cov, reduce="amax", include_self=True)
        alpha = alpha.view(-1, _PIX).mul_(col[ps, 3:4])
        pix = _TilePixels(bins, height, width)
        if bg_image is not None:
            bg_image = bg_image.contiguous()
        out = background_canvas(bg_color, bg_image, B, height, width)
        state = _background_state(bins, pix, bg_color, bg_image)
        _composite_forward(bins, alpha, col[ps, :3], state)
        pix.scatter(out, state)
        ctx.bins = bins
        ctx.geo = geo  # per piece: recomputing it costs more than keeping it
        ctx.pix = pix  # per active-tile pixel: O(image), not O(pixels x strokes)
        ctx.shape = (B, N, height, width)
        ctx.bg_kind = "image" if bg_image is not None else "color"
        ctx.save_for_backward(points, widths, colors, bg_color if bg_image is None else bg_image)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        points, widths, colors, bg = ctx.saved_tensors
        bins: Bins = ctx.bins
        B, N, height, width = ctx.shape
        S = B * N
        dtype, device = points.dtype, points.device
        need_pts, need_w, need_col = ctx.needs_input_grad[:3]
        w = widths.reshape(S)
        col = colors.reshape(S, 4)
        reach = 0.5 * w + FILTER_RADIUS
        P = bins.num_pairs
        ps = bins.pair_stroke
        opacity = col[ps, 3:4]
        rgb = col[ps, :3]

        # Recompute the distances; the nearest piece of each (pair, pixel) wins (ties: first).
        geo: _Geometry = ctx.geo
        flat, piece, s, rx, ry, d = _all_candidates(geo, bins, height, width)
        stroke = geo.stroke.index_select(0, piece)
        win_idx = _winners(flat, d, reach.index_select(0, stroke), P * _PIX)
        flat_w = flat.index_select(0, win_idx)
        stroke_w = stroke.index_select(0, win_idx)
        d_w = d.index_select(0, win_idx)
        cov_w, dcov_dd, dcov_dw = coverage_grads_fast(d_w, w.index_select(0, stroke_w))
        cov = torch.zeros(P * _PIX, dtype=dtype, device=device)
        cov.index_copy_(0, flat_w, cov_w)
        cov = cov.view(P, _PIX)
        alpha = cov * opacity

        pix: _TilePixels = ctx.pix
        grad_out = grad_out.contiguous()
        G = pix.gather(grad_out)  # (A, 16, 3)
        off = bins.rank_offsets
        # Transmittance above every layer: the depth loop run backwards (rank r's pairs are the
        # block off[r]:off[r + 1], over tiles 0 .. A_r - 1).
        trans = torch.empty((P, _PIX), dtype=dtype, device=device)
        acc = torch.ones((bins.num_tiles, _PIX), dtype=dtype, device=device)
        one_minus = 1.0 - alpha
        for r in range(len(off) - 2, -1, -1):
            n = off[r + 1] - off[r]
            trans[off[r] : off[r + 1]] = acc[:n]
            acc[:n].mul_(one_minus[off[r] : off[r + 1]])
        # Backdrop of every layer (the composite beneath it): the depth loop run forwards.
        state = _background_state(
            bins,
            pix,
            bg if ctx.bg_kind == "color" else None,
            bg.contiguous() if ctx.bg_kind == "image" else None,
        )
        g_alpha = torch.empty((P, _PIX), dtype=dtype, device=device)
        g_rgb = torch.empty((P, 3), dtype=dtype, device=device)
        at = alpha * trans
        for r in range(len(off) - 1):
            blk, n = slice(off[r], off[r + 1]), off[r + 1] - off[r]
            st = state[:n]
            gt = G[:n]
            diff = rgb[blk].unsqueeze(1) - st  # (n, 16, 3)
            torch.sum(gt * diff, -1, out=g_alpha[blk])
            # sum over the tile's pixels of g * alpha * T: a batched (1 x 16) @ (16 x 3)
            torch.bmm(at[blk].unsqueeze(1), gt, out=g_rgb[blk].unsqueeze(1))
            st.addcmul_(alpha[blk].unsqueeze(-1), diff)
        g_alpha.mul_(trans)

        grad_colors = grad_w = grad_pts = None
        if need_col:
            g_opacity = (g_alpha * cov).sum(1, keepdim=True)
            grad_colors = torch.zeros((S, 4), dtype=dtype, device=device)
            grad_colors.index_add_(0, ps, torch.cat((g_rgb, g_opacity), 1))
            grad_colors = grad_colors.view(B, N, 4)
        if need_pts or need_w:
            gc = (g_alpha.view(-1).index_select(0, flat_w)) * opacity.view(-1).index_select(
                0, flat_w >> _PIX_BITS
            )
            if need_w:
                grad_w = torch.zeros(S, dtype=dtype, device=device)
                grad_w.index_add_(0, stroke_w, gc * dcov_dw)
                grad_w = grad_w.view(B, N)
            if need_pts:
                # d distance / d P_k = B_k(t*) (c(t*) - q) / |c(t*) - q|; 0 at distance 0
                pos = d_w > 0
                g_d = torch.where(
                    pos, gc * dcov_dd / torch.where(pos, d_w, torch.ones_like(d_w)), 0.0
                )
                piece_w = piece.index_select(0, win_idx)
                t = torch.addcmul(
                    geo.t0.index_select(0, piece_w),
                    s.index_select(0, win_idx),
                    geo.dt.index_select(0, piece_w),
                )
                vx = rx.index_select(0, win_idx).mul_(g_d)
                vy = ry.index_select(0, win_idx).mul_(g_d)
                # contributions B_k(t) v summed per stroke: eight 1-D index_add_ calls with one
                # shared index beat any single call on a (Cw, 4, 2) block by 5x on CPU
                u = 1.0 - t
                uu, tt = u * u, t * t
                basis = (uu * u, 3.0 * t * uu, 3.0 * tt * u, tt * t)
                acc8 = torch.zeros((8, S), dtype=dtype, device=device)
                for k, b_k in enumerate(basis):
                    acc8[2 * k].index_add_(0, stroke_w, b_k * vx)
                    acc8[2 * k + 1].index_add_(0, stroke_w, b_k * vy)
                grad_pts = acc8.t().contiguous()
                grad_pts = grad_pts.view(B, N, 4, 2)

        # Background: what shows through all the layers.
        grad_bg_color = grad_bg_image = None
        if ctx.needs_input_grad[3] or ctx.needs_input_grad[4]:
            if ctx.bg_kind == "image":
                grad_bg_image = grad_out.clone()
                pix.scatter(grad_bg_image, G * acc.unsqueeze(-1))
            else:
                total = grad_out.sum(dim=(0, 2, 3))
                grad_bg_color = total - G.sum(dim=(0, 1)) + (G * acc.unsqueeze(-1)).sum(dim=(0, 1))
        return grad_pts, grad_w, grad_colors, grad_bg_color, grad_bg_image, None, None

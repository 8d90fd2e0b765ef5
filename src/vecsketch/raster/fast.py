"""The fast rasterizer: a ``torch.autograd.Function`` with a hand-written backward.

Forward, for all strokes of all frames at once:

1. split strokes into simple pieces (:mod:`vecsketch.raster.pieces`) and bin them into 8x8 tiles
   in compositing order (:mod:`vecsketch.raster.binning`);
2. for every (tile, piece) entry, test its 64 pixels against the piece's chord (exact culling:
   a pixel farther than reach + hull deviation cannot be touched) and keep the survivors;
3. for each survivor, find the closest point on the piece by Newton's method from the chord
   projection (a few steps suffice on a simple piece) and its distance;
4. per (tile, stroke) pair and pixel, keep the smallest distance over the stroke's pieces, turn it
   into coverage (:mod:`vecsketch.raster.profile`) and alpha;
5. composite the layers of every tile with "over", looping over *depth* (the most strokes that
   share one tile), each step handling every tile of every frame that has a layer at that depth.

Backward recomputes steps 2-4 (the forward keeps only per-piece and per-pair data, never per
pixel), re-runs the depth loop to get each layer's backdrop (the composite beneath it) and its
transmittance (the product of ``1 - alpha`` above it), and applies

    d out / d alpha_n = T_n (c_n - S_n),   d distance / d P_k = B_k(t*) (c(t*) - q) / |c(t*) - q|,

the latter from the envelope theorem at the closest point t*.
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from vecsketch.bezier import bernstein
from vecsketch.raster.binning import TILE, Bins, bin_pieces, chord_geometry
from vecsketch.raster.pieces import Pieces, make_pieces
from vecsketch.raster.profile import FILTER_RADIUS, coverage, coverage_grads

#: Newton iterations per candidate pixel (from the chord projection, on a simple piece), by dtype:
#: enough to converge to rounding error (the tests compare against the float64 reference).
NEWTON_STEPS = {torch.float32: 4, torch.float64: 6}
#: Entries processed at once (x 64 pixels): bounds transient memory.
CHUNK_ENTRIES = 1 << 14
_PIX = TILE * TILE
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

    Stored column-wise (each row a contiguous (M,) tensor) so that per-candidate gathers are
    cheap ``index_select`` calls and the Newton loop runs on contiguous arrays.
    """

    def __init__(self, pieces: Pieces, reach: torch.Tensor):
        a, e, ee, dev = chord_geometry(pieces.ctrl)
        inv = torch.where(
            ee > 0, 1.0 / torch.where(ee > 0, ee, torch.ones_like(ee)), torch.zeros_like(ee)
        )
        lim = reach[pieces.stroke] + dev + 1e-4
        self.chord = torch.stack((a[:, 0], a[:, 1], e[:, 0], e[:, 1], inv, lim * lim), 1)
        pw = pieces.power()  # (M, 4, 2): a, b, c, d
        # sigma(s) = (c(s) - c(0)) . e / |e|^2: where the piece point c(s) projects on the chord.
        # Strictly increasing on a simple piece (c' . e > 0), from 0 to 1.
        sig = (pw[:, :3] * e[:, None, :]).sum(-1) * inv[:, None]  # (M, 3): s^3, s^2, s coefs
        self.coef = torch.cat((pw.reshape(-1, 8), sig), 1).t().contiguous()  # (11, M)
        self.t0 = pieces.t0
        self.dt = pieces.dt
        self.stroke = pieces.stroke
        self.tight = pieces.tight
        self.any_tight = bool(pieces.tight.any())


class _Cubic:
    """A batch of cubics c(s) - q = ((a s + b) s + c) s - q' (one per candidate), in columns."""

    def __init__(self, ax, ay, bx, by, cx, cy, qx, qy):
        self.ax, self.ay, self.bx, self.by, self.cx, self.cy = ax, ay, bx, by, cx, cy
        self.qx, self.qy = qx, qy  # pixel relative to the piece start c(0)
        self.a3x, self.a3y = 3.0 * ax, 3.0 * ay
        self.a6x, self.a6y = 6.0 * ax, 6.0 * ay
        self.b2x, self.b2y = 2.0 * bx, 2.0 * by

    def subset(self, idx: torch.Tensor) -> _Cubic:
        f = [
            x.index_select(0, idx)
            for x in (self.ax, self.ay, self.bx, self.by, self.cx, self.cy, self.qx, self.qy)
        ]
        return _Cubic(*f)

    def offset(self, s):
        """c(s) - q as (x, y)."""
        px = torch.addcmul(self.cx, torch.addcmul(self.bx, self.ax, s), s).mul_(s).sub_(self.qx)
        py = torch.addcmul(self.cy, torch.addcmul(self.by, self.ay, s), s).mul_(s).sub_(self.qy)
        return px, py

    def newton(self, s, lo, hi, steps: int):
        """Safeguarded Newton on g = (c(s) - q) . c'(s), half the derivative of the squared
        distance: the bracket [lo, hi] shrinks toward the sign change of g (a minimum), and a
        step that leaves it, or meets non-positive curvature, becomes a bisection."""
        for _ in range(steps):
            px, py = self.offset(s)
            vx = torch.addcmul(self.cx, torch.addcmul(self.b2x, self.a3x, s), s)
            vy = torch.addcmul(self.cy, torch.addcmul(self.b2y, self.a3y, s), s)
            g = torch.addcmul(px * vx, py, vy)
            h = torch.addcmul(vx * vx, vy, vy)
            h.addcmul_(px, torch.addcmul(self.b2x, self.a6x, s))
            h.addcmul_(py, torch.addcmul(self.b2y, self.a6y, s))
            up = g > 0
            hi = torch.where(up, s, hi)
            lo = torch.where(up, lo, s)
            step = s - g / h.clamp_min(1e-30)
            ok = (h > 0) & (step >= lo) & (step <= hi)
            # a degenerate piece (c' = 0) has g = 0 and stays where it is
            s = torch.where(ok, step, torch.where(g == 0, s, 0.5 * (lo + hi)))
        return s

    def plain_newton(self, s, steps: int):
        """Unguarded Newton steps (clamped to [0, 1]); returns s and which did not converge."""
        tol = 1e-5 if s.dtype == torch.float32 else 1e-10
        for i in range(steps):
            px, py = self.offset(s)
            vx = torch.addcmul(self.cx, torch.addcmul(self.b2x, self.a3x, s), s)
            vy = torch.addcmul(self.cy, torch.addcmul(self.b2y, self.a3y, s), s)
            g = torch.addcmul(px * vx, py, vy)
            h = torch.addcmul(vx * vx, vy, vy)
            h.addcmul_(px, torch.addcmul(self.b2x, self.a6x, s))
            h.addcmul_(py, torch.addcmul(self.b2y, self.a6y, s))
            convex = h > 0
            new = torch.where(convex, s - g / h.clamp_min(1e-30), s).clamp_(0.0, 1.0)
            if i == steps - 1:
                # converged: a convex point that no longer moves (or rests on an end, downhill)
                moved = (new - s).abs() > tol
                at_end = ((new == 0.0) & (g >= 0)) | ((new == 1.0) & (g <= 0))
                unsure = ~convex | (moved & ~at_end)
            s = new
        return s, unsure

    def dist2(self, s):
        px, py = self.offset(s)
        return torch.addcmul(px * px, py, py)


_TIGHT_SAMPLES = 8


def _tight_search(cub: _Cubic, steps: int):
    """Global search on tight pieces: the best of 9 samples, then Newton in its neighbourhood."""
    grid = torch.linspace(0.0, 1.0, _TIGHT_SAMPLES + 1, dtype=cub.ax.dtype, device=cub.ax.device)
    f = torch.stack([cub.dist2(grid[i].expand_as(cub.ax)) for i in range(_TIGHT_SAMPLES + 1)])
    i = f.argmin(0)
    s = grid[i]
    lo = grid[(i - 1).clamp_min(0)]
    hi = grid[(i + 1).clamp_max(_TIGHT_SAMPLES)]
    return cub.newton(s, lo, hi, steps + 2)


def _candidates(geo: _Geometry, bins: Bins, e0: int, e1: int, height: int, width: int):
    """Surviving (pair, pixel) candidates of entries [e0, e1) and their closest points.

    Returns flat (C,) = pair * 64 + pixel, piece (C,), s (C,) local parameter, rx, ry (C,) the
    vector from the pixel centre to its closest point, and d (C,) its length.
    """
    dtype = geo.coef.dtype
    steps = NEWTON_STEPS[dtype]
    offx, offy = _pixel_offsets(dtype, geo.coef.device)
    pc = bins.entry_piece[e0:e1]
    tile = bins.pair_tile.index_select(0, bins.entry_pair[e0:e1])
    org = torch.stack(
        (bins.tile_x0.index_select(0, tile), bins.tile_y0.index_select(0, tile)), 1
    ).to(dtype)
    ch = geo.chord[pc]
    ax, ay, ex, ey, inv, lim2 = (ch[:, i : i + 1] for i in range(6))
    # chord test on the tile's pixels: exact culling (see binning.chord_geometry)
    rx = offx + (org[:, 0:1] - ax)
    ry = offy + (org[:, 1:2] - ay)
    u = torch.addcmul(rx * ex, ry, ey).mul_(inv).clamp_(0.0, 1.0)
    dx = torch.addcmul(rx, u, ex, value=-1.0)
    dy = torch.addcmul(ry, u, ey, value=-1.0)
    keep = torch.addcmul(dx * dx, dy, dy) <= lim2
    if width % TILE or height % TILE:
        keep &= (org[:, 0:1] + offx < width) & (org[:, 1:2] + offy < height)
    tl, p = keep.nonzero(as_tuple=True)
    u = u[tl, p]
    piece = pc[tl]
    c = [geo.coef[k].index_select(0, piece) for k in range(11)]
    ca_x, ca_y, cb_x, cb_y, cc_x, cc_y, cd_x, cd_y, sa, sb, sc = c
    # Initial guess: the piece point whose chord projection is the pixel's, sigma(s) = u (two
    # Newton steps on the monotone cubic sigma; this absorbs uneven speed along the piece).
    s = u.clone()
    sa3, sb2 = 3.0 * sa, 2.0 * sb
    for _ in range(2):
        val = torch.addcmul(sc, torch.addcmul(sb, sa, s), s).mul_(s).sub_(u)
        der = torch.addcmul(sc, torch.addcmul(sb2, sa3, s), s)
        s = torch.where(der > 0, s - val / der.clamp_min(1e-30), s).clamp_(0.0, 1.0)
    cub = _Cubic(
        ca_x, ca_y, cb_x, cb_y, cc_x, cc_y, org[tl, 0] + offx[p] - cd_x, org[tl, 1] + offy[p] - cd_y
    )
    # Plain Newton converges in a few steps from there on the usual, convex case; candidates it
    # leaves unconverged (a concave stretch, an end reached, slow convergence) get the
    # safeguarded search on [0, 1].
    s, unsure = cub.plain_newton(s, steps)
    ui = unsure.nonzero()[:, 0]
    if ui.numel():
        sub = cub.subset(ui)
        s[ui] = sub.newton(
            s[ui], torch.zeros_like(ui, dtype=dtype), torch.ones_like(ui, dtype=dtype), steps + 2
        )
    d2 = cub.dist2(s)
    if geo.any_tight:
        ti = geo.tight.index_select(0, piece).nonzero()[:, 0]
        if ti.numel():
            sub = cub.subset(ti)
            st = _tight_search(sub, steps)
            d2t = sub.dist2(st)
            better = d2t < d2.index_select(0, ti)
            bi = ti[better]
            s[bi] = st[better]
            d2[bi] = d2t[better]
    # Away from a tight piece the squared distance has at most one interior minimum, so the
    # answer is the search's point or an end of the piece: compare with both ends.
    e0x, e0y = -cub.qx, -cub.qy
    e1x = ca_x + cb_x + cc_x - cub.qx
    e1y = ca_y + cb_y + cc_y - cub.qy
    d2_0 = torch.addcmul(e0x * e0x, e0y, e0y)
    d2_1 = torch.addcmul(e1x * e1x, e1y, e1y)
    use0 = d2_0 < d2
    d2 = torch.where(use0, d2_0, d2)
    use1 = d2_1 < d2
    d2 = torch.where(use1, d2_1, d2)
    s = torch.where(use1, 1.0, torch.where(use0, 0.0, s))
    px, py = cub.offset(s)
    d = d2.sqrt_()
    flat = bins.entry_pair[e0:e1][tl] * _PIX + p
    return flat, piece, s, px, py, d


def _all_candidates(geo, bins, height, width):
    outs = [
        _candidates(
            geo, bins, e0, min(e0 + CHUNK_ENTRIES, bins.entry_piece.shape[0]), height, width
        )
        for e0 in range(0, bins.entry_piece.shape[0], CHUNK_ENTRIES)
    ]
    if not outs:
        z = geo.coef.new_zeros(0)
        zl = bins.entry_pair.new_zeros(0)
        return zl, zl, z, z, z, z
    if len(outs) == 1:
        return outs[0]
    return tuple(torch.cat(x) for x in zip(*outs, strict=True))


class _TilePixels:
    """Where the active tiles' pixels are in the (B, C, H, W) images.

    ``index`` (3, A * 64) flat indices of channels 0, 1, 2 into a contiguous (B, 3, H, W) image
    for the valid pixels, ``valid`` (A * 64,) bool or None when every tile pixel is inside.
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
        """(B, 3, H, W) contiguous -> (A, 64, 3) values at the tile pixels (0 outside the image)."""
        vals = image.reshape(-1).index_select(0, self.index.reshape(-1)).view(3, -1).t()
        if self.valid is not None:
            full = vals.new_zeros((self.count, 3))
            full[self.valid] = vals
            vals = full
        return vals.reshape(-1, _PIX, 3)

    def scatter(self, image: torch.Tensor, values: torch.Tensor) -> None:
        """Write (A, 64, 3) ``values`` into the contiguous (B, 3, H, W) ``image`` in place."""
        v = values.reshape(-1, 3)
        if self.valid is not None:
            v = v[self.valid]
        image.view(-1).index_copy_(0, self.index.reshape(-1), v.t().reshape(-1))


def _composite_forward(bins: Bins, alpha: torch.Tensor, rgb: torch.Tensor, state: torch.Tensor):
    """Over-composite every tile's layers in depth order, in place on ``state`` (A, 64, 3).

    alpha: (P, 64) per pair and pixel; rgb: (P, 3) per pair.
    """
    off = bins.rank_offsets
    for r in range(len(off) - 1):
        sel = bins.rank_order[off[r] : off[r + 1]]
        tl = bins.pair_tile[sel]
        st = state[tl]
        state[tl] = torch.addcmul(st, alpha[sel].unsqueeze(-1), rgb[sel].unsqueeze(1) - st)
    return state


def _background_state(bins, pix, bg_color, bg_image):
    if bg_image is not None:
        return pix.gather(bg_image)
    return bg_color.view(1, 1, 3).expand(bins.num_tiles, _PIX, 3).clone()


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
        pieces = make_pieces(pts, reach)
        bins = bin_pieces(pieces, reach, N, B, height, width)
        geo = _Geometry(pieces, reach)
        flat, piece, _, _, _, d = _all_candidates(geo, bins, height, width)
        # max coverage over a stroke's pieces = coverage of the nearest piece (monotone in d)
        cov = coverage(d, w.index_select(0, geo.stroke.index_select(0, piece)))
        ps = bins.pair_stroke
        alpha = torch.zeros(bins.num_pairs * _PIX, dtype=dtype, device=device)
        alpha.scatter_reduce_(0, flat, cov, reduce="amax", include_self=True)
        alpha = alpha.view(-1, _PIX).mul_(col[ps, 3:4])
        pix = _TilePixels(bins, height, width)
        if bg_image is not None:
            bg_image = bg_image.contiguous()
            out = bg_image.clone()
        else:
            out = bg_color.view(1, 3, 1, 1).expand(B, 3, height, width).contiguous()
        state = _background_state(bins, pix, bg_color, bg_image)
        _composite_forward(bins, alpha, col[ps, :3], state)
        pix.scatter(out, state)
        ctx.bins = bins
        ctx.pieces = pieces
        ctx.shape = (B, N, height, width)
        ctx.bg_kind = "image" if bg_image is not None else "color"
        ctx.save_for_backward(points, widths, colors, bg_color if bg_image is None else bg_image)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        points, widths, colors, bg = ctx.saved_tensors
        bins: Bins = ctx.bins
        pieces: Pieces = ctx.pieces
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
        geo = _Geometry(pieces, reach)
        flat, piece, s, rx, ry, d = _all_candidates(geo, bins, height, width)
        dd = torch.full((P * _PIX,), _FAR, dtype=dtype, device=device)
        dd.scatter_reduce_(0, flat, d, reduce="amin", include_self=True)
        stroke = geo.stroke.index_select(0, piece)
        win = (d == dd.index_select(0, flat)) & (d < reach.index_select(0, stroke))
        cand = torch.arange(flat.shape[0], device=device)
        first = torch.full((P * _PIX,), flat.shape[0], dtype=torch.long, device=device)
        first.scatter_reduce_(0, flat[win], cand[win], reduce="amin", include_self=True)
        win &= first.index_select(0, flat) == cand
        win_idx = win.nonzero()[:, 0]
        flat_w = flat.index_select(0, win_idx)
        stroke_w = stroke.index_select(0, win_idx)
        d_w = d.index_select(0, win_idx)
        cov_w, dcov_dd, dcov_dw = coverage_grads(d_w, w.index_select(0, stroke_w))
        cov = torch.zeros(P * _PIX, dtype=dtype, device=device)
        cov.index_copy_(0, flat_w, cov_w)
        cov = cov.view(P, _PIX)
        alpha = cov * opacity

        pix = _TilePixels(bins, height, width)
        grad_out = grad_out.contiguous()
        G = pix.gather(grad_out)  # (A, 64, 3)
        off = bins.rank_offsets
        # Transmittance above every layer: the depth loop run backwards.
        trans = torch.empty((P, _PIX), dtype=dtype, device=device)
        acc = torch.ones((bins.num_tiles, _PIX), dtype=dtype, device=device)
        for r in range(len(off) - 2, -1, -1):
            sel = bins.rank_order[off[r] : off[r + 1]]
            tl = bins.pair_tile[sel]
            at = acc[tl]
            trans[sel] = at
            acc[tl] = at * (1.0 - alpha[sel])
        # Backdrop of every layer (the composite beneath it): the depth loop run forwards.
        state = _background_state(
            bins,
            pix,
            bg if ctx.bg_kind == "color" else None,
            bg.contiguous() if ctx.bg_kind == "image" else None,
        )
        g_alpha = torch.empty((P, _PIX), dtype=dtype, device=device)
        g_rgb = torch.empty((P, 3), dtype=dtype, device=device)
        for r in range(len(off) - 1):
            sel = bins.rank_order[off[r] : off[r + 1]]
            tl = bins.pair_tile[sel]
            st = state[tl]
            gt = G[tl]
            diff = rgb[sel].unsqueeze(1) - st
            t_r = trans[sel]
            a_r = alpha[sel]
            g_alpha[sel] = (gt * diff).sum(-1) * t_r
            g_rgb[sel] = (gt * (a_r * t_r).unsqueeze(-1)).sum(1)
            state[tl] = torch.addcmul(st, a_r.unsqueeze(-1), diff)

        grad_colors = grad_w = grad_pts = None
        if need_col:
            g_opacity = (g_alpha * cov).sum(1, keepdim=True)
            grad_colors = torch.zeros((S, 4), dtype=dtype, device=device)
            grad_colors.index_add_(0, ps, torch.cat((g_rgb, g_opacity), 1))
            grad_colors = grad_colors.view(B, N, 4)
        if need_pts or need_w:
            gc = (g_alpha.view(-1).index_select(0, flat_w)) * opacity.view(-1).index_select(
                0, flat_w // _PIX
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
                vec = torch.stack((rx.index_select(0, win_idx), ry.index_select(0, win_idx)), -1)
                vec = vec * g_d[:, None]
                grad_pts = torch.zeros((S, 4, 2), dtype=dtype, device=device)
                grad_pts.index_add_(0, stroke_w, bernstein(t)[:, :, None] * vec[:, None, :])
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

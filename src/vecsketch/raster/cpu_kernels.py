"""The compiled CPU path: the fast path's maths as numba kernels, one 4x4 tile at a time.

On CPU the tensor-at-a-time fast path (:mod:`vecsketch.raster.fast`) spends most of its time in
the overhead of ~1,000 small tensor calls and in memory traffic between them. Numba compiles
plain Python loops to machine code at first use (LLVM through pip wheels: no C compiler), so
here the same steps run as loops over tiles, entries and pixels that keep everything in
registers and caches (the search over a tile's 16 pixels in SIMD lanes):

1. ``_split_strokes``: per stroke, the clip to the spans that can touch the canvas, the uniform
   split by control-polygon length and the halving of non-simple pieces (same tests, constants
   and rules as :mod:`vecsketch.raster.pieces`), emitting each piece's geometry row: chord, hull
   deviation, power-basis coefficients, chord-projection cubic, tight flag and bounding box;
2. ``_bin_pieces``: a counting sort of (tile, piece) entries by tile; pieces come out in stroke
   order, so a stable sort leaves each tile's entries in compositing order;
3. ``_forward``: per tile and pixel, the nearest point on each entry's piece (chord culling,
   Newton from the chord projection, the sampled search on tight or unconverged candidates, the
   ends), the smallest distance per stroke, coverage, and "over" compositing;
4. ``_backward``: the same sweep again (nothing per pixel is kept), recording the layers of one
   pixel at a time, then the reverse sweep for transmittance and the hand-written gradients.

Geometry is computed in float64 whatever the input dtype (scalar float64 costs what float32
does); images stay in the input dtype. Import this module lazily: importing numba takes ~0.5 s.
"""

from __future__ import annotations

import contextlib
import math

import numba
import numpy as np
import torch
from numba import njit, prange
from torch.autograd.function import once_differentiable

from vecsketch.raster import pieces
from vecsketch.raster.binning import TILE, TILE_CENTRE_RADIUS
from vecsketch.raster.fast import (
    CULL_SLACK,
    MIN_CURVATURE,
    MIN_SIGMA_SLOPE,
    SEARCH_SAMPLES,
    SIGMA_STEPS,
    background_canvas,
)
from vecsketch.raster.pieces import (
    CONE_COS,
    MAX_CLIP_DEPTH,
    MAX_DEPTH,
    MAX_INITIAL_PIECES,
    PIECE_LENGTH,
    TIGHT_MARGIN,
    TIGHT_SAMPLES,
    ZERO_STEP,
)
from vecsketch.raster.profile import FILTER_RADIUS, TAIL_BREAKS, TAIL_SCALE

# numba freezes these imported constants and rules into its cache, which it keys on this file
# only: after editing them in their own modules, touch this file (docs/rasterizer.md).
assert TILE == 4  # the kernels address a tile's pixel i as (i & 3, i >> 2)
_R = FILTER_RADIUS
_B1, _B2, _B3 = TAIL_BREAKS
_NEWTON = 4  # plain Newton steps; a candidate still moving after them gets the sampled search
_SEARCH = 40  # most bracketed Newton steps after the sampled search (it stops on convergence)
_TOL = 1e-12

# columns of a piece's geometry row
_AX, _AY, _EX, _EY, _INV, _LIM2 = 0, 1, 2, 3, 4, 5  # chord start, vector, 1/|e|^2, pixel test
_PAX, _PAY, _PBX, _PBY, _PCX, _PCY = 6, 7, 8, 9, 10, 11  # c(s) - c(0) = ((A s + B) s + C) s
_SA, _SB, _SC = 12, 13, 14  # sigma(s) = (c(s) - c(0)) . e / |e|^2 = ((sa s + sb) s + sc) s
_TIGHT, _T0, _DT, _DEV = 15, 16, 17, 18
_X0, _Y0, _X1, _Y1 = 19, 20, 21, 22  # bounding box of the control points
NGEO = 23

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}
_PAR = dict(_JIT, parallel=True)
_CHUNKS = 256  # tile ranges handed to threads (more than threads: strokes cluster)
_NSLOT = 13  # gradient slot: points (8), width, colour (4)

# the rules pieces.py defines for tensors, compiled as they are
_is_dot = njit(**_JIT)(pieces.is_dot)
_box_meets_canvas = njit(**_JIT)(pieces.box_meets_canvas)
_box_within = njit(**_JIT)(pieces.box_within)
_clip_margin = njit(**_JIT)(pieces.clip_margin)


@njit(**_JIT)
def _blossom(P, u1, u2, u3, out, k):
    """out[k] = the blossom of the cubic P (4, 2) at (u1, u2, u3) (de Casteljau, one parameter
    per level): the control points of P on [a, b] are the blossoms at (a,a,a), (a,a,b), (a,b,b),
    (b,b,b)."""
    for c in range(2):
        p0, p1, p2, p3 = P[0, c], P[1, c], P[2, c], P[3, c]
        q0 = p0 + u1 * (p1 - p0)
        q1 = p1 + u1 * (p2 - p1)
        q2 = p2 + u1 * (p3 - p2)
        r0 = q0 + u2 * (q1 - q0)
        r1 = q1 + u2 * (q2 - q1)
        out[k, c] = r0 + u3 * (r1 - r0)


@njit(**_JIT)
def _needs_split(C, max_len):
    """:func:`vecsketch.raster.pieces._needs_split` for one piece C (4, 2)."""
    ex = C[3, 0] - C[0, 0]
    ey = C[3, 1] - C[0, 1]
    en = math.sqrt(ex * ex + ey * ey)
    size = 0.0
    for k in range(4):
        size = max(size, abs(C[k, 0]), abs(C[k, 1]))
    scale = size + 1.0
    poly = 0.0
    in_cone = True
    for k in range(3):
        hx = C[k + 1, 0] - C[k, 0]
        hy = C[k + 1, 1] - C[k, 1]
        hn = math.sqrt(hx * hx + hy * hy)
        poly += hn
        if not (hx * ex + hy * ey >= CONE_COS * hn * en or hn <= ZERO_STEP * scale):
            in_cone = False
    if _is_dot(poly, size):
        return False
    simple = in_cone and en > 0
    return (not simple) or poly > max_len


@njit(**_JIT)
def _emit(geo, n, C, t0, dt, reach, non_simple):
    """Write the geometry row of piece C (4, 2) at geo[n]."""
    ax, ay = C[0, 0], C[0, 1]
    ex, ey = C[3, 0] - ax, C[3, 1] - ay
    ee = ex * ex + ey * ey
    safe = ee if ee > 0 else 1.0
    inv = 1.0 / ee if ee > 0 else 0.0
    dev = 0.0
    for k in (1, 2):
        rx, ry = C[k, 0] - ax, C[k, 1] - ay
        u = min(max((rx * ex + ry * ey) / safe, 0.0), 1.0)
        ox, oy = rx - u * ex, ry - u * ey
        dev = max(dev, math.sqrt(ox * ox + oy * oy))
    lim = reach + dev + CULL_SLACK
    g = geo[n]
    g[_AX], g[_AY], g[_EX], g[_EY], g[_INV], g[_LIM2] = ax, ay, ex, ey, inv, lim * lim
    g[_DEV] = dev
    # power basis: a = -P0 + 3 P1 - 3 P2 + P3, b = 3 P0 - 6 P1 + 3 P2, c = 3 (P1 - P0)
    for c in range(2):
        p0, p1, p2, p3 = C[0, c], C[1, c], C[2, c], C[3, c]
        g[_PAX + c] = -p0 + 3.0 * p1 - 3.0 * p2 + p3
        g[_PBX + c] = 3.0 * p0 - 6.0 * p1 + 3.0 * p2
        g[_PCX + c] = 3.0 * (p1 - p0)
    g[_SA] = (g[_PAX] * ex + g[_PAY] * ey) * inv
    g[_SB] = (g[_PBX] * ex + g[_PBY] * ey) * inv
    g[_SC] = (g[_PCX] * ex + g[_PCY] * ey) * inv
    # tight (pieces._tight): curvature sampled at TIGHT_SAMPLES points, margin TIGHT_MARGIN
    bent = False
    for i in range(TIGHT_SAMPLES):
        t = i / (TIGHT_SAMPLES - 1)
        d1x = (3.0 * g[_PAX] * t + 2.0 * g[_PBX]) * t + g[_PCX]
        d1y = (3.0 * g[_PAY] * t + 2.0 * g[_PBY]) * t + g[_PCY]
        d2x = 6.0 * g[_PAX] * t + 2.0 * g[_PBX]
        d2y = 6.0 * g[_PAY] * t + 2.0 * g[_PBY]
        cross = abs(d1x * d2y - d1y * d2x)
        sp2 = d1x * d1x + d1y * d1y
        if cross > 0 and TIGHT_MARGIN * reach * cross >= sp2 * math.sqrt(sp2):
            bent = True
    poly = 0.0
    scale = 0.0
    for k in range(4):
        scale = max(scale, abs(C[k, 0]), abs(C[k, 1]))
    for k in range(3):
        hx, hy = C[k + 1, 0] - C[k, 0], C[k + 1, 1] - C[k, 1]
        poly += math.sqrt(hx * hx + hy * hy)
    g[_TIGHT] = 1.0 if ((bent or non_simple) and not _is_dot(poly, scale)) else 0.0
    g[_T0], g[_DT] = t0, dt
    g[_X0] = min(C[0, 0], C[1, 0], C[2, 0], C[3, 0])
    g[_X1] = max(C[0, 0], C[1, 0], C[2, 0], C[3, 0])
    g[_Y0] = min(C[0, 1], C[1, 1], C[2, 1], C[3, 1])
    g[_Y1] = max(C[0, 1], C[1, 1], C[2, 1], C[3, 1])


@njit(**_JIT)
def _halve(C, L, R):
    """De Casteljau halves of C (4, 2) into L and R (midpoints as in pieces._halves: a/2 + b/2,
    which never overflows)."""
    for c in range(2):
        p0, p1, p2, p3 = C[0, c], C[1, c], C[2, c], C[3, c]
        m01, m12, m23 = 0.5 * p0 + 0.5 * p1, 0.5 * p1 + 0.5 * p2, 0.5 * p2 + 0.5 * p3
        m012, m123 = 0.5 * m01 + 0.5 * m12, 0.5 * m12 + 0.5 * m23
        mid = 0.5 * m012 + 0.5 * m123
        L[0, c], L[1, c], L[2, c], L[3, c] = p0, m01, m012, mid
        R[0, c], R[1, c], R[2, c], R[3, c] = mid, m123, m23, p3


@njit(**_JIT)
def _grow(geo, stroke, n):
    g2 = np.empty((2 * n, geo.shape[1]))
    g2[:n] = geo[:n]
    s2 = np.empty(2 * n, np.int64)
    s2[:n] = stroke[:n]
    return g2, s2


@njit(**_JIT)
def _box(C):
    """(lox, loy, hix, hiy): the box of the control points C (4, 2)."""
    return (
        min(C[0, 0], C[1, 0], C[2, 0], C[3, 0]),
        min(C[0, 1], C[1, 1], C[2, 1], C[3, 1]),
        max(C[0, 0], C[1, 0], C[2, 0], C[3, 0]),
        max(C[0, 1], C[1, 1], C[2, 1], C[3, 1]),
    )


@njit(**_JIT)
def _clip(P, r, height, width, stack_c, stack_t, spans_c, spans_t):
    """:func:`vecsketch.raster.pieces.clip_strokes` for one stroke P (4, 2) of reach r that does
    not lie within the clip margin: its spans in parameter order, as (spans_c (K, 4, 2),
    spans_t (K, 2) rows (t0, dt), K), the span buffers grown when short. stack_c
    (MAX_CLIP_DEPTH + 2, 4, 2) and stack_t (MAX_CLIP_DEPTH + 2, 2) are scratch for the
    depth-first halving."""
    margin = _clip_margin(r, height, width)
    C = np.empty((4, 2))
    stack_c[0] = P
    stack_t[0, 0], stack_t[0, 1] = 0.0, 0.0  # (t0, depth)
    k = 0
    top = 1
    while top > 0:
        top -= 1
        C[:] = stack_c[top]
        t0, depth = stack_t[top, 0], int(stack_t[top, 1])
        dt = 0.5**depth
        lox, loy, hix, hiy = _box(C)
        if not _box_meets_canvas(lox - r, loy - r, hix + r, hiy + r, height, width):
            continue
        if depth < MAX_CLIP_DEPTH and not _box_within(lox, loy, hix, hiy, margin, height, width):
            # de Casteljau halves; the right one goes below the left, which pops first
            _halve(C, stack_c[top + 1], stack_c[top])
            stack_t[top, 0], stack_t[top + 1, 0] = t0 + 0.5 * dt, t0
            stack_t[top, 1] = stack_t[top + 1, 1] = depth + 1
            top += 2
            continue
        if k == spans_c.shape[0]:
            grown_c = np.empty((2 * k, 4, 2))
            grown_c[:k] = spans_c
            grown_t = np.empty((2 * k, 2))
            grown_t[:k] = spans_t
            spans_c, spans_t = grown_c, grown_t
        spans_c[k] = C
        spans_t[k, 0], spans_t[k, 1] = t0, dt
        k += 1
    return spans_c, spans_t, k


@njit(**_JIT)
def _split_strokes(points, reach, height, width):
    """Simple pieces of all strokes on a height x width canvas.

    points: (S, 4, 2) float64; reach: (S,) float64. Returns geo (M, NGEO) float64 and stroke
    (M,) int64, pieces in stroke order (and by parameter within a stroke). Strokes reaching
    far beyond the canvas are first cut down to their spans that can touch it (:func:`_clip`).
    """
    S = points.shape[0]
    cap = 16 * S + 64  # grown by doubling when short
    geo = np.empty((cap, NGEO))
    stroke = np.empty(cap, np.int64)
    n = 0
    depth_cap = MAX_DEPTH + 2
    st_c = np.empty((depth_cap, 4, 2))
    st_t = np.empty(depth_cap)
    st_d = np.empty(depth_cap, np.int64)
    C = np.empty((4, 2))
    clip_c = np.empty((MAX_CLIP_DEPTH + 2, 4, 2))
    clip_t = np.empty((MAX_CLIP_DEPTH + 2, 2))
    spans_c = np.empty((8, 4, 2))
    spans_t = np.empty((8, 2))  # rows (t0, dt): the span is the stroke over [t0, t0 + dt]
    for i in range(S):
        P = points[i]
        lox, loy, hix, hiy = _box(P)
        if _box_within(lox, loy, hix, hiy, _clip_margin(reach[i], height, width), height, width):
            spans_c[0] = P
            spans_t[0, 0], spans_t[0, 1] = 0.0, 1.0
            num_spans = 1
        else:
            spans_c, spans_t, num_spans = _clip(
                P, reach[i], height, width, clip_c, clip_t, spans_c, spans_t
            )
        for q in range(num_spans):
            Q = spans_c[q]
            span_t0, span_dt = spans_t[q, 0], spans_t[q, 1]
            poly = 0.0
            for k in range(3):
                hx, hy = Q[k + 1, 0] - Q[k, 0], Q[k + 1, 1] - Q[k, 1]
                poly += math.sqrt(hx * hx + hy * hy)
            # clamp before the integer conversion (math.ceil gives an int64)
            m = max(math.ceil(min(poly / PIECE_LENGTH, MAX_INITIAL_PIECES)), 1)
            base_dt = span_dt / m
            for j in range(m):
                a = j / m
                b = a + 1.0 / m
                _blossom(Q, a, a, a, st_c[0], 0)
                _blossom(Q, a, a, b, st_c[0], 1)
                _blossom(Q, a, b, b, st_c[0], 2)
                _blossom(Q, b, b, b, st_c[0], 3)
                st_t[0] = span_t0 + span_dt * a
                st_d[0] = 0
                top = 1
                while top > 0:
                    top -= 1
                    for k in range(4):
                        C[k, 0], C[k, 1] = st_c[top, k, 0], st_c[top, k, 1]
                    t0 = st_t[top]
                    depth = st_d[top]
                    dt = base_dt * 0.5**depth
                    split = _needs_split(C, 2.0 * PIECE_LENGTH)
                    if split and depth < MAX_DEPTH:
                        # de Casteljau halves; the right one goes below the left, which pops first
                        _halve(C, st_c[top + 1], st_c[top])
                        st_t[top], st_t[top + 1] = t0 + 0.5 * dt, t0
                        st_d[top] = st_d[top + 1] = depth + 1
                        top += 2
                        continue
                    if n == geo.shape[0]:
                        geo, stroke = _grow(geo, stroke, n)
                    non_simple = split and _needs_split(C, np.inf)
                    _emit(geo, n, C, t0, dt, reach[i], non_simple)
                    stroke[n] = i
                    n += 1
    return geo[:n].copy(), stroke[:n].copy()


@njit(**_JIT)
def _pixel_span(lo, hi, n):
    """(j0, j1): the pixels j in [0, n) whose centre j + 0.5 lies in [lo, hi] (j1 < j0 if
    none). Clamped before the integer conversion: math.ceil and floor give int64s, which
    overflow beyond 9.2e18."""
    j0 = max(math.ceil(min(max(lo - 0.5, -1.0), n - 1.0)), 0)
    j1 = min(math.floor(min(max(hi - 0.5, -1.0), n - 1.0)), n - 1)
    return j0, j1


@njit(**_JIT)
def _tile_range(g, r, height, width):
    """Tile range (tx0, ty0, tx1, ty1) a piece's box grown by r can touch; tx1 < tx0 if none."""
    lox, hix = g[_X0] - r, g[_X1] + r
    loy, hiy = g[_Y0] - r, g[_Y1] + r
    if not _box_meets_canvas(lox, loy, hix, hiy, height, width):
        return 0, 0, -1, -1
    jx0, jx1 = _pixel_span(lox, hix, width)
    jy0, jy1 = _pixel_span(loy, hiy, height)
    if jx1 < jx0 or jy1 < jy0:
        return 0, 0, -1, -1
    return jx0 // TILE, jy0 // TILE, jx1 // TILE, jy1 // TILE


@njit(**_JIT)
def _tile_reachable(g, r, tx, ty):
    """Whether the tile's centre is within reach + hull deviation + half diagonal of the chord."""
    lim = r + g[_DEV] + TILE_CENTRE_RADIUS
    cx = (tx + 0.5) * TILE - g[_AX]
    cy = (ty + 0.5) * TILE - g[_AY]
    u = min(max((cx * g[_EX] + cy * g[_EY]) * g[_INV], 0.0), 1.0)
    dx, dy = cx - u * g[_EX], cy - u * g[_EY]
    return dx * dx + dy * dy <= lim * lim


@njit(**_JIT)
def _bin_pieces(geo, stroke, reach, num_strokes, batch, height, width):
    """Entries (tile, piece) by a stable counting sort on the tile.

    Tiles are numbered b * (TY * TX) + ty * TX + tx. Returns tile_start (T + 1,) int64 (the
    entries of tile k are entry_piece[tile_start[k]:tile_start[k + 1]], in stroke order) and
    entry_piece (E,) int64.
    """
    tx_count = (width + TILE - 1) // TILE
    ty_count = (height + TILE - 1) // TILE
    per_frame = tx_count * ty_count
    T = batch * per_frame
    count = np.zeros(T + 1, np.int64)
    M = geo.shape[0]
    for p in range(M):
        g = geo[p]
        r = reach[stroke[p]]
        base = (stroke[p] // num_strokes) * per_frame
        tx0, ty0, tx1, ty1 = _tile_range(g, r, height, width)
        for ty in range(ty0, ty1 + 1):
            for tx in range(tx0, tx1 + 1):
                if _tile_reachable(g, r, tx, ty):
                    count[base + ty * tx_count + tx + 1] += 1
    for k in range(T):
        count[k + 1] += count[k]
    entry = np.empty(count[T], np.int64)
    fill = count[:T].copy()
    for p in range(M):
        g = geo[p]
        r = reach[stroke[p]]
        base = (stroke[p] // num_strokes) * per_frame
        tx0, ty0, tx1, ty1 = _tile_range(g, r, height, width)
        for ty in range(ty0, ty1 + 1):
            for tx in range(tx0, tx1 + 1):
                if _tile_reachable(g, r, tx, ty):
                    k = base + ty * tx_count + tx
                    entry[fill[k]] = p
                    fill[k] += 1
    return count, entry


# The search works on scalars loaded once per candidate: indexing a row view of the piece table
# in the inner loop costs a reference-count update per call, several times the arithmetic.


@njit(**_JIT)
def _g_h(ax, ay, bx, by, cx, cy, rx, ry, s):
    """Half the first and second derivatives of |c(s) - q|^2, with c(s) - c(0) = ((A s + B) s
    + C) s and r = q - c(0)."""
    px = ((ax * s + bx) * s + cx) * s - rx
    py = ((ay * s + by) * s + cy) * s - ry
    vx = (3.0 * ax * s + 2.0 * bx) * s + cx
    vy = (3.0 * ay * s + 2.0 * by) * s + cy
    wx = 6.0 * ax * s + 2.0 * bx
    wy = 6.0 * ay * s + 2.0 * by
    return px * vx + py * vy, vx * vx + vy * vy + px * wx + py * wy


@njit(**_JIT)
def _d2_at(ax, ay, bx, by, cx, cy, rx, ry, s):
    px = ((ax * s + bx) * s + cx) * s - rx
    py = ((ay * s + by) * s + cy) * s - ry
    return px * px + py * py


@njit(**_JIT)
def _sampled_search(ax, ay, bx, by, cx, cy, rx, ry):
    """The best of evenly spaced samples, then bracketed Newton between its neighbours."""
    k = SEARCH_SAMPLES - 1
    best, bi = np.inf, 0
    for i in range(SEARCH_SAMPLES):
        d2 = _d2_at(ax, ay, bx, by, cx, cy, rx, ry, i / k)
        if d2 < best:
            best, bi = d2, i
    s = bi / k
    lo = max(s - 1.0 / k, 0.0)
    hi = min(s + 1.0 / k, 1.0)
    for _ in range(_SEARCH):
        gd, h = _g_h(ax, ay, bx, by, cx, cy, rx, ry, s)
        if gd == 0:  # at the minimum, or a degenerate piece (c' = 0): stays where it is
            break
        if gd > 0:
            hi = s
        else:
            lo = s
        step = s - gd / max(h, MIN_CURVATURE)
        if h > 0 and lo <= step <= hi:
            moved = abs(step - s)
            s = step
            if moved <= _TOL:
                break
        else:
            s = 0.5 * (lo + hi)
    return s


@njit(**_JIT)
def _tail(x):
    """(0.5 - K(-|x|), k(|x|)) of the profile's kernel (profile._tail, one value)."""
    z = -min(abs(x), _R)
    t = z + _R
    pdf = t * t
    cdf = pdf * t
    for b in (_B1, _B2, _B3):
        t = max(z - b, 0.0)
        pdf -= t * t
        cdf -= t * t * t
    return 0.5 - TAIL_SCALE * cdf, 3.0 * TAIL_SCALE * pdf


@njit(**_JIT)
def _sign(x):
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


@njit(**_JIT)
def _coverage(d, w):
    """(coverage, d cov / d d, d cov / d w): K(d + w/2) - K(d - w/2) and its derivatives."""
    x0, x1 = d + 0.5 * w, d - 0.5 * w
    c0, k0 = _tail(x0)
    c1, k1 = _tail(x1)
    cov = min(max(_sign(x0) * c0 - _sign(x1) * c1, 0.0), 1.0)
    return cov, k0 - k1, 0.5 * (k0 + k1)


_PIX = TILE * TILE
_LANES = 7  # rows of the search's (_LANES, 16) scratch


@njit(**_JIT)
def _clamp01(x):
    # explicit selects: the min/max builtins carry NaN handling the search does not need
    return 0.0 if x < 0.0 else (1.0 if x > 1.0 else x)


@njit(**_JIT)
def _entry_distances(geo, p, x0, y0, lanes, d2_out, s_out):
    """Squared distances (16,) from the pixel centres of the tile at (x0, y0) to piece p, and
    the local parameters of the closest points; inf where the chord test culls the pixel.

    The survivors run a fixed number of Newton steps side by side (no data-dependent branch:
    independent lanes keep the CPU's pipelines full, where a per-pixel early exit left it
    waiting on one dependency chain at a time); the few left unsure, and those of tight
    pieces, then get the sampled search one by one. lanes: (_LANES, 16) float64 scratch
    (no bounds checks in compiled code: it must be that big).
    """
    ax0, ay0 = geo[p, _AX], geo[p, _AY]
    ex, ey, inv, lim2 = geo[p, _EX], geo[p, _EY], geo[p, _INV], geo[p, _LIM2]
    k = 0
    for i in range(_PIX):
        rx = x0 + (i & 3) + 0.5 - ax0
        ry = y0 + (i >> 2) + 0.5 - ay0
        u = _clamp01((rx * ex + ry * ey) * inv)
        dx, dy = rx - u * ex, ry - u * ey
        d2_out[i] = np.inf
        if dx * dx + dy * dy <= lim2:
            lanes[0, k] = i
            lanes[1, k] = rx
            lanes[2, k] = ry
            lanes[3, k] = u
            k += 1
    if k == 0:
        return
    ax, ay, bx, by = geo[p, _PAX], geo[p, _PAY], geo[p, _PBX], geo[p, _PBY]
    cx, cy = geo[p, _PCX], geo[p, _PCY]
    sa, sb, sc = geo[p, _SA], geo[p, _SB], geo[p, _SC]
    # One branch-free pass over the survivors (selects only, so that LLVM can vectorise it).
    for j in range(k):
        rx, ry, u = lanes[1, j], lanes[2, j], lanes[3, j]
        # start where the chord projection of the piece point is the pixel's: sigma(s) = u
        s = u
        for _ in range(SIGMA_STEPS):
            val = ((sa * s + sb) * s + sc) * s - u
            der = (3.0 * sa * s + 2.0 * sb) * s + sc
            s = _clamp01(s - val / (der if der > MIN_SIGMA_SLOPE else MIN_SIGMA_SLOPE))
        # plain Newton; where the curvature is negative it steps downhill by |h| instead
        new = s
        h = 1.0
        for _ in range(_NEWTON):
            s = new
            gd, h = _g_h(ax, ay, bx, by, cx, cy, rx, ry, s)
            ah = abs(h)
            new = _clamp01(s - gd / (ah if ah > MIN_CURVATURE else MIN_CURVATURE))
        lanes[4, j] = new
        lanes[5, j] = _d2_at(ax, ay, bx, by, cx, cy, rx, ry, new)
        lanes[6, j] = 1.0 if (h <= 0.0) | (abs(new - s) > _TOL) else 0.0
    tight = geo[p, _TIGHT] > 0.5
    ex1, ey1 = ax + bx + cx, ay + by + cy  # c(1) - c(0)
    for j in range(k):
        rx, ry = lanes[1, j], lanes[2, j]
        s, d2, unsure = lanes[4, j], lanes[5, j], lanes[6, j] > 0.5
        if unsure or tight:
            ss = _sampled_search(ax, ay, bx, by, cx, cy, rx, ry)
            d2s = _d2_at(ax, ay, bx, by, cx, cy, rx, ry, ss)
            # an unconverged Newton point keeps the place only if clearly nearer: near a
            # minimum the distance is flat, and rounding alone may favour the worse parameter
            if d2s < d2 or (unsure and d2s <= d2 * (1.0 + 1e-12)):
                d2, s = d2s, ss
        # away from a tight piece there is at most one interior minimum: compare with the ends
        d2_0 = rx * rx + ry * ry
        fx, fy = ex1 - rx, ey1 - ry
        d2_1 = fx * fx + fy * fy
        if d2_0 < d2:
            d2, s = d2_0, 0.0
        if d2_1 < d2:
            d2, s = d2_1, 1.0
        i = int(lanes[0, j])
        d2_out[i] = d2
        s_out[i] = s


@njit(**_JIT)
def _tile_origin(tile, tx_count, ty_count):
    per_frame = tx_count * ty_count
    b = tile // per_frame
    rem = tile - b * per_frame
    return b, (rem // tx_count) * TILE, (rem % tx_count) * TILE


@njit(**_PAR)
def _forward(geo, stroke, tile_start, entry, widths, colors, reach, out, tx_count, ty_count):
    """Composite every active tile's layers into ``out`` (B, 3, H, W), which holds the
    background on entry. widths, reach: (S,); colors: (S, 4). Tiles are independent: chunks
    of them run in parallel."""
    T = tile_start.shape[0] - 1
    chunks = min(T, _CHUNKS)
    for c in prange(chunks):
        _forward_tiles(
            geo, stroke, tile_start, entry, widths, colors, reach, out, tx_count, ty_count,
            T * c // chunks, T * (c + 1) // chunks,
        )  # fmt: skip


@njit(**_JIT)
def _forward_tiles(
    geo, stroke, tile_start, entry, widths, colors, reach, out, tx_count, ty_count, t0, t1
):
    height, width = out.shape[2], out.shape[3]
    lanes = np.empty((_LANES, _PIX))
    d2 = np.empty(_PIX)
    ss = np.empty(_PIX)
    best = np.empty(_PIX)
    rgb = np.empty((_PIX, 3))
    for tile in range(t0, t1):
        e0, e1 = tile_start[tile], tile_start[tile + 1]
        if e0 == e1:
            continue
        b, y0, x0 = _tile_origin(tile, tx_count, ty_count)
        for i in range(_PIX):
            y, x = min(y0 + (i >> 2), height - 1), min(x0 + (i & 3), width - 1)
            for c in range(3):
                rgb[i, c] = out[b, c, y, x]
        cur = -1
        for e in range(e0, e1 + 1):
            s_id = stroke[entry[e]] if e < e1 else -2
            if s_id != cur:
                if cur >= 0:
                    r2 = reach[cur] * reach[cur]
                    for i in range(_PIX):
                        if best[i] < r2:
                            cov, _, _ = _coverage(math.sqrt(best[i]), widths[cur])
                            a = cov * colors[cur, 3]
                            for c in range(3):
                                rgb[i, c] += a * (colors[cur, c] - rgb[i, c])
                cur = s_id
                best[:] = np.inf
            if e < e1:
                _entry_distances(geo, entry[e], x0, y0, lanes, d2, ss)
                for i in range(_PIX):
                    best[i] = min(best[i], d2[i])
        for i in range(_PIX):
            y, x = y0 + (i >> 2), x0 + (i & 3)
            if y < height and x < width:
                for c in range(3):
                    out[b, c, y, x] = rgb[i, c]


# columns of a pixel's layer record in the backward
_LS, _LA, _LC, _LDD, _LDW, _LR, _LG, _LB, _LT, _LX, _LY, _LD = range(12)


@njit(**_PAR)
def _backward(
    geo,
    stroke,
    tile_start,
    entry,
    widths,
    colors,
    reach,
    bg_color,
    bg_image,
    has_image,
    grad_out,
    grad_bg,
    grad_pts,
    grad_w,
    grad_col,
    tx_count,
    ty_count,
):
    """Gradients of every active pixel, accumulated per stroke.

    bg_color (3,) float64 or bg_image (B, 3, H, W), as ``has_image`` says: the background
    composited over (the other one is a placeholder); grad_out: (B, 3, H, W); grad_bg: (B, 3,
    H, W) holds grad_out on entry and receives, at active pixels, what shows through all the
    layers; grad_pts (S, 4, 2), grad_w (S,), grad_col (S, 4) float64 zeros on entry.

    Chunks of tiles run in parallel, each writing its strokes' gradients to its own slots (the
    j-th stroke of a tile to the tile's j-th entry), summed per stroke afterwards in slot
    order: the result does not depend on the number of threads, and a frame gives the same
    bits alone as in a batch.
    """
    T = tile_start.shape[0] - 1
    E = entry.shape[0]
    slots = np.zeros((E, _NSLOT))
    slot_stroke = np.full(E, -1, np.int64)
    chunks = min(T, _CHUNKS)
    for c in prange(chunks):
        _backward_tiles(
            geo, stroke, tile_start, entry, widths, colors, reach, bg_color, bg_image,
            has_image, grad_out, grad_bg, slots, slot_stroke, tx_count, ty_count,
            T * c // chunks, T * (c + 1) // chunks,
        )  # fmt: skip
    for e in range(E):
        k = slot_stroke[e]
        if k < 0:
            continue
        for j in range(4):
            for c in range(2):
                grad_pts[k, j, c] += slots[e, 2 * j + c]
        grad_w[k] += slots[e, 8]
        for c in range(4):
            grad_col[k, c] += slots[e, 9 + c]


@njit(**_JIT)
def _backward_tiles(
    geo,
    stroke,
    tile_start,
    entry,
    widths,
    colors,
    reach,
    bg_color,
    bg_image,
    has_image,
    grad_out,
    grad_bg,
    slots,
    slot_stroke,
    tx_count,
    ty_count,
    t0,
    t1,
):
    height, width = grad_out.shape[2], grad_out.shape[3]
    most = 1
    for tile in range(t0, t1):
        most = max(most, tile_start[tile + 1] - tile_start[tile])
    layers = np.empty((_PIX, most, 12))
    count = np.zeros(_PIX, np.int64)
    lanes = np.empty((_LANES, _PIX))
    d2 = np.empty(_PIX)
    ss = np.empty(_PIX)
    best = np.empty(_PIX)
    best_s = np.empty(_PIX)
    best_p = np.empty(_PIX, np.int64)
    rgb = np.empty((_PIX, 3))
    for tile in range(t0, t1):
        e0, e1 = tile_start[tile], tile_start[tile + 1]
        if e0 == e1:
            continue
        b, y0, x0 = _tile_origin(tile, tx_count, ty_count)
        for i in range(_PIX):
            if has_image:
                y, x = min(y0 + (i >> 2), height - 1), min(x0 + (i & 3), width - 1)
                for c in range(3):
                    rgb[i, c] = bg_image[b, c, y, x]
            else:
                for c in range(3):
                    rgb[i, c] = bg_color[c]
        count[:] = 0
        cur = -1
        slot = e0 - 1
        for e in range(e0, e1 + 1):
            s_id = stroke[entry[e]] if e < e1 else -2
            if s_id != cur:
                if cur >= 0:
                    r2 = reach[cur] * reach[cur]
                    for i in range(_PIX):
                        if best[i] >= r2:
                            continue
                        d = math.sqrt(best[i])
                        cov, dcd, dcw = _coverage(d, widths[cur])
                        a = cov * colors[cur, 3]
                        n = count[i]
                        count[i] = n + 1
                        q, s = best_p[i], best_s[i]
                        px = ((geo[q, _PAX] * s + geo[q, _PBX]) * s + geo[q, _PCX]) * s
                        py = ((geo[q, _PAY] * s + geo[q, _PBY]) * s + geo[q, _PCY]) * s
                        layers[i, n, _LS] = slot
                        layers[i, n, _LA] = a
                        layers[i, n, _LC] = cov
                        layers[i, n, _LDD] = dcd
                        layers[i, n, _LDW] = dcw
                        layers[i, n, _LR] = rgb[i, 0]
                        layers[i, n, _LG] = rgb[i, 1]
                        layers[i, n, _LB] = rgb[i, 2]
                        layers[i, n, _LT] = geo[q, _T0] + s * geo[q, _DT]
                        layers[i, n, _LX] = px + geo[q, _AX] - (x0 + (i & 3) + 0.5)
                        layers[i, n, _LY] = py + geo[q, _AY] - (y0 + (i >> 2) + 0.5)
                        layers[i, n, _LD] = d
                        for c in range(3):
                            rgb[i, c] += a * (colors[cur, c] - rgb[i, c])
                cur = s_id
                slot += 1
                if e < e1:
                    slot_stroke[slot] = cur
                best[:] = np.inf
            if e < e1:
                p = entry[e]
                _entry_distances(geo, p, x0, y0, lanes, d2, ss)
                for i in range(_PIX):
                    if d2[i] < best[i]:  # ties: the first piece wins
                        best[i], best_s[i], best_p[i] = d2[i], ss[i], p
        for i in range(_PIX):
            y, x = y0 + (i >> 2), x0 + (i & 3)
            if y >= height or x >= width:
                continue
            gr, gg, gb = grad_out[b, 0, y, x], grad_out[b, 1, y, x], grad_out[b, 2, y, x]
            trans = 1.0
            for j in range(count[i] - 1, -1, -1):
                q = int(layers[i, j, _LS])
                k = slot_stroke[q]
                a = layers[i, j, _LA]
                # d out / d alpha = T (c - S), S the backdrop beneath the layer
                g_alpha = trans * (
                    gr * (colors[k, 0] - layers[i, j, _LR])
                    + gg * (colors[k, 1] - layers[i, j, _LG])
                    + gb * (colors[k, 2] - layers[i, j, _LB])
                )
                at = a * trans
                slots[q, 9] += gr * at
                slots[q, 10] += gg * at
                slots[q, 11] += gb * at
                slots[q, 12] += g_alpha * layers[i, j, _LC]
                gc = g_alpha * colors[k, 3]
                slots[q, 8] += gc * layers[i, j, _LDW]
                d = layers[i, j, _LD]
                if d > 0:
                    # d distance / d P_j = B_j(t*) (c(t*) - q) / |c(t*) - q|
                    g_d = gc * layers[i, j, _LDD] / d
                    vx, vy = layers[i, j, _LX] * g_d, layers[i, j, _LY] * g_d
                    t = layers[i, j, _LT]
                    u = 1.0 - t
                    b0, b1, b2, b3 = u * u * u, 3.0 * t * u * u, 3.0 * t * t * u, t * t * t
                    slots[q, 0] += b0 * vx
                    slots[q, 1] += b0 * vy
                    slots[q, 2] += b1 * vx
                    slots[q, 3] += b1 * vy
                    slots[q, 4] += b2 * vx
                    slots[q, 5] += b2 * vy
                    slots[q, 6] += b3 * vx
                    slots[q, 7] += b3 * vy
                trans *= 1.0 - a
            grad_bg[b, 0, y, x] = gr * trans
            grad_bg[b, 1, y, x] = gg * trans
            grad_bg[b, 2, y, x] = gb * trans


_NP_DTYPE = {torch.float32: np.float32, torch.float64: np.float64}


@contextlib.contextmanager
def _torch_threads():
    """Run the parallel kernels on as many threads as torch uses (``torch.set_num_threads``), so
    that one setting governs both paths, and leave both libraries' settings as they were.

    numba's OpenMP threading layer, when it starts (at the first call that needs it in a
    process), calls ``omp_set_num_threads(NUMBA_NUM_THREADS)`` in the libgomp torch shares:
    that would silently set torch's thread count to numba's default. Hence torch's count is
    read before numba is touched and put back after.
    """
    threads = torch.get_num_threads()
    previous = numba.get_num_threads()  # starts the threading layer if it has not started yet
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(previous)


def _as_f64(x: torch.Tensor) -> np.ndarray:
    return x.detach().to(torch.float64).contiguous().numpy()


class CompiledRenderStrokesFunction(torch.autograd.Function):
    """:class:`vecsketch.raster.fast.RenderStrokesFunction` (same inputs, outputs and maths)
    with the work done by the compiled kernels above; CPU tensors only.

    The forward keeps, for the backward, the piece table (M, NGEO), the tile offsets (one per
    4x4 tile of the canvas) and the (tile, piece) entries: nothing per pixel and stroke.
    """

    @staticmethod
    def forward(ctx, points, widths, colors, bg_color, bg_image, height, width):
        B, N = points.shape[:2]
        S = B * N
        pts = _as_f64(points.reshape(S, 4, 2))
        w = _as_f64(widths.reshape(S))
        col = _as_f64(colors.reshape(S, 4))
        reach = 0.5 * w + FILTER_RADIUS
        geo, stroke = _split_strokes(pts, reach, height, width)
        tile_start, entry = _bin_pieces(geo, stroke, reach, N, B, height, width)
        out = background_canvas(bg_color, bg_image, B, height, width)
        tx, ty = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
        with _torch_threads():
            _forward(geo, stroke, tile_start, entry, w, col, reach, out.numpy(), tx, ty)
        ctx.tables = (geo, stroke, tile_start, entry)
        ctx.shape = (B, N, height, width)
        ctx.bg_kind = "image" if bg_image is not None else "color"
        ctx.save_for_backward(points, widths, colors, bg_color if bg_image is None else bg_image)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        points, widths, colors, bg = ctx.saved_tensors
        B, N, height, width = ctx.shape
        S = B * N
        dtype = points.dtype
        w = _as_f64(widths.reshape(S))
        col = _as_f64(colors.reshape(S, 4))
        reach = 0.5 * w + FILTER_RADIUS
        geo, stroke, tile_start, entry = ctx.tables
        if ctx.bg_kind == "image":
            bg_color, bg_image = np.zeros(3), bg.detach().contiguous().numpy()
        else:  # one signature for both kinds: a dummy image beside the colour
            bg_color, bg_image = _as_f64(bg), np.zeros((1, 3, 1, 1), _NP_DTYPE[dtype])
        g_out = grad_out.contiguous()
        grad_bg = g_out.clone()
        grad_pts = np.zeros((S, 4, 2))
        grad_w = np.zeros(S)
        grad_col = np.zeros((S, 4))
        tx, ty = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
        with _torch_threads():
            _backward(
                geo, stroke, tile_start, entry, w, col, reach, bg_color, bg_image, ctx.bg_kind == "image", g_out.numpy(),
                grad_bg.numpy(), grad_pts, grad_w, grad_col, tx, ty,
            )  # fmt: skip

        def back(a, shape):
            return torch.from_numpy(a).to(dtype).view(shape)

        need = ctx.needs_input_grad
        grad_points = back(grad_pts, (B, N, 4, 2)) if need[0] else None
        grad_widths = back(grad_w, (B, N)) if need[1] else None
        grad_colors = back(grad_col, (B, N, 4)) if need[2] else None
        grad_bg_color = grad_bg_image = None
        if need[3] or need[4]:
            if ctx.bg_kind == "image":
                grad_bg_image = grad_bg
            else:
                grad_bg_color = grad_bg.sum(dim=(0, 2, 3))
        return grad_points, grad_widths, grad_colors, grad_bg_color, grad_bg_image, None, None

"""A hand-made sketch of a synthetic clip, for examples, docs and tests (not a sketcher).

:func:`demo_sketch` draws a few strokes in the moving object's own coordinates (an outline, a
closed loop, a curl that crosses itself and some chords) and maps them to every frame with the
clip's ground-truth ``foreground_affine``. An affine map sends a cubic to the cubic of the mapped
control points, so the strokes follow the object exactly: a stand-in for the output of the
sketch optimisation with known, smooth motion.

It is data, like :func:`vecsketch.data.synthetic_clip`; ``vecsketch.export.demo`` re-exports it
(its first home).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from vecsketch._checks import describe
from vecsketch.sketch_video import SketchVideo
from vecsketch.video import Clip

__all__ = ["demo_sketch"]

_K = 0.5523  # quarter-circle cubic handle length (radius 1)


def _line(a, b, bend: float) -> list[list[float]]:
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = np.array([-(b - a)[1], (b - a)[0]]) * bend
    return [list(a), list(a + (b - a) / 3 + n), list(a + 2 * (b - a) / 3 + n), list(b)]


def demo_sketch(clip: Clip, *, chords: int = 3, width: float = 2.0, seed: int = 0) -> SketchVideo:
    """Strokes that follow a synthetic clip's object.

    Args:
        clip: a clip with ``foreground_affine`` (T, 2, 3), e.g. from
            :func:`vecsketch.data.synthetic_clip`.
        chords: number of straight-ish strokes across the object (>= 0).
        width: stroke width in pixels in the first frame; widths follow the object's scale.
        seed: placement of the chords.
    Returns:
        A SketchVideo of T frames, N = 6 + chords strokes, float32 on the CPU: strokes 0-3 are
        the outline, 4 a closed loop (end points coincide), 5 a self-intersecting curl, then the
        chords. Colours are dark ink, the chords translucent.
    """
    if not isinstance(clip, Clip) or clip.foreground_affine is None:
        raise TypeError(f"clip must be a Clip with foreground_affine, got {describe(clip)}")
    if isinstance(chords, bool) or not isinstance(chords, int) or chords < 0:
        raise ValueError(f"chords must be an int >= 0, got {chords!r}")
    rng = np.random.default_rng(seed)
    strokes: list[list[list[float]]] = []
    r = 0.85
    for (ax, ay), (bx, by) in (((1, 0), (0, 1)), ((0, 1), (-1, 0)), ((-1, 0), (0, -1)),
                               ((0, -1), (1, 0))):  # fmt: skip
        strokes.append([[r * ax, r * ay], [r * (ax + _K * bx), r * (ay + _K * by)],
                        [r * (bx + _K * ax), r * (by + _K * ay)], [r * bx, r * by]])  # fmt: skip
    # A round loop: both end points at its bottom, handles up and out (width ~ height).
    cx, cy, s = 0.15, 0.55, 0.45
    strokes.append([[cx, cy], [cx - 1.3 * s, cy - s], [cx + 1.3 * s, cy - s], [cx, cy]])
    # A curl: handles crossed over, so the curve loops once through itself.
    strokes.append([[-0.4, -0.2], [0.9, -0.9], [-0.9, -0.9], [0.4, -0.2]])
    for _ in range(chords):
        ang = rng.uniform(0, math.pi)
        off = rng.uniform(-0.35, 0.35)
        half = math.sqrt(max(0.0, 0.6**2 - off**2))
        n = np.array([math.cos(ang), math.sin(ang)])
        t = np.array([-n[1], n[0]])
        strokes.append(_line(n * off - t * half, n * off + t * half, rng.uniform(-0.15, 0.15)))
    obj = torch.tensor(strokes, dtype=torch.float64)  # (N, 4, 2) object coordinates
    A = clip.foreground_affine.to("cpu", torch.float64)  # (T, 2, 3)
    points = torch.einsum("tij,nkj->tnki", A[:, :, :2], obj) + A[:, None, None, :, 2]
    det = torch.linalg.det(A[:, :, :2]).abs().sqrt()
    widths = (width * det / det[0])[:, None].expand(-1, len(strokes))
    colors = torch.tensor([[0.10, 0.08, 0.12, 1.0]] * 6 + [[0.15, 0.12, 0.35, 0.8]] * chords)
    return SketchVideo(points.float(), widths.float().contiguous(), colors.reshape(-1, 4),
                       clip.height, clip.width, clip.fps,
                       # The label of its first home: kept so that saved demo files stay
                       # byte for byte what they were.
                       {"source": clip.source, "made_by": "vecsketch.export.demo"})  # fmt: skip

"""How strokes and fills are spelled in SVG, shared by the static and the animated writers.

The spelling is :func:`vecsketch.svg.save_svg`'s: ``d="M x0 y0 C x1 y1 x2 y2 x3 y3"``, colours
as ``rgb(r%,g%,b%)`` plus an opacity, numbers with 9 significant digits for float32 tensors and
17 for float64 (enough to read every number back bit-exactly), ``-0`` written as ``0``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from vecsketch.export.fills import Fills


def digits_for(dtype: torch.dtype) -> int:
    """Significant digits that identify every value of ``dtype`` (9 for float32, 17 otherwise)."""
    return 9 if dtype == torch.float32 else 17


def fmt(x: float, digits: int) -> str:
    s = f"{x:.{digits}g}"
    return "0" if s in ("-0", "0") else s


def path_data(p: Sequence[Sequence[float]], digits: int) -> str:
    """``M x0 y0 C x1 y1 x2 y2 x3 y3`` for one cubic given as 4 (x, y) pairs."""
    return "M {} {} C {} {} {} {} {} {}".format(*(fmt(v, digits) for xy in p for v in xy))


def rgb(c: Sequence[float], digits: int) -> str:
    """``rgb(r%,g%,b%)`` of the first three components of ``c`` (in [0, 1])."""
    return "rgb({}%,{}%,{}%)".format(*(fmt(100.0 * v, digits) for v in c[:3]))


def fill_attributes(fills: Fills | None, stroke: int, digits: int) -> dict[str, str]:
    """SVG fill attributes of stroke ``stroke``: ``fill="none"`` unless ``fills`` names it."""
    if fills is None or stroke not in fills.strokes:
        return {"fill": "none"}
    c = fills.colors[fills.strokes.index(stroke)]
    return {"fill": rgb(c, digits), "fill-opacity": fmt(c[3], digits), "fill-rule": fills.rule}

"""How fills are spelled in SVG, shared by the static and the animated writers.

Strokes, colours and numbers are spelled by :mod:`vecsketch.svg` (their one home; the names
below are that module's, re-exported for the writers): ``d="M x0 y0 C x1 y1 x2 y2 x3 y3"``,
colours as ``rgb(r%,g%,b%)`` plus an opacity, numbers with 9 significant digits for float32
tensors and 17 for float64 (enough to read every number back bit-exactly), ``-0`` written as ``0``.
"""

from __future__ import annotations

from vecsketch.export.fills import Fills
from vecsketch.svg import digits_for, path_data
from vecsketch.svg import format_number as fmt
from vecsketch.svg import rgb_percent as rgb

__all__ = ["digits_for", "fmt", "path_data", "rgb", "fill_attributes"]


def fill_attributes(fills: Fills | None, stroke: int, digits: int) -> dict[str, str]:
    """SVG fill attributes of stroke ``stroke``: ``fill="none"`` unless ``fills`` names it."""
    if fills is None or stroke not in fills.strokes:
        return {"fill": "none"}
    c = fills.colors[fills.strokes.index(stroke)]
    return {"fill": rgb(c, digits), "fill-opacity": fmt(c[3], digits), "fill-rule": fills.rule}

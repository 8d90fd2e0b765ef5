"""CSS colour strings, as SVG files and the command line spell them: the one parser of both.

Accepted (case and surrounding spaces ignored):

- a CSS colour name: the 148 of CSS Color 4 (Pillow's table, :data:`NAMED_COLORS`) and
  ``transparent``;
- ``#rgb``, ``#rgba``, ``#rrggbb``, ``#rrggbbaa``;
- ``rgb(r, g, b)``, ``rgba(r, g, b, a)`` and the space form ``rgb(r g b / a)``, components as
  numbers 0-255 or percentages, alpha as a number in [0, 1] or a percentage. Percentages keep
  every digit (``float(p) / 100``): :func:`vecsketch.svg.save_svg` writes colours that way so
  that they read back bit-exactly in float32 (to 1 ulp in float64). Out-of-range components are clamped, as CSS says.

The result has 3 components (RGB) unless the text gives an alpha, then 4 (straight RGBA).
"""

from __future__ import annotations

import math
import re

from PIL import ImageColor

__all__ = ["NAMED_COLORS", "parse_css_color"]

NAMED_COLORS: dict[str, tuple[int, int, int]] = {
    name: ImageColor.getrgb(name)[:3] for name in sorted(ImageColor.colormap)
}

_HEX = re.compile(r"#([0-9a-f]{3,4}|[0-9a-f]{6}|[0-9a-f]{8})")
_FUNC = re.compile(r"rgba?\((.*)\)", re.DOTALL)
_EXPECTED = "a CSS colour ('#rrggbb', '#rgb', '#rrggbbaa', 'rgb(r, g, b)', 'rgba(r, g, b, a)' or a name such as 'black' or 'navy')"


def _component(text: str, scale: float) -> float:
    """One rgb() component in [0, 1]: ``p%`` is p / 100, a number n is n / ``scale``."""
    t = text.strip()
    v = float(t[:-1]) / 100.0 if t.endswith("%") else float(t) / scale
    if not math.isfinite(v):
        raise ValueError(t)
    return min(max(v, 0.0), 1.0)


def parse_css_color(text: str, *, name: str = "colour") -> tuple[float, ...]:
    """Parse a CSS colour string (see the module docstring).

    Args:
        text: the colour, e.g. ``"#ff8000"``, ``"navy"``, ``"rgb(10%, 20%, 30%)"``.
        name: what the text is, for the error message (e.g. ``"stroke of <path id='a'>"``).
    Returns:
        (r, g, b) in [0, 1], or (r, g, b, a) when the text has an alpha.
    Raises:
        ValueError: naming ``name``, the text and the accepted forms.
    """
    if not isinstance(text, str):
        raise TypeError(f"{name} must be a colour string, got {type(text).__name__}")
    t = text.strip().lower()
    if t == "transparent":
        return (0.0, 0.0, 0.0, 0.0)
    if t in NAMED_COLORS:
        return tuple(v / 255.0 for v in NAMED_COLORS[t])
    m = _HEX.fullmatch(t)
    if m:
        h = m.group(1)
        if len(h) <= 4:
            h = "".join(ch * 2 for ch in h)
        return tuple(int(h[i : i + 2], 16) / 255.0 for i in range(0, len(h), 2))
    m = _FUNC.fullmatch(t)
    if m:
        body, _, alpha = m.group(1).partition("/")
        parts = [p for p in re.split(r"[\s,]+", body.strip()) if p]
        if alpha.strip():
            parts.append(alpha)
        if len(parts) in (3, 4):
            try:
                rgb = tuple(_component(p, 255.0) for p in parts[:3])
                return rgb + tuple(_component(p, 1.0) for p in parts[3:])
            except ValueError:
                pass
    raise ValueError(f"{name} must be {_EXPECTED}, got {text!r}")

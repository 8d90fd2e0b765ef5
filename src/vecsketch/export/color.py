"""Colour arguments of the applications: one colour for every stroke, or one per stroke.

A colour is given as

- a string: ``"#rgb"``, ``"#rrggbb"``, ``"#rrggbbaa"``, ``"rgb(...)"``/``"rgba(...)"`` or a CSS
  colour name (``"black"``, ``"red"``, ``"navy"``, ... see :data:`NAMED_COLORS`), parsed by
  :func:`vecsketch.color.parse_css_color` (the parser :func:`vecsketch.svg.load_svg` uses);
- a sequence or tensor of 3 (RGB) or 4 (straight RGBA) floats in [0, 1];
- a tensor or nested sequence of shape (N, 3) or (N, 4): one colour per stroke.

Three components mean "RGB only": the caller keeps its own opacity.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from vecsketch._checks import describe, require_finite, require_range
from vecsketch.color import NAMED_COLORS, parse_css_color

__all__ = ["ColorLike", "NAMED_COLORS", "parse_color"]

ColorLike = str | Sequence[float] | Sequence[Sequence[float]] | torch.Tensor


def _parse_string(name: str, text: str) -> list[float]:
    try:
        return list(parse_css_color(text, name=name))
    except ValueError:
        raise ValueError(
            f"{name} must be '#rgb', '#rrggbb', '#rrggbbaa', 'rgb(...)', a CSS colour name "
            f"(e.g. black, red, navy) or 3/4 floats in [0, 1], got {text!r}"
        ) from None


def parse_color(
    name: str,
    value: ColorLike,
    num: int,
    *,
    dtype: torch.dtype,
    device: torch.device | str,
) -> torch.Tensor:
    """Normalise a colour argument to a (num, C) tensor, C = 3 (RGB) or 4 (RGBA).

    Args:
        name: the argument's name, for error messages.
        value: see the module docstring.
        num: number of strokes N (one colour is repeated N times).
        dtype, device: of the result; a tensor ``value`` must already be on ``device``
            (vecsketch never moves tensors between devices).
    Returns:
        (num, 3) or (num, 4) tensor in [0, 1].
    """
    if isinstance(value, str):
        t = torch.tensor(_parse_string(name, value), dtype=torch.float64)
    elif isinstance(value, torch.Tensor):
        if not (value.is_floating_point() or value.dtype in (torch.int64, torch.int32)):
            raise TypeError(f"{name} must be a float tensor, got {describe(value)}")
        if value.device != torch.device(device):
            raise ValueError(
                f"{name} is on {value.device} but the video is on {device}; move it there "
                "(vecsketch never moves tensors behind your back)"
            )
        t = value
    elif isinstance(value, Sequence) and not isinstance(value, (bytes, bytearray)):
        try:
            t = torch.tensor(value, dtype=torch.float64)
        except (TypeError, ValueError) as exc:
            raise TypeError(
                f"{name} must be a colour string, 3/4 floats or an (N, 3|4) table, got {value!r}"
            ) from exc
    else:
        raise TypeError(
            f"{name} must be a colour string, 3/4 floats or an (N, 3|4) tensor, "
            f"got {describe(value)}"
        )
    if t.dim() == 1 and t.shape[0] in (3, 4):
        t = t.unsqueeze(0).expand(num, -1)
    elif not (t.dim() == 2 and t.shape[0] == num and t.shape[1] in (3, 4)):
        raise ValueError(
            f"{name} must have shape (3,), (4,), ({num}, 3) or ({num}, 4), got {tuple(t.shape)}"
        )
    t = t.to(device=device, dtype=dtype) if not isinstance(value, torch.Tensor) else t.to(dtype)
    require_finite(name, t)
    require_range(name, t, 0.0, 1.0)
    return t.clone()

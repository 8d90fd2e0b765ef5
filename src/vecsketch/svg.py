"""SVG out and back: one frame of cubic strokes as an editable SVG file.

``save_svg`` writes one ``<path d="M x0 y0 C x1 y1 x2 y2 x3 y3">`` per stroke with SVG's own stroke
model (``stroke-width`` = our width, round caps and joins, ``fill="none"``), so any SVG renderer
draws what :func:`vecsketch.render_strokes` draws (up to the anti-aliasing filter). Numbers are
written with enough digits to read back bit-exactly in the tensors' precision, colours as
percentages with the same precision, so ``load_svg(save_svg(...))`` is lossless.

``load_svg`` reads such files back, and also what vector editors typically write when they save
them again: absolute or relative ``M``/``C``/``L`` commands (several segments per path become
several strokes), ``stroke`` as ``#rgb``, ``#rrggbb``, ``rgb()`` or a basic colour name, opacity
from ``stroke-opacity`` and ``opacity``, styles in ``style=""``. Transforms are not supported and
raise a clear error.
"""

from __future__ import annotations

import os
import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import NamedTuple

import torch

from vecsketch._checks import require_positive_int
from vecsketch.atomic import write_text_atomic
from vecsketch.raster.inputs import prepare_scene

__all__ = ["save_svg", "load_svg", "svg_string", "SvgStrokes"]

_SVG_NS = "http://www.w3.org/2000/svg"


class SvgStrokes(NamedTuple):
    """Strokes read from an SVG file: points (N, 4, 2), widths (N,), colors (N, 4) straight RGBA,
    the canvas height and width in pixels, and fills: (N, 4) straight RGBA of each stroke's fill
    (alpha 0 = not filled) with the file's ``fill-rule``."""

    points: torch.Tensor
    widths: torch.Tensor
    colors: torch.Tensor
    height: int
    width: int
    fills: torch.Tensor | None = None
    fill_rule: str = "evenodd"


def _fmt(x: float, digits: int) -> str:
    s = f"{x:.{digits}g}"
    return "0" if s in ("-0", "0") else s


def svg_string(
    points: torch.Tensor,
    widths: torch.Tensor | float,
    colors: torch.Tensor | None = None,
    *,
    height: int,
    width: int,
    background: str | None = None,
) -> str:
    """The SVG document :func:`save_svg` writes, as a string (same arguments)."""
    import svgwrite

    if isinstance(points, torch.Tensor) and points.dim() != 3:
        raise ValueError(f"points must have shape (N, 4, 2) (one frame), got {tuple(points.shape)}")
    scene = prepare_scene(points, widths, colors, height, width, 1.0)
    digits = 9 if scene.points.dtype == torch.float32 else 17
    pts = scene.points[0].detach().cpu().double().tolist()
    ws = scene.widths[0].detach().cpu().double().tolist()
    cols = scene.colors[0].detach().cpu().double().tolist()
    dwg = svgwrite.Drawing(size=(str(width), str(height)), profile="full", debug=False)
    dwg.viewbox(0, 0, width, height)
    if background is not None:
        dwg.add(dwg.rect(insert=(0, 0), size=(width, height), fill=background))
    for p, w, c in zip(pts, ws, cols, strict=True):
        d = "M {} {} C {} {} {} {} {} {}".format(*(_fmt(v, digits) for xy in p for v in xy))
        rgb = "rgb({}%,{}%,{}%)".format(*(_fmt(100.0 * v, digits) for v in c[:3]))
        dwg.add(
            dwg.path(
                d=d,
                fill="none",
                stroke=rgb,
                stroke_opacity=_fmt(c[3], digits),
                stroke_width=_fmt(w, digits),
                stroke_linecap="round",
                stroke_linejoin="round",
            )
        )
    return dwg.tostring()


def save_svg(
    path: str | os.PathLike,
    points: torch.Tensor,
    widths: torch.Tensor | float,
    colors: torch.Tensor | None = None,
    *,
    height: int,
    width: int,
    background: str | None = None,
) -> Path:
    """Write one frame of strokes as an SVG file.

    Args:
        path: output file (parent folders are created).
        points: (N, 4, 2) float control points in pixels (x right, y down).
        widths: (N,) or a float: stroke widths in pixels.
        colors: (N, 4) straight RGBA in [0, 1], or None for opaque black.
        height, width: canvas size in pixels.
        background: optional fill colour of a full-canvas rectangle behind the strokes
            (e.g. ``"white"``); None leaves the canvas transparent.
    Returns:
        The path written.

    Example:
        >>> import torch, tempfile, os
        >>> from vecsketch.svg import save_svg, load_svg
        >>> pts = torch.tensor([[[4.0, 20.0], [12.0, 2.0], [20.0, 38.0], [36.0, 20.0]]])
        >>> f = save_svg(os.path.join(tempfile.mkdtemp(), "s.svg"), pts, 2.0, height=40, width=40)
        >>> torch.equal(load_svg(f).points, pts)
        True
    """
    text = svg_string(points, widths, colors, height=height, width=width, background=background)
    return write_text_atomic(path, text)


# ----------------------------------------------------------------------------------- reading

_NAMED = {
    "black": (0, 0, 0), "white": (255, 255, 255), "red": (255, 0, 0), "green": (0, 128, 0),
    "blue": (0, 0, 255), "yellow": (255, 255, 0), "cyan": (0, 255, 255), "magenta": (255, 0, 255),
    "gray": (128, 128, 128), "grey": (128, 128, 128), "orange": (255, 165, 0),
    "purple": (128, 0, 128), "brown": (165, 42, 42), "navy": (0, 0, 128),
}  # fmt: skip
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_TOKEN = re.compile(rf"([MmCcLlZzHhVvSsQqTtAa])|({_NUM})")


def _parse_color(text: str, where: str) -> tuple[float, float, float]:
    t = text.strip().lower()
    if t in _NAMED:
        return tuple(v / 255.0 for v in _NAMED[t])  # type: ignore[return-value]
    if t.startswith("#") and len(t) in (4, 7):
        h = t[1:]
        if len(h) == 3:
            h = "".join(ch * 2 for ch in h)
        try:
            return tuple(int(h[i : i + 2], 16) / 255.0 for i in (0, 2, 4))  # type: ignore[return-value]
        except ValueError:
            pass
    m = re.fullmatch(r"rgba?\((.*)\)", t)
    if m:
        parts = [p.strip() for p in m.group(1).split(",")]
        if len(parts) >= 3:
            out = []
            for p in parts[:3]:
                out.append(float(p[:-1]) / 100.0 if p.endswith("%") else float(p) / 255.0)
            return tuple(out)  # type: ignore[return-value]
    raise ValueError(
        f"{where}: unsupported colour {text!r} (use #rrggbb, rgb(...) or a basic name)"
    )


def _styles(el: ET.Element) -> dict[str, str]:
    out = {k: v for k, v in el.attrib.items()}
    for item in el.attrib.get("style", "").split(";"):
        if ":" in item:
            k, v = item.split(":", 1)
            out[k.strip()] = v.strip()
    return out


def _parse_path(d: str, where: str) -> list[list[tuple[float, float]]]:
    """Cubic segments (4 points each) of a path made of M/C/L commands (absolute or relative)."""
    tokens = [(m.group(1), m.group(2)) for m in _TOKEN.finditer(d)]
    segs: list[list[tuple[float, float]]] = []
    i, cmd = 0, None
    cur = start = (0.0, 0.0)

    def nums(k: int) -> list[float]:
        nonlocal i
        vals = []
        while len(vals) < k:
            if i >= len(tokens) or tokens[i][1] is None:
                raise ValueError(f"{where}: malformed path data {d!r}")
            vals.append(float(tokens[i][1]))
            i += 1
        return vals

    while i < len(tokens):
        if tokens[i][0] is not None:
            cmd = tokens[i][0]
            i += 1
            if cmd in "Zz":
                if cur != start:
                    segs.append(_line(cur, start))
                cur = start
                continue
        elif cmd is None:
            raise ValueError(f"{where}: path data must start with a command: {d!r}")
        if cmd not in "MmCcLl":
            raise ValueError(
                f"{where}: path command {cmd!r} is not supported (only M, C, L, Z; "
                "convert other curves to cubics in your editor)"
            )
        rel = cmd.islower()
        ox, oy = cur if rel else (0.0, 0.0)
        if cmd in "Mm":
            x, y = nums(2)
            cur = start = (ox + x, oy + y)
            cmd = "l" if rel else "L"  # further pairs are implicit line-tos
        elif cmd in "Cc":
            v = nums(6)
            p1, p2, p3 = (ox + v[0], oy + v[1]), (ox + v[2], oy + v[3]), (ox + v[4], oy + v[5])
            segs.append([cur, p1, p2, p3])
            cur = p3
        else:
            x, y = nums(2)
            nxt = (ox + x, oy + y)
            segs.append(_line(cur, nxt))
            cur = nxt
    return segs


def _line(a, b):
    return [a, (a[0] + (b[0] - a[0]) / 3.0, a[1] + (b[1] - a[1]) / 3.0),
            (a[0] + 2.0 * (b[0] - a[0]) / 3.0, a[1] + 2.0 * (b[1] - a[1]) / 3.0), b]  # fmt: skip


def _size(root: ET.Element, where: str) -> tuple[int, int]:
    def num(v: str | None) -> float | None:
        if v is None:
            return None
        m = re.match(rf"\s*({_NUM})\s*(px)?\s*$", v)
        if not m:
            raise ValueError(f"{where}: unsupported size {v!r} (use pixels)")
        return float(m.group(1))

    w, h = num(root.get("width")), num(root.get("height"))
    vb = root.get("viewBox")
    if vb:
        x0, y0, vw, vh = (float(t) for t in re.split(r"[\s,]+", vb.strip()))
        if (
            abs(x0) > 1e-9
            or abs(y0) > 1e-9
            or (w is not None and abs(vw - w) > 1e-6)
            or (h is not None and abs(vh - h) > 1e-6)
        ):
            raise ValueError(f"{where}: viewBox {vb!r} must be '0 0 width height'")
        w = w if w is not None else vw
        h = h if h is not None else vh
    if w is None or h is None:
        raise ValueError(f"{where}: the <svg> element needs width and height (or a viewBox)")
    if abs(w - round(w)) > 1e-6 or abs(h - round(h)) > 1e-6:
        raise ValueError(f"{where}: canvas size must be whole pixels, got {w} x {h}")
    return int(round(h)), int(round(w))


def load_svg(path: str | os.PathLike, *, dtype: torch.dtype = torch.float32) -> SvgStrokes:
    """Read strokes from an SVG file (as written by :func:`save_svg`).

    Returns:
        :class:`SvgStrokes` ``(points (N, 4, 2), widths (N,), colors (N, 4), height, width)`` in
        ``dtype``, plus ``fills`` (N, 4) (alpha 0 where a path has no fill; a fill counts only
        on a path of one cubic) and ``fill_rule``. Paths with ``stroke="none"`` or no stroke are
        skipped.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"SVG file not found: {path}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ValueError(f"{path}: not a readable SVG file ({exc})") from exc
    if root.tag not in (f"{{{_SVG_NS}}}svg", "svg"):
        raise ValueError(f"{path}: the root element is {root.tag!r}, not <svg>")
    height, width = _size(root, str(path))
    pts: list = []
    ws: list[float] = []
    cols: list = []
    fills: list = []
    rules: set[str] = set()

    def walk(el: ET.Element, inherited: dict[str, str]) -> None:
        style = {**inherited, **{k: v for k, v in _styles(el).items() if k != "d"}}
        if "transform" in el.attrib:
            raise ValueError(f"{path}: transforms are not supported (flatten them in your editor)")
        tag = el.tag.split("}")[-1]
        if tag == "path":
            stroke = style.get("stroke", "none")
            if stroke.strip().lower() not in ("none", ""):
                rgb = _parse_color(stroke, str(path))
                a = float(style.get("stroke-opacity", "1")) * float(el.attrib.get("opacity", "1"))
                w = float(re.match(rf"\s*({_NUM})", style.get("stroke-width", "1")).group(1))  # type: ignore[union-attr]
                segs = _parse_path(el.attrib.get("d", ""), str(path))
                fill = (0.0, 0.0, 0.0, 0.0)
                f = style.get("fill", "black").strip().lower()
                # A fill belongs to one stroke only when the path is one cubic (as we write them).
                if f not in ("none", "") and len(segs) == 1:
                    fa = float(style.get("fill-opacity", "1")) * float(
                        el.attrib.get("opacity", "1")
                    )
                    fill = (*_parse_color(f, str(path)), fa)
                    rules.add(style.get("fill-rule", "nonzero").strip())
                for seg in segs:
                    pts.append(seg)
                    ws.append(w)
                    cols.append((*rgb, a))
                    fills.append(fill)
        for child in el:
            if child.tag.split("}")[-1] in ("g", "path", "a", "switch"):
                walk(child, {k: v for k, v in style.items() if k != "opacity"})

    walk(root, {})
    n = len(pts)
    points = torch.tensor(pts, dtype=torch.float64).reshape(n, 4, 2).to(dtype)
    widths = torch.tensor(ws, dtype=torch.float64).reshape(n).to(dtype)
    colors = torch.tensor(cols, dtype=torch.float64).reshape(n, 4).clamp(0.0, 1.0).to(dtype)
    fill_t = torch.tensor(fills, dtype=torch.float64).reshape(n, 4).clamp(0.0, 1.0).to(dtype)
    require_positive_int("height", height)
    require_positive_int("width", width)
    if len(rules) > 1 or not rules <= {"evenodd", "nonzero"}:
        raise ValueError(f"{path}: fills must share one fill-rule, evenodd or nonzero, got {rules}")
    rule = rules.pop() if rules else "evenodd"
    return SvgStrokes(points, widths, colors, height, width, fill_t, rule)

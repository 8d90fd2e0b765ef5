"""SVG out and back: one frame of cubic strokes as an editable SVG file.

``save_svg`` writes one ``<path d="M x0 y0 C x1 y1 x2 y2 x3 y3">`` per stroke with SVG's own stroke
model (``stroke-width`` = our width, round caps and joins, ``fill="none"``), so any SVG renderer
draws what :func:`vecsketch.render_strokes` draws (up to the anti-aliasing filter). Numbers are
written with enough digits to read back bit-exactly in the tensors' precision, colours as
percentages with the same precision, so ``load_svg(save_svg(...))`` gives back the same
points, widths and float32 colours bit for bit (float64 colours to 1 ulp: the percentage's
division by 100 rounds once). This module owns
that spelling (:func:`format_number`, :func:`path_data`, :func:`rgb_percent`); the video writers
in :mod:`vecsketch.export` use it.

``load_svg`` reads such files back, and also what vector editors (Inkscape, Illustrator, ...)
write when a user edits the sketch and saves it: the file is parsed by ``svgelements`` (group
and element transforms, every path command, CSS ``style`` attributes and ``<style>`` classes,
units and the ``viewBox``), then every drawn segment becomes one cubic stroke. Bad input is a
``ValueError`` that names the file, the element and the offending value.
"""

from __future__ import annotations

import io
import math
import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import torch

from vecsketch._checks import describe
from vecsketch.atomic import write_text_atomic
from vecsketch.color import parse_css_color
from vecsketch.raster.inputs import prepare_scene

__all__ = [
    "save_svg",
    "load_svg",
    "svg_string",
    "SvgStrokes",
    "digits_for",
    "format_number",
    "path_data",
    "rgb_percent",
]

_SVG_NS = "http://www.w3.org/2000/svg"

# ----------------------------------------------------------------------------------- spelling


def digits_for(dtype: torch.dtype) -> int:
    """Significant digits that identify every value of ``dtype`` (9 for float32, 17 otherwise)."""
    return 9 if dtype == torch.float32 else 17


def format_number(x: float, digits: int) -> str:
    """``x`` with ``digits`` significant digits (``%g``), ``-0`` written as ``0``."""
    s = f"{x:.{digits}g}"
    return "0" if s in ("-0", "0") else s


def path_data(p: Sequence[Sequence[float]], digits: int) -> str:
    """``M x0 y0 C x1 y1 x2 y2 x3 y3`` for one cubic given as 4 (x, y) pairs."""
    return "M {} {} C {} {} {} {} {} {}".format(*(format_number(v, digits) for xy in p for v in xy))


def rgb_percent(c: Sequence[float], digits: int) -> str:
    """``rgb(r%,g%,b%)`` of the first three components of ``c`` (in [0, 1])."""
    return "rgb({}%,{}%,{}%)".format(*(format_number(100.0 * v, digits) for v in c[:3]))


# ----------------------------------------------------------------------------------- writing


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
    digits = digits_for(scene.points.dtype)
    pts = scene.points[0].detach().cpu().double().tolist()
    ws = scene.widths[0].detach().cpu().double().tolist()
    cols = scene.colors[0].detach().cpu().double().tolist()
    dwg = svgwrite.Drawing(size=(str(width), str(height)), profile="full", debug=False)
    dwg.viewbox(0, 0, width, height)
    if background is not None:
        dwg.add(dwg.rect(insert=(0, 0), size=(width, height), fill=background))
    for p, w, c in zip(pts, ws, cols, strict=True):
        dwg.add(
            dwg.path(
                d=path_data(p, digits),
                fill="none",
                stroke=rgb_percent(c, digits),
                stroke_opacity=format_number(c[3], digits),
                stroke_width=format_number(w, digits),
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


class _SvgFields(NamedTuple):
    points: torch.Tensor
    widths: torch.Tensor
    colors: torch.Tensor
    height: int
    width: int


class SvgStrokes(_SvgFields):
    """Strokes read from an SVG file: the 5-tuple ``(points, widths, colors, height, width)``.

    ``points`` (N, 4, 2), ``widths`` (N,), ``colors`` (N, 4) straight RGBA, the canvas ``height``
    and ``width`` in pixels; ``p, w, c, H, W = load_svg(f)`` unpacks it. Two more attributes
    that are not part of the tuple: ``fills`` (N, 4) straight RGBA of each stroke's fill (alpha 0
    = not filled) and ``fill_rule`` (``"evenodd"`` or ``"nonzero"``).
    """

    fills: torch.Tensor
    fill_rule: str

    def __new__(
        cls,
        points: torch.Tensor,
        widths: torch.Tensor,
        colors: torch.Tensor,
        height: int,
        width: int,
        fills: torch.Tensor | None = None,
        fill_rule: str = "evenodd",
    ) -> SvgStrokes:
        self = super().__new__(cls, points, widths, colors, height, width)
        self.fills = torch.zeros_like(colors) if fills is None else fills
        self.fill_rule = fill_rule
        return self

    def _replace(self, **changes) -> SvgStrokes:
        # NamedTuple's _replace rebuilds through tuple.__new__, which would drop the fills.
        extra = {"fills": changes.pop("fills", self.fills),
                 "fill_rule": changes.pop("fill_rule", self.fill_rule)}  # fmt: skip
        return SvgStrokes(**{**self._asdict(), **changes}, **extra)


_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_LENGTH = re.compile(rf"\s*({_NUM})\s*(px|pt|pc|mm|cm|in|%)?\s*")
_UNITS = "px, pt, pc, mm, cm, in or %"
_FRACTION = re.compile(rf"\s*({_NUM})\s*(%)?\s*")


def _tag(el: ET.Element) -> str:
    return el.tag.rsplit("}", 1)[-1]


def _length(text: str, what: str) -> tuple[float, str]:
    """A finite length and its unit ('' = user units), or a ValueError naming ``what``."""
    m = _LENGTH.fullmatch(text)
    v = float(m.group(1)) if m else math.nan
    if not math.isfinite(v):
        raise ValueError(f"{what} must be a number with an optional unit ({_UNITS}), got {text!r}")
    assert m is not None  # a finite v came from the match
    return v, m.group(2) or ""


def _fraction(values: dict, key: str, what: str) -> float:
    """An opacity attribute: a number or a percentage, clamped to [0, 1] as SVG says."""
    text = values.get(key)
    if text is None:
        return 1.0
    m = _FRACTION.fullmatch(str(text))
    v = float(m.group(1)) / (100.0 if m.group(2) else 1.0) if m else math.nan
    if not math.isfinite(v):
        raise ValueError(
            f"{key} of {what} must be a number in [0, 1] (or a percentage), got {text!r}"
        )
    return min(max(v, 0.0), 1.0)


def _check_stroke_width(text: str, what: str) -> str:
    """The unit of a valid ``stroke-width`` (a length >= 0), or a ValueError."""
    v, unit = _length(text, f"stroke-width of {what}")
    if v < 0:
        raise ValueError(f"stroke-width of {what} must be >= 0, got {text!r}")
    return unit


def _check_presentation(el: ET.Element, what: str) -> None:
    """Opacities and stroke-width in attributes and ``style=""``, checked before svgelements
    reads them (it reads a bad width as 0 and fails deep inside on an infinite opacity).
    ``<style>`` classes are checked on the values svgelements resolves."""
    decl = dict(el.attrib)
    for item in el.get("style", "").split(";"):
        key, sep, value = item.partition(":")
        if sep:
            decl[key.strip()] = value.strip()
    for key in ("opacity", "stroke-opacity", "fill-opacity"):
        _fraction(decl, key, what)
    if "stroke-width" in decl:
        _check_stroke_width(decl["stroke-width"], what)


def _check_canvas(root: ET.Element) -> None:
    """The size attributes of <svg>, checked before svgelements reads them (it reads garbage as 0)."""
    vb = root.get("viewBox")
    if vb is not None:
        parts = [t for t in re.split(r"[\s,]+", vb.strip()) if t]
        if len(parts) != 4 or not all(re.fullmatch(_NUM, t) for t in parts):
            raise ValueError(f"viewBox must have 4 numbers (min-x min-y width height), got {vb!r}")
        if not all(math.isfinite(float(t)) for t in parts) or min(map(float, parts[2:])) <= 0:
            raise ValueError(f"viewBox width and height must be finite numbers > 0, got {vb!r}")
    for key in ("width", "height"):
        text = root.get(key)
        if text is None:
            if vb is None:
                raise ValueError("the <svg> element needs width and height (or a viewBox)")
            continue
        v, unit = _length(text, f"the <svg> {key}")
        if v <= 0:
            raise ValueError(f"the <svg> {key} must be > 0, got {text!r}")
        if unit == "%" and vb is None:
            raise ValueError(
                f"the <svg> {key} {text!r} is relative; it needs a viewBox to be relative to"
            )


_TRANSFORM = re.compile(r"[\s,]*([a-zA-Z]+)\s*\(([^()]*)\)")
_TRANSFORM_ARGS = {"matrix": (6,), "translate": (1, 2), "translatex": (1,), "translatey": (1,),
                   "scale": (1, 2), "scalex": (1,), "scaley": (1,), "rotate": (1, 3),
                   "skew": (1, 2), "skewx": (1,), "skewy": (1,)}  # fmt: skip
_TRANSFORM_NUM = re.compile(rf"{_NUM}(?:deg|grad|rad|turn|px|pt|pc|mm|cm|in)?")


def _check_transform(text: str, what: str) -> None:
    """Refuse a transform list that svgelements would silently skip in part or in full."""
    pos = 0
    while text[pos:].strip(" \t\r\n,"):
        m = _TRANSFORM.match(text, pos)
        name = m.group(1).lower() if m else ""
        args = [a for a in re.split(r"[\s,]+", m.group(2).strip()) if a] if m else []
        if (
            name not in _TRANSFORM_ARGS
            or len(args) not in _TRANSFORM_ARGS[name]
            or not all(_TRANSFORM_NUM.fullmatch(a) for a in args)
        ):
            bad = (m.group(0) if m else text[pos:]).strip(" \t\r\n,")
            raise ValueError(
                f"{what}: invalid transform {bad!r} in transform={text!r} (expected "
                "matrix(a b c d e f), translate(x [y]), scale(x [y]), rotate(a [cx cy]), "
                "skewX(a) or skewY(a))"
            )
        assert m is not None  # no match has no name: refused above
        pos = m.end()


class _BadNumber(ValueError):
    pass


class _SyntaxOnly:
    """Stands in for svgelements' Path while its lexer reads path data: no geometry is built, so
    whatever goes wrong is the text's fault. A command called without a number is an error."""

    current_point = None  # relative coordinates stay as written: only the syntax matters here

    def start(self) -> None:
        pass

    def end(self) -> None:
        pass

    def arc(self, rx, ry, rotation, large, sweep, end, relative: bool = False) -> None:
        if any(a is None for a in (rx, ry, rotation, large, sweep, end)):
            raise ValueError("arc")
        for r in (rx, ry):
            if r != 0 and r * r == 0:  # svgelements divides by r^2
                raise _BadNumber(f"arc radius {r!r} is too small (0 draws a straight line)")

    def __getattr__(self, command: str):  # move, line, horizontal, cubic, closed, ...
        def call(*args, relative: bool = False) -> None:
            if any(a is None for a in args):
                raise ValueError(command)

        return call


def _check_path_data(d: str, what: str) -> None:
    """Refuse path data that svgelements would read in part (it stops at the first bad token
    and drops a command without numbers without a word)."""
    from svgelements import SVGLexicalParser

    short = d if len(d) <= 60 else d[:57] + "..."
    first = d.lstrip(" \t\r\n,")[:1]
    if first and first not in "Mm":
        raise ValueError(f"{what}: path data must start with M or m, got d={short!r}")
    bare = re.search(r"[MLHVCSQTAmlhvcsqta](?=[\s,]*(?:[A-Za-z]|$))", d)
    if bare:
        raise ValueError(
            f"{what}: malformed path data: {bare.group()!r} at character {bare.start()} has no "
            f"numbers, in d={short!r}"
        )
    for m in re.finditer(_NUM, d):
        if not math.isfinite(float(m.group())):
            raise ValueError(f"{what}: path data has a number out of range: {m.group()!r}")
    lexer = SVGLexicalParser()
    try:
        lexer.parse(_SyntaxOnly(), d)
        failed = False
    except _BadNumber as exc:
        raise ValueError(f"{what}: {exc}, in d={short!r}") from None
    except ValueError:  # a command short of numbers (its lexer raises a bare ValueError)
        failed = True
    rest = d[lexer.pos :]
    at = len(d) - len(rest.lstrip(" \t\r\n,"))
    token = re.match(r"[\s,]*([A-Za-z]+|[^\s,A-Za-z]+)?", rest).group(1)  # type: ignore[union-attr]
    if failed:
        where = f"before {token!r} at character {at}" if token else "at the end"
        raise ValueError(
            f"{what}: malformed path data: a command lacks numbers {where}, in d={short!r}"
        )
    if token is not None:
        raise ValueError(
            f"{what}: invalid path data at character {at}: unexpected {token!r} in d={short!r}"
        )


def _describe(el, counts: dict[str, int]) -> str:
    tag = el.values.get("tag", type(el).__name__.lower())
    counts[tag] = counts.get(tag, 0) + 1
    ident = el.values.get("attributes", {}).get("id")
    return f'<{tag} id="{ident}">' if ident else f"<{tag}> #{counts[tag]}"


def _same_point(a, b) -> bool:
    return abs(a.x - b.x) + abs(a.y - b.y) <= 1e-9 * (1.0 + abs(a.x) + abs(a.y))


def _cubics(segments, what: str) -> list[list[tuple[float, float]]]:
    """Every drawn segment as one cubic (4 points): lines exactly (controls at 1/3 and 2/3),
    quadratics exactly (degree elevation), arcs as svgelements approximates them (<= 30 degrees
    per cubic)."""
    import svgelements as se

    out: list[list[tuple[float, float]]] = []

    def line(a, b):
        out.append([(a.x, a.y), (a.x + (b.x - a.x) / 3.0, a.y + (b.y - a.y) / 3.0),
                    (a.x + 2.0 * (b.x - a.x) / 3.0, a.y + 2.0 * (b.y - a.y) / 3.0), (b.x, b.y)])  # fmt: skip

    for seg in segments:
        if isinstance(seg, se.Move):
            continue
        if isinstance(seg, se.Close):
            # Z draws a closing line only when the subpath does not end at its start already
            # (up to rounding: shapes such as circles close with arcs whose ends are computed).
            if seg.start is not None and not _same_point(seg.start, seg.end):
                line(seg.start, seg.end)
        elif isinstance(seg, se.Line):
            line(seg.start, seg.end)
        elif isinstance(seg, se.QuadraticBezier):
            a, q, b = seg.start, seg.control, seg.end
            out.append([(a.x, a.y), (a.x + 2.0 * (q.x - a.x) / 3.0, a.y + 2.0 * (q.y - a.y) / 3.0),
                        (b.x + 2.0 * (q.x - b.x) / 3.0, b.y + 2.0 * (q.y - b.y) / 3.0), (b.x, b.y)])  # fmt: skip
        elif isinstance(seg, se.CubicBezier):
            out.append([(p.x, p.y) for p in (seg.start, seg.control1, seg.control2, seg.end)])
        elif isinstance(seg, se.Arc):
            if (seg.start.x, seg.start.y) == (seg.end.x, seg.end.y):
                continue  # SVG: an arc whose ends coincide is not drawn
            if seg.rx == 0 or seg.ry == 0:  # SVG: an arc with a zero radius is a straight line
                line(seg.start, seg.end)
            else:
                try:
                    curves = list(seg.as_cubic_curves())
                except (ArithmeticError, ValueError) as exc:  # radii and sweep out of range
                    raise ValueError(
                        f"{what}: svgelements cannot convert an arc to cubics "
                        f"({type(exc).__name__}: {exc})"
                    ) from None
                if not curves:  # a sweep that rounds to 0 (a huge radius): the arc is its chord
                    line(seg.start, seg.end)
                for c in curves:
                    out.append([(p.x, p.y) for p in (c.start, c.control1, c.control2, c.end)])
        else:
            raise ValueError(f"{what}: unsupported path segment {type(seg).__name__}")
    return out


def load_svg(path: str | os.PathLike, *, dtype: torch.dtype = torch.float32) -> SvgStrokes:
    """Read strokes from an SVG file (as written by :func:`save_svg`, or edited in a vector editor).

    The file is parsed with ``svgelements``: ``transform`` on groups and elements, ``viewBox``
    and ``width``/``height`` in px, pt, pc, mm, cm, in or % (CSS 96 px per inch; the canvas is
    rounded to whole pixels), ``style`` attributes and ``<style>`` classes, ``<use>``. Every
    stroked ``<path>`` (and ``<line>``, ``<polyline>``, ``<polygon>``, ``<rect>``, ``<circle>``,
    ``<ellipse>``) gives one cubic stroke per drawn segment: lines and quadratics exactly,
    arcs approximated by cubics of at most 30 degrees each, ``Z`` as a closing line unless the
    subpath is already closed. Per element: colour from ``stroke`` (a CSS colour), opacity =
    ``stroke-opacity`` x the colour's alpha x the ``opacity`` of the element and its groups,
    width = ``stroke-width`` (with units) scaled by the transform. Elements without a stroke are
    skipped.

    Args:
        path: the SVG file.
        dtype: floating dtype of the returned tensors.
    Returns:
        :class:`SvgStrokes`, the 5-tuple ``(points (N, 4, 2), widths (N,), colors (N, 4),
        height, width)`` in pixels, in ``dtype``, plus the attributes ``fills`` (N, 4) (alpha 0
        where a path has no fill; a fill counts only on a path of one cubic, as
        :mod:`vecsketch.export` writes them) and ``fill_rule``.
    Raises:
        FileNotFoundError: no such file.
        ValueError: not SVG, or a value that is malformed (path data, size, viewBox,
            stroke-width, opacity, colour) or that cannot be rendered (coordinates or widths
            that are not finite, negative widths), naming the file, the element and the value.
    """
    import svgelements as se

    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise TypeError(f"dtype must be a floating torch.dtype, got {describe(dtype)}")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"SVG file not found: {path}")
    data = path.read_bytes()
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        raise ValueError(f"{path}: not a readable SVG file ({exc})") from exc
    if root.tag not in (f"{{{_SVG_NS}}}svg", "svg"):
        raise ValueError(f"{path}: the root element is {root.tag!r}, not <svg>")
    try:
        _check_canvas(root)
        counts: dict[str, int] = {}
        for el in root.iter():
            tag = _tag(el)
            counts[tag] = counts.get(tag, 0) + 1
            ident = el.get("id")
            what = f'<{tag} id="{ident}">' if ident else f"<{tag}> #{counts[tag]}"
            if tag == "path":
                _check_path_data(el.get("d", ""), what)
            transform = el.get("transform")
            if transform is not None:
                _check_transform(transform, what)
            _check_presentation(el, what)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    try:
        doc = se.SVG.parse(io.BytesIO(data), reify=True, ppi=96.0, on_error="raise")
    except Exception as exc:  # whatever the library raises on input it cannot read
        raise ValueError(
            f"{path}: not a readable SVG file (svgelements: {type(exc).__name__}: {exc})"
        ) from exc
    try:
        return _strokes(doc, dtype)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    except Exception as exc:  # svgelements failing on geometry it built itself
        raise ValueError(
            f"{path}: not a readable SVG file (svgelements: {type(exc).__name__}: {exc})"
        ) from exc


def _strokes(doc, dtype: torch.dtype) -> SvgStrokes:
    import svgelements as se

    height, width = round(float(doc.height)), round(float(doc.width))
    if height < 1 or width < 1:
        raise ValueError(f"the canvas is {doc.width:g} x {doc.height:g} px; it needs at least 1 px")
    pts: list = []
    ws: list[float] = []
    cols: list = []
    fills: list = []
    owners: list[str] = []
    rules: set[str] = set()
    counts: dict[str, int] = {}

    def own_opacity(el, what: str) -> float:
        return _fraction(el.values.get("attributes", {}), "opacity", what)

    def shape(el, what: str, opacity: float) -> None:
        v = el.values
        stroke = str(v.get("stroke", "none")).strip()
        if stroke.lower() in ("none", "") or str(v.get("visibility")).strip() in (
            "hidden",
            "collapse",
        ):
            return
        rgba = parse_css_color(stroke, name=f"stroke of {what}")
        alpha = (
            (rgba[3] if len(rgba) == 4 else 1.0) * _fraction(v, "stroke-opacity", what) * opacity
        )
        sw = v.get("stroke-width")
        unit = "" if sw is None else _check_stroke_width(str(sw), what)
        w = float(el.implicit_stroke_width)
        if unit == "%":
            # SVG: a percentage of the normalised diagonal sqrt((w^2 + h^2) / 2); svgelements 1.9
            # takes it of sqrt(w^2 + h^2).
            w /= math.sqrt(2.0)
        if isinstance(el, se.Path):
            segs = _cubics(el, what)  # reify=True: the transform is applied already
        else:
            segs = _cubics(se.Path(el).segments(transformed=True), what)
        fill = (0.0, 0.0, 0.0, 0.0)
        f = str(v.get("fill", "black")).strip()
        # A fill belongs to one stroke only when the path is one cubic (as we write them).
        if f.lower() not in ("none", "") and len(segs) == 1:
            frgba = parse_css_color(f, name=f"fill of {what}")
            fa = (frgba[3] if len(frgba) == 4 else 1.0) * _fraction(v, "fill-opacity", what)
            fill = (frgba[0], frgba[1], frgba[2], fa * opacity)
            rules.add(str(v.get("fill-rule", "nonzero")).strip())
        for seg in segs:
            pts.append(seg)
            ws.append(w)
            cols.append((*rgba[:3], alpha))
            fills.append(fill)
            owners.append(what)

    def walk(group, opacity: float) -> None:
        for el in group:
            if isinstance(el, (se.Group, se.Use)):
                what = _describe(el, counts)
                walk(el, opacity * own_opacity(el, what))
            elif isinstance(el, se.Shape):
                what = _describe(el, counts)
                shape(el, what, opacity * own_opacity(el, what))

    walk(doc, own_opacity(doc, _describe(doc, counts)))
    n = len(pts)
    points64 = torch.tensor(pts, dtype=torch.float64).reshape(n, 4, 2)
    widths64 = torch.tensor(ws, dtype=torch.float64).reshape(n)
    points, widths = points64.to(dtype), widths64.to(dtype)
    # What load_svg accepts, render_strokes must accept: finite coordinates and widths >= 0, also
    # after the cast (1e39 is finite in float64 but inf in float32).
    for name, t, t64 in (("coordinates that are", points, points64),
                         ("a stroke width that is", widths, widths64)):  # fmt: skip
        bad = ~torch.isfinite(t.reshape(n, -1)).all(1) if n else torch.zeros(0, dtype=torch.bool)
        if bool(bad.any()):
            k = int(bad.nonzero()[0])
            why = "not finite" if not torch.isfinite(t64[k]).all() else f"beyond {dtype}'s range"
            raise ValueError(f"{owners[k]} has {name} {why} (stroke {k})")
    colors = torch.tensor(cols, dtype=torch.float64).reshape(n, 4).clamp(0.0, 1.0).to(dtype)
    fill_t = torch.tensor(fills, dtype=torch.float64).reshape(n, 4).clamp(0.0, 1.0).to(dtype)
    if len(rules) > 1 or not rules <= {"evenodd", "nonzero"}:
        raise ValueError(f"fills must share one fill-rule, evenodd or nonzero, got {sorted(rules)}")
    rule = rules.pop() if rules else "evenodd"
    return SvgStrokes(points, widths, colors, height, width, fill_t, rule)

"""A self-contained HTML page showing input, sketch and overlay side by side.

The page links its media with relative URLs, so the folder can be moved, zipped or opened from
``file://`` as is (no server, no script needed to play). Each panel's element follows the file:
``.svg`` -> ``<img>`` (browsers run SMIL animations in images) or the SVG inline,
``.webm``/``.mp4`` -> ``<video autoplay loop muted playsinline>``, ``.gif``/``.png``/``.jpg`` ->
``<img>``. Browsers do not decode this project's ``.mp4`` (MPEG-4 Part 2): link ``.webm`` or
``.gif`` for the page (:func:`vecsketch.export.export_all` does).
"""

from __future__ import annotations

import html as _html
import os
from pathlib import Path
from urllib.parse import quote

from vecsketch._checks import describe
from vecsketch.atomic import write_text_atomic

__all__ = ["html_page"]

_VIDEO = (".webm", ".mp4", ".m4v", ".ogv")
_IMAGE = (".svg", ".gif", ".png", ".jpg", ".jpeg", ".webp")


def _relative(name: str, value: str | os.PathLike, out_dir: Path) -> Path:
    if not isinstance(value, (str, os.PathLike)):
        raise TypeError(f"{name} must be a file name or path, got {describe(value)}")
    path = Path(value)
    full = path if path.is_absolute() else out_dir / path
    if not full.is_file():
        raise FileNotFoundError(f"{name}: file not found: {full}")
    if full.suffix.lower() not in _VIDEO + _IMAGE:
        raise ValueError(f"{name} must be one of {', '.join(_VIDEO + _IMAGE)}, got {full.name!r}")
    return Path(os.path.relpath(full.resolve(), out_dir.resolve()))


def _panel(label: str, rel: Path, out_dir: Path, width: int, inline_svg: bool) -> str:
    url = _html.escape(quote(rel.as_posix()), quote=True)
    suffix = rel.suffix.lower()
    alt = _html.escape(label, quote=True)
    if suffix == ".svg" and inline_svg:
        text = (out_dir / rel).read_text(encoding="utf-8")
        if text.startswith("<?xml"):
            text = text[text.index("?>") + 2 :]
        media = f'<div class="inline" style="width:{width}px">{text}</div>'
    elif suffix in _VIDEO:
        media = (f'<video src="{url}" width="{width}" autoplay loop muted playsinline '
                 f'title="{alt}"></video>')  # fmt: skip
    else:
        media = f'<img src="{url}" width="{width}" alt="{alt}">'
    return f"<figure>{media}<figcaption>{_html.escape(label)}</figcaption></figure>"


def html_page(
    out_dir: str | os.PathLike,
    *,
    sketch: str | os.PathLike = "sketch.svg",
    original: str | os.PathLike | None = None,
    overlay: str | os.PathLike | None = None,
    title: str = "vecsketch sketch video",
    width: int = 320,
    inline_svg: bool = False,
    filename: str = "index.html",
) -> Path:
    """Write ``out_dir/index.html`` showing [input | sketch | overlay].

    Args:
        out_dir: the folder holding the media (the page is written there).
        sketch: the animated SVG (or any media) relative to ``out_dir`` (or absolute).
        original: the input video as ``.webm``/``.gif`` (or None to leave the panel out).
        overlay: the sketch over the input (``.webm``/``.gif``), or None.
        title: page title and heading.
        width: display width of each panel in CSS pixels.
        inline_svg: put an ``.svg`` sketch's markup into the page instead of an ``<img>`` (it
            can then be scripted, e.g. ``svg.setCurrentTime(t)``).
        filename: the page's file name.
    Returns:
        The page's path. Raises ``FileNotFoundError`` naming the argument whose file is missing.
    """
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise FileNotFoundError(f"out_dir: folder not found: {out_dir}")
    if isinstance(width, bool) or not isinstance(width, int) or width < 1:
        raise ValueError(f"width must be a positive int (CSS pixels), got {width!r}")
    panels = []
    for name, label, value in (("original", "input", original), ("sketch", "sketch", sketch),
                               ("overlay", "overlay", overlay)):  # fmt: skip
        if value is not None:
            rel = _relative(name, value, out_dir)
            panels.append(_panel(label, rel, out_dir, width, inline_svg and name == "sketch"))
    t = _html.escape(title)
    page = f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>{t}</title>
<style>
  body {{ font-family: sans-serif; margin: 1.5em; background: #fafafa; color: #222; }}
  .row {{ display: flex; flex-wrap: wrap; gap: 1em; align-items: flex-start; }}
  figure {{ margin: 0; }}
  figure img, figure video, figure .inline svg {{ display: block; background: #fff;
    border: 1px solid #ddd; height: auto; }}
  figure .inline svg {{ width: 100%; }}
  figcaption {{ text-align: center; margin-top: 0.3em; color: #555; }}
</style>
</head>
<body>
<h1>{t}</h1>
<div class="row">
{chr(10).join(panels)}
</div>
</body>
</html>
"""
    return write_text_atomic(out_dir / filename, page)

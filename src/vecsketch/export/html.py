"""The page a user inspects a sketch video with: input, sketch and overlay on one clock.

``index.html`` shows [input | sketch | overlay] side by side and works from ``file://`` as is
(relative links, the script and styles inline: no server, no network). When the frame count and
rate are known (``video=`` or read from our animated SVG) the page is a *viewer*: the sketch SVG
is inlined with its SMIL clock paused, and one ``requestAnimationFrame`` loop seeks every video
to the middle of frame k = floor(t * fps) mod T and moves the SVG (``svg.setCurrentTime``) and
the label to k once every video has presented it, so the panels never drift apart (a slow
decoder skips frames instead) and pausing stops them all (docs/export.md). Controls:
play/pause (space), previous/next frame (the buttons, ← →; Home/End), a frame slider, the label
"frame k / T" (k counts from 0 like the files ``frame_00000...``), the stroke count and fps. The
page also lists every output in its folder with links (files and folders, e.g. ``svg/``, ``png/``,
``sketch.npz``, ``atlas.pt`` and ``atlas/`` when present). ``window.vecsketchViewer`` exposes
``seek(k)``, ``step(d)``, ``play()``, ``pause()``, ``state()`` and ``settled()`` (used by the
browser test).

Panel elements by file: ``.svg`` -> inline markup (or ``<img>``, which runs its own clock),
``.webm``/``.mp4`` -> ``<video>`` (several files for one panel become ``<source>`` alternatives,
the first one the browser can decode plays; an MP4's ``type`` names its real codec, so browsers
skip an MPEG-4 Part 2 file), ``.gif``/``.png``/``.jpg`` -> ``<img>`` (a GIF cannot be seeked:
it plays on its own clock, and its caption says so). Without timing the page is the plain side
by side view with the videos autoplaying and looping.
"""

from __future__ import annotations

import html as _html
import os
import re
from collections.abc import Sequence
from pathlib import Path
from urllib.parse import quote

from vecsketch._checks import describe
from vecsketch.atomic import write_text_atomic
from vecsketch.export.fills import require_video
from vecsketch.export.previews import mp4_codec, playable_fps
from vecsketch.sketch_video import SketchVideo

__all__ = ["html_page"]

_VIDEO = (".webm", ".mp4", ".m4v", ".ogv")
_IMAGE = (".svg", ".gif", ".png", ".jpg", ".jpeg", ".webp")
_LIST_FOLDER_FILES = 16  # folders with at most this many files get a link per file
_KINDS = {".svg": "SVG", ".png": "PNG", ".gif": "GIF", ".webm": "WebM", ".npz": "sketch data",
          ".pt": "PyTorch weights", ".json": "JSON", ".html": "page"}  # fmt: skip
_MIME = {".webm": "video/webm", ".mp4": "video/mp4", ".m4v": "video/mp4", ".ogv": "video/ogg"}

Media = str | os.PathLike | Sequence[str | os.PathLike]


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


def _media(name: str, value: Media, out_dir: Path) -> list[Path]:
    """One file, or alternatives of one video (``.webm``/``.mp4`` ...), relative to out_dir."""
    if isinstance(value, (str, os.PathLike)):
        return [_relative(name, value, out_dir)]
    if not isinstance(value, Sequence) or not value:
        raise TypeError(
            f"{name} must be a file name or a non-empty list of video files, got {describe(value)}"
        )
    rels = [_relative(f"{name}[{i}]", v, out_dir) for i, v in enumerate(value)]
    if len(rels) > 1 and any(r.suffix.lower() not in _VIDEO for r in rels):
        raise ValueError(
            f"{name}: several files must all be videos ({', '.join(_VIDEO)}), got "
            f"{[r.name for r in rels]}"
        )
    return rels


def _url(rel: Path) -> str:
    # The file name's own bytes, percent-encoded: also a name that is not UTF-8 (os.fsencode
    # gives back the bytes Python decoded with surrogate escapes) links to its file.
    return _html.escape(quote(os.fsencode(rel.as_posix())), quote=True)


def _shown(name: str) -> str:
    """A file name as text for the page: a name that is not UTF-8 has its undecodable bytes
    written as ``\\xNN`` (they would make the page itself impossible to encode)."""
    raw = os.fsencode(name)
    return _html.escape(raw.decode("utf-8", "backslashreplace"))


def _video_type(full: Path) -> str:
    mime = _MIME[full.suffix.lower()]
    if mime == "video/mp4":
        codec = mp4_codec(full)
        if codec:
            return f'{mime}; codecs="{codec}"'
    return mime


def _svg_markup(path: Path) -> str:
    text = path.read_text(encoding="utf-8")
    if text.startswith("<?xml"):
        text = text[text.index("?>") + 2 :]
    return text


_ANIMATE = re.compile(r"<animate\b[^>]*>")
_ATTR = re.compile(r'\b(attributeName|dur|keyTimes)="([^"]*)"')


def _svg_timing(text: str) -> tuple[int, float, int] | None:
    """(T, fps, N) of our animated SVG (its first ``d`` animation), None for any other SVG."""
    for m in _ANIMATE.finditer(text):
        attrs = dict(_ATTR.findall(m.group(0)))
        if attrs.get("attributeName") != "d" or not attrs.get("dur", "").endswith("s"):
            continue
        try:
            frames = len(attrs["keyTimes"].split(";"))
            seconds = float(attrs["dur"][:-1])
        except (KeyError, ValueError):
            return None
        if not seconds > 0:
            return None
        return frames, frames / seconds, len(re.findall(r"<path\b", text))
    return None


# The viewer's clock and controls (inline: the page works from file:// without a server).
_SCRIPT = """\
(function () {
  "use strict";
  // One clock drives every panel: a position in frames, pos = base + elapsed * fps while
  // playing, and the wanted frame k = floor(pos) mod T. Every <video> (never playing on its own)
  // is seeked to the middle of frame k, (k + 0.5) / fps, which lies inside frame k's interval
  // [k / fps, (k + 1) / fps) of the video's time stamps and of the SVG's discrete animation.
  // The inline SVG (its SMIL clock paused) and the label move to k only once every video has
  // presented frame k, so the panels always show the same frame; a video that decodes too
  // slowly for the rate makes the page skip frames, never drift.
  var root = document.getElementById("vs-viewer");
  var T = parseInt(root.getAttribute("data-frames"), 10);
  var fps = parseFloat(root.getAttribute("data-fps"));
  // The movies' own rate: a clip's rate that players do not take is written as one they do
  // (vecsketch.export.previews.playable_fps), so frame k lies at another time in them.
  var movieFps = parseFloat(root.getAttribute("data-movie-fps")) || fps;
  var svg = root.querySelector("#vs-panels svg");
  var videos = Array.prototype.slice.call(root.querySelectorAll("#vs-panels video"));
  var playBtn = document.getElementById("vs-play");
  var slider = document.getElementById("vs-slider");
  var label = document.getElementById("vs-frame");
  var rvfc = "requestVideoFrameCallback" in HTMLVideoElement.prototype;
  var playing = false, base = 0, baseNow = 0, want = 0, frame = -1;
  var shown = videos.map(function () { return null; });  // presented frame time per video
  var idle = videos.map(function () { return 0; });  // animation frames since its seek ended

  function mod(k) { return ((k % T) + T) % T; }
  function position() {
    return playing ? base + (performance.now() - baseNow) * fps / 1000 : base;
  }
  function target() { return (want + 0.5) / movieFps; }
  function atTarget(v) { return Math.abs(v.currentTime - target()) <= 1e-4; }
  function syncVideo(v) {
    // A video without metadata or still seeking is set again on its next loadedmetadata /
    // seeked event, so seeks never pile up while playing.
    if (v.readyState === 0 || v.seeking || atTarget(v)) return;
    idle[videos.indexOf(v)] = 0;
    v.currentTime = target();
  }
  function presented(i) {
    // Frame time stamps are k / fps, rounded (WebM keeps milliseconds): the nearest k. A
    // browser without requestVideoFrameCallback, or a seek that kept the same picture (no
    // new frame to present), counts as presented once the seek is a few frames old.
    var v = videos[i];
    if (v.seeking || !atTarget(v) || v.readyState < 2) return false;
    return shownFrame(i) === want || !rvfc || idle[i] > 8;
  }
  function shownFrame(i) { return shown[i] === null ? null : Math.round(shown[i] * movieFps); }
  function show() {
    if (frame === want || !videos.every(function (v, i) { return presented(i); })) return;
    frame = want;
    if (svg) svg.setCurrentTime((want + 0.5) / fps);
    slider.value = String(frame);
    label.textContent = "frame " + frame + " / " + T;
  }
  function request(k) {
    want = k;
    videos.forEach(syncVideo);
    show();
  }
  function setPlaying(on) {
    playing = on;
    playBtn.textContent = on ? "pause" : "play";
    playBtn.setAttribute("aria-pressed", on ? "true" : "false");
  }
  function play() {
    if (playing) return;
    base = mod(Math.floor(base)) + (base - Math.floor(base));
    baseNow = performance.now();
    setPlaying(true);
  }
  function pause() {
    if (!playing) return;
    base = position();
    setPlaying(false);
    request(mod(Math.floor(base)));
  }
  function seek(k) {
    pause();
    k = mod(Math.round(Number(k)));
    base = k;
    request(k);
  }
  function tick() {
    idle = idle.map(function (n, i) { return videos[i].seeking ? 0 : n + 1; });
    if (playing) {
      var k = mod(Math.floor(position()));
      if (k !== want) request(k);
    }
    show();
    window.requestAnimationFrame(tick);
  }

  if (svg) svg.pauseAnimations();
  videos.forEach(function (v, i) {
    v.pause();
    v.addEventListener("loadedmetadata", function () { syncVideo(v); });
    v.addEventListener("seeked", function () { idle[i] = 0; syncVideo(v); show(); });
    v.addEventListener("play", function () { v.pause(); });  // the clock decides, not the element
    if (rvfc) {
      v.requestVideoFrameCallback(function onFrame(now, meta) {
        shown[i] = meta.mediaTime;
        show();
        v.requestVideoFrameCallback(onFrame);
      });
    }
  });
  playBtn.addEventListener("click", function () { if (playing) pause(); else play(); });
  document.getElementById("vs-prev").addEventListener("click", function () { seek(want - 1); });
  document.getElementById("vs-next").addEventListener("click", function () { seek(want + 1); });
  slider.addEventListener("input", function () { seek(slider.value); });
  window.addEventListener("keydown", function (e) {
    if (e.ctrlKey || e.altKey || e.metaKey) return;
    var keys = { ArrowLeft: -1, ArrowRight: 1 };
    if (e.key in keys) seek(want + keys[e.key]);
    else if (e.key === "Home") seek(0);
    else if (e.key === "End") seek(T - 1);
    else if (e.key === " ") { if (playing) pause(); else play(); }
    else return;
    // Also stops the focused slider or button from acting on the same key a second time.
    e.preventDefault();
  }, true);
  window.addEventListener("keyup", function (e) { if (e.key === " ") e.preventDefault(); }, true);

  // For tests and the console: the same actions as the controls, and what every panel shows.
  window.vecsketchViewer = {
    frames: T, fps: fps,
    seek: seek, play: play, pause: pause,
    step: function (d) { seek(want + d); },
    state: function () {
      return {
        frame: frame, wanted: want, playing: playing, position: position(),
        label: label.textContent, slider: Number(slider.value),
        svgTime: svg ? svg.getCurrentTime() : null,
        svgPaused: svg ? svg.animationsPaused() : null,
        videos: videos.map(function (v, i) {
          return { src: v.currentSrc, time: v.currentTime, duration: v.duration,
                   width: v.videoWidth, height: v.videoHeight, seeking: v.seeking,
                   readyState: v.readyState, paused: v.paused,
                   error: v.error ? v.error.code : null,
                   shown: shownFrame(i) };
        })
      };
    },
    // Resolves once every panel shows the wanted frame: each video has presented it
    // (requestVideoFrameCallback's media time, where the browser has it), not only seeked.
    settled: function () {
      return new Promise(function (resolve, reject) {
        var t0 = performance.now();
        (function check() {
          var bad = videos.filter(function (v) { return v.error !== null; });
          if (bad.length) return reject(new Error("video error " + bad[0].error.code));
          if (frame === want && videos.every(function (v, i) {
            return presented(i) && (!rvfc || shownFrame(i) === want);
          })) {
            return resolve(true);
          }
          if (performance.now() - t0 > 10000) return reject(new Error("panels did not settle"));
          window.setTimeout(check, 10);
        })();
      });
    }
  };
  request(0);
  play();
  window.requestAnimationFrame(tick);
})();
"""


def _panel(label: str, rels: list[Path], out_dir: Path, width: int, inline_svg: bool,
           viewer: bool) -> str:  # fmt: skip
    first = rels[0]
    suffix = first.suffix.lower()
    alt = _html.escape(label, quote=True)
    caption = _html.escape(label)
    if suffix == ".svg" and inline_svg:
        media = f'<div class="inline" style="width:{width}px">{_svg_markup(out_dir / first)}</div>'
    elif suffix in _VIDEO:
        sources = "".join(
            f'<source src="{_url(r)}" type="{_html.escape(_video_type(out_dir / r), quote=True)}">'
            for r in rels
        )
        # In the viewer the page's clock sets currentTime; the elements never play by themselves.
        own = "" if viewer else " autoplay loop"
        media = (f'<video width="{width}" muted playsinline preload="auto"{own} title="{alt}">'
                 f"{sources}</video>")  # fmt: skip
    else:
        media = f'<img src="{_url(first)}" width="{width}" alt="{alt}">'
        if viewer and suffix in (".gif", ".svg", ".webp"):  # animated images cannot be seeked
            caption += ' <span class="note">(plays on its own clock)</span>'
    return f"<figure>{media}<figcaption>{caption}</figcaption></figure>"


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB"):
        if n < 1000 or unit == "MB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return ""


def _kind(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix in (".mp4", ".m4v"):
        codec = mp4_codec(path) or ""
        if codec.startswith(("avc1", "avc3")):
            return "H.264"
        if codec == "mp4v":
            return "MPEG-4 Part 2: desktop players, not browsers"
        return codec or "MP4"
    return _KINDS.get(suffix, suffix.lstrip(".").upper())


def _hidden(rel: Path) -> bool:
    return any(part.startswith(".") for part in rel.parts)  # temporaries, editor files


def _file_item(out_dir: Path, path: Path) -> str:
    rel = path.relative_to(out_dir)
    note = f"{_kind(path)}, {_size(path.stat().st_size)}"
    return (f'<li><a href="{_url(rel)}">{_shown(rel.as_posix())}</a> '
            f'<span class="note">{_html.escape(note)}</span></li>')  # fmt: skip


def _outputs(out_dir: Path, page: str) -> str:
    """A list linking every file and folder in out_dir (folders: their files when few)."""
    items = []
    for p in sorted(out_dir.iterdir(), key=lambda p: (p.is_dir(), p.name)):
        rel = Path(p.name)
        if _hidden(rel) or p.name == page:
            continue
        if p.is_file():
            items.append(_file_item(out_dir, p))
        elif p.is_dir():
            files = sorted(f for f in p.rglob("*") if f.is_file() and not _hidden(f.relative_to(p)))
            inner = ""
            if len(files) <= _LIST_FOLDER_FILES:
                inner = "<ul>" + "".join(_file_item(out_dir, f) for f in files) + "</ul>"
            items.append(f'<li><a href="{_url(rel)}/">{_shown(p.name)}/</a> '
                         f'<span class="note">folder, {len(files)} files</span>{inner}</li>')  # fmt: skip
    return "<ul>\n" + "\n".join(items) + "\n</ul>"


def _controls(frames: int, fps: float, strokes: int) -> str:
    return f"""<div id="vs-controls" class="controls">
<button type="button" id="vs-prev" title="previous frame (left arrow)">&#9664; prev</button>
<button type="button" id="vs-play" title="play / pause (space)" aria-pressed="false">play</button>
<button type="button" id="vs-next" title="next frame (right arrow)">next &#9654;</button>
<input type="range" id="vs-slider" min="0" max="{frames - 1}" step="1" value="0" aria-label="frame">
<span id="vs-frame" class="frame">frame 0 / {frames}</span>
<span id="vs-info" class="note">{strokes} strokes &middot; {fps:g} fps &middot; {frames} frames, \
{frames / fps:.2f} s</span>
</div>"""


def html_page(
    out_dir: str | os.PathLike,
    *,
    sketch: Media = "sketch.svg",
    original: Media | None = None,
    overlay: Media | None = None,
    title: str = "vecsketch sketch video",
    width: int = 320,
    inline_svg: bool | None = None,
    filename: str = "index.html",
    video: SketchVideo | None = None,
) -> Path:
    """Write ``out_dir/index.html``: [input | sketch | overlay] on one clock (module docstring).

    Args:
        out_dir: the folder holding the media (the page is written there and lists its files).
        sketch: the animated SVG (or any media) relative to ``out_dir`` (or absolute).
        original: the input video (``.webm``/``.mp4``, or a list of both: alternatives, the
            first the browser plays is shown; ``.gif`` plays on its own clock), or None.
        overlay: the sketch over the input, as ``original``, or None.
        title: page title and heading.
        width: display width of each panel in CSS pixels.
        inline_svg: put an ``.svg`` sketch's markup into the page (so the viewer can drive it)
            instead of an ``<img>`` (which runs its own clock). None: inline when the page is
            a viewer.
        filename: the page's file name.
        video: the sketch video (T frames, N strokes, fps) the media show; gives the viewer its
            frame count, rate and stroke count. None reads them from the sketch when it is our
            animated SVG; without them the page has no controls and the videos autoplay.
    Returns:
        The page's path. Raises ``FileNotFoundError`` naming the argument whose file is missing.
    """
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise FileNotFoundError(f"out_dir: folder not found: {out_dir}")
    if isinstance(width, bool) or not isinstance(width, int) or width < 1:
        raise ValueError(f"width must be a positive int (CSS pixels), got {width!r}")
    if inline_svg is not None and not isinstance(inline_svg, bool):
        raise TypeError(f"inline_svg must be True, False or None, got {describe(inline_svg)}")
    if video is not None:
        require_video("video", video)
    media = {}
    for name, value in (("original", original), ("sketch", sketch), ("overlay", overlay)):
        if value is not None:
            media[name] = _media(name, value, out_dir)
    timing = None
    if video is not None:
        timing = (video.num_frames, float(video.fps), video.num_strokes)
    elif "sketch" in media and media["sketch"][0].suffix.lower() == ".svg":
        timing = _svg_timing((out_dir / media["sketch"][0]).read_text(encoding="utf-8"))
    viewer = timing is not None
    inline = viewer if inline_svg is None else inline_svg
    panels = [
        _panel({"original": "input"}.get(name, name), rels, out_dir, width,
               inline and name == "sketch", viewer)
        for name, rels in media.items()
    ]  # fmt: skip
    t = _html.escape(title)
    if viewer:
        assert timing is not None  # viewer means a timing was found
        frames, fps, strokes = timing
        data = f' data-frames="{frames}" data-fps="{fps!r}" data-strokes="{strokes}"'
        movie_fps = playable_fps(fps, "movie") if fps > 0 else fps
        if movie_fps != fps:
            data += f' data-movie-fps="{movie_fps!r}"'
        controls = _controls(frames, fps, strokes)
        script = f"<script>\n{_SCRIPT}</script>"
    else:
        data = controls = script = ""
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
  .controls {{ display: flex; flex-wrap: wrap; gap: 0.6em; align-items: center; margin: 1em 0; }}
  .controls input[type=range] {{ width: 320px; }}
  .frame {{ font-variant-numeric: tabular-nums; min-width: 9em; }}
  .note {{ color: #777; font-size: 0.9em; }}
  #vs-outputs ul {{ margin: 0.2em 0; }}
</style>
</head>
<body>
<h1>{t}</h1>
<main id="vs-viewer"{data}>
<div class="row" id="vs-panels">
{chr(10).join(panels)}
</div>
{controls}
</main>
<section id="vs-outputs">
<h2>Outputs</h2>
{_outputs(out_dir, filename)}
</section>
{script}
</body>
</html>
"""
    return write_text_atomic(out_dir / filename, page)

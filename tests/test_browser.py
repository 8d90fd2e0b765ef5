"""The animated SVG and the viewer page in a real browser: headless Chromium against our render.

Run with ``pytest -m browser`` (``.ci/run`` does when Chromium is installed). Skips when no
Chromium binary exists; fails when one exists and the picture or the timing is wrong.

The viewer test drives ``index.html`` through Chromium's DevTools protocol (over
``--remote-debugging-pipe``: no port, no extra package): real key presses and mouse clicks on
the controls, then the page's state (``window.vecsketchViewer.state()``) and a screenshot whose
panels are compared with the frames they must show.

For each time s the test writes a page with the animated SVG inline that, on load, calls
``svg.pauseAnimations(); svg.setCurrentTime(s)``, screenshots it with Chromium's command line
and compares the screenshot with ``vecsketch.export.render`` of the frame that must be showing,
floor(s * fps) mod T (times are mid-frame, one after the loop wrapped).

Thresholds. Chromium (Skia) anti-aliases with analytic area coverage of a 1-px box; our
rasterizer prefilters with a 2.15-px kernel, so edge pixels differ by up to ~0.35 while the
strokes coincide (the same difference as against resvg in test_svg.py). "Ink" is a pixel whose
mean RGB is below 0.75 (the strokes here are coloured and translucent, so the 0.5 cut of
test_svg.py would split many stroke pixels arbitrarily). Measured with Chromium 156 on this
scene, right frame: mean absolute difference 0.0028-0.0033, ink IoU 0.938-0.968. The same
screenshots against our render moved by half a pixel: MAD 0.0106, IoU 0.818-0.852; by one pixel:
MAD 0.020, IoU 0.67-0.72; against the neighbouring frames: IoU 0.23-0.36. Bounds: MAD < 0.01 and
IoU > 0.9 (each about 3x / 0.04 from the measured values, room for other Chromium versions),
which a half-pixel geometric error fails; and the neighbouring frames must score IoU < 0.7, so
the scene moves enough that a timing off by one frame cannot pass.
"""

from __future__ import annotations

import base64
import json
import math
import os
import select
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from vecsketch import export as E
from vecsketch.sketch_video import SketchVideo

pytestmark = pytest.mark.browser

H, W, T, FPS = 96, 128, 6, 4.0
# Chromium 156's headless screenshots of windows smaller than about 200 x 150 px come out only
# partly painted, so the window is larger and the canvas is cropped from its top-left corner.
WINDOW = (max(W, 640), max(H, 480))
MAD_MAX, IOU_MIN, IOU_WRONG_FRAME_MAX = 0.01, 0.9, 0.7
INK = 0.75  # mean RGB below this is ink


def _chromium() -> str | None:
    for name in (os.environ.get("VECSKETCH_CHROMIUM"), "chromium", "chromium-browser"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _scene() -> SketchVideo:
    """Strokes moving 4-8 px per frame, with varying widths, colours, opacity and one fill."""
    g = torch.Generator().manual_seed(7)
    N = 10
    start = torch.rand(N, 1, 2, generator=g, dtype=torch.float64) * torch.tensor([80.0, 50.0])
    start = start + torch.tensor([24.0, 22.0])
    steps = (torch.rand(N, 3, 2, generator=g, dtype=torch.float64) * 2 - 1) * 14
    base = torch.cat([start, start + steps.cumsum(1)], 1)
    drop = torch.tensor([[40.0, 70], [14, 40], [66, 40], [40, 70]], dtype=torch.float64)
    base = torch.cat([base[:4], drop[None], base[4:]])  # stroke 4 is closed: filled below
    c = torch.tensor([W / 2, H / 2], dtype=torch.float64)
    frames = []
    for t in range(T):
        a = 0.15 * t
        R = torch.tensor(
            [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=torch.float64
        )
        frames.append((base - c) @ R.T + c + torch.tensor([4.0 * t - 10, 2.0 * math.sin(t)]))
    points = torch.stack(frames).float()
    widths = (2.0 + torch.rand(N + 1, generator=g) * 2) * (1 + 0.3 * torch.sin(torch.arange(T)))[
        :, None
    ]
    colors = torch.rand(N + 1, 4, generator=g) * 0.6
    colors[:, 3] = 0.7 + 0.3 * torch.rand(N + 1, generator=g)
    colors[0] = torch.tensor([0.0, 0.0, 0.0, 1.0])
    video = SketchVideo(points, widths.float(), colors, H, W, FPS)
    return E.fill_closed(video, (1.0, 0.75, 0.2, 0.9), loops=False)


def _screenshot(chromium: str, svg_text: str, seconds: float, tmp: Path) -> np.ndarray:
    from PIL import Image

    body = svg_text[svg_text.index("?>") + 2 :]  # inline: drop the XML declaration
    page = tmp / f"page_{seconds:.4f}.html"
    page.write_text(
        "<!DOCTYPE html><html><head><meta charset='utf-8'><style>html,body{margin:0;padding:0;"
        "overflow:hidden;background:#fff}svg{display:block}</style></head><body>"
        f"{body}<script>window.addEventListener('load',function(){{"
        "var s=document.querySelector('svg');s.pauseAnimations();"
        f"s.setCurrentTime({seconds!r});}});</script></body></html>",
        encoding="utf-8",
    )
    shot = tmp / f"shot_{seconds:.4f}.png"
    cmd = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
           "--no-first-run", "--disable-background-networking", "--disable-component-update",
           "--disable-sync", f"--user-data-dir={tmp / 'profile'}", f"--window-size={WINDOW[0]},{WINDOW[1]}",
           "--hide-scrollbars", "--force-device-scale-factor=1", "--force-color-profile=srgb",
           f"--screenshot={shot}", "--virtual-time-budget=1000", page.as_uri()]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and shot.is_file(), (
        f"chromium failed (exit {proc.returncode}): {proc.stderr[-2000:]}"
    )
    with Image.open(shot) as im:
        arr = np.asarray(im.convert("RGB"), dtype=np.float64) / 255.0
    assert arr.shape == (WINDOW[1], WINDOW[0], 3), f"screenshot is {arr.shape[1]}x{arr.shape[0]}"
    assert arr[H:].min() == 1.0 and arr[:, W:].min() == 1.0, "something drawn outside the canvas"
    return arr[:H, :W]


def _iou_ink(a: np.ndarray, b: np.ndarray) -> float:
    da, db = a.mean(-1) < INK, b.mean(-1) < INK
    return float((da & db).sum() / max((da | db).sum(), 1))


def test_animated_svg_in_chromium_matches_our_frames(tmp_path):
    chromium = _chromium()
    if chromium is None:
        pytest.skip("no chromium binary on PATH (apt-get install chromium)")
    video = _scene()
    assert E.get_fills(video) is not None and E.get_fills(video).strokes == (4,)
    ours = E.render(video).permute(0, 2, 3, 1).double().numpy()  # (T, H, W, 3)
    svg_text = E.animated_svg_string(video)
    report = []
    for t_show in (0, 2, 3, 5, T + 1):  # the last one is frame 1 of the second loop
        frame = t_show % T
        shot = _screenshot(chromium, svg_text, (t_show + 0.5) / FPS, tmp_path)
        mad = float(np.abs(shot - ours[frame]).mean())
        iou = _iou_ink(shot, ours[frame])
        wrong = max(_iou_ink(shot, ours[(frame + d) % T]) for d in (-1, 1))
        report.append(f"t={t_show} frame={frame} mad={mad:.4f} iou={iou:.3f} wrong={wrong:.3f}")
        assert mad < MAD_MAX and iou > IOU_MIN, "\n".join(report)
        assert wrong < IOU_WRONG_FRAME_MAX, "\n".join(report)
    print("\n".join(report))


def test_export_all_page_plays_from_file_url(tmp_path):
    """index.html from export_all, opened from file://: the input and overlay WebM videos
    decode (their bluish synthetic background shows in the left and right panels) and the
    animated SVG image shows its yellow fill in the middle panel."""
    chromium = _chromium()
    if chromium is None:
        pytest.skip("no chromium binary on PATH (apt-get install chromium)")
    from PIL import Image

    from vecsketch.data import demo_sketch, synthetic_clip

    clip = synthetic_clip(frames=4, size=64, seed=0)
    video = E.fill_closed(demo_sketch(clip), (1.0, 0.8, 0.2))
    out = E.export_all(video, tmp_path / "out", clip=clip, formats=["webm", "html"], progress=False)
    shot = tmp_path / "page.png"
    cmd = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
           "--no-first-run", "--disable-background-networking", "--disable-component-update",
           "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1100,500",
           "--hide-scrollbars", "--force-device-scale-factor=1", "--force-color-profile=srgb",
           f"--screenshot={shot}", "--virtual-time-budget=3000", out["html"].as_uri()]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and shot.is_file(), proc.stderr[-2000:]
    with Image.open(shot) as im:
        a = np.asarray(im.convert("RGB"), dtype=np.float64) / 255.0
    # Panels are 320 CSS px wide with 1-em gaps after a 1.5-em margin: x < 340 is the input,
    # 370..680 the sketch, > 710 the overlay (font-independent: only the heading's height varies).
    # The panels' rows are those of the overlay video (the controls below, under the input and
    # sketch panels, have a blue slider).
    bluish = (a[..., 2] - a[..., 0]) > 0.2
    yellow = (a[..., 0] > 0.9) & (a[..., 1] > 0.7) & (a[..., 2] < 0.4)
    assert bluish[:, :340].sum() > 20_000, "input video not shown"
    assert bluish[:, 710:].sum() > 20_000, "overlay video not shown"
    rows = np.flatnonzero(bluish[:, 710:].any(1))
    panel = slice(rows[0], rows[-1] + 1)
    assert yellow[panel, 370:680].sum() > 200 and bluish[panel, 370:680].sum() < 1000, (
        "sketch not shown"
    )


# ------------------------------------------------------------------------------ the viewer page

# Flags of every Chromium started here: no network, no first-run work, a fresh profile per test.
_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
          "--disable-background-networking", "--disable-component-update", "--disable-sync",
          "--hide-scrollbars", "--force-device-scale-factor=1",
          "--force-color-profile=srgb"]  # fmt: skip


class _DevTools:
    """Chromium's DevTools protocol over ``--remote-debugging-pipe``: JSON messages ending in
    NUL, read by Chromium from fd 3 and written to fd 4. Every wait is bounded (``timeout``)."""

    def __init__(self, chromium: str, tmp: Path, size: tuple[int, int], timeout: float = 60.0):
        import fcntl

        self.timeout, self._buf, self._id, self._events, self._session = timeout, b"", 0, [], None
        child_in, self._w = os.pipe()
        self._r, child_out = os.pipe()

        def pipes_to_3_and_4() -> None:  # in the child; copies above 10 first: no fd clobbered
            a = fcntl.fcntl(child_in, fcntl.F_DUPFD, 10)
            b = fcntl.fcntl(child_out, fcntl.F_DUPFD, 10)
            os.dup2(a, 3)
            os.dup2(b, 4)
            os.close(a)
            os.close(b)

        self._log = tmp / "chromium.log"
        with open(self._log, "wb") as log:
            self.proc = subprocess.Popen(
                [chromium, *_FLAGS, f"--user-data-dir={tmp / 'profile'}",
                 "--remote-debugging-pipe", f"--window-size={size[0]},{size[1]}", "about:blank"],
                stdin=subprocess.DEVNULL, stdout=log, stderr=log, close_fds=False,
                preexec_fn=pipes_to_3_and_4,
            )  # fmt: skip
        os.close(child_in)
        os.close(child_out)
        try:
            page = next(t for t in self.send("Target.getTargets")["targetInfos"]
                        if t["type"] == "page")  # fmt: skip
            self._session = self.send("Target.attachToTarget", targetId=page["targetId"],
                                      flatten=True)["sessionId"]  # fmt: skip
            self.send("Page.enable")
            self.send("Emulation.setDeviceMetricsOverride", width=size[0], height=size[1],
                      deviceScaleFactor=1, mobile=False)  # fmt: skip
        except BaseException:
            self.close()
            raise

    def _message(self, deadline: float) -> dict:
        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no answer from chromium; its log: {self.log_tail()}")
            if select.select([self._r], [], [], left)[0]:
                chunk = os.read(self._r, 1 << 20)
                if not chunk:
                    raise EOFError(f"chromium quit (exit {self.proc.poll()}): {self.log_tail()}")
                self._buf += chunk
        msg, self._buf = self._buf.split(b"\0", 1)
        return json.loads(msg)

    def log_tail(self) -> str:
        return self._log.read_text(errors="replace")[-2000:]

    def send(self, method: str, **params) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params}
        if self._session and not method.startswith(("Target.", "Browser.")):
            msg["sessionId"] = self._session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + self.timeout
        while True:
            m = self._message(deadline)
            if m.get("id") == self._id:
                assert "error" not in m, f"{method}: {m['error']}"
                return m.get("result", {})
            self._events.append(m)

    def wait_event(self, method: str) -> dict:
        deadline = time.monotonic() + self.timeout
        while True:
            for i, m in enumerate(self._events):
                if m.get("method") == method:
                    return self._events.pop(i)
            self._events.append(self._message(deadline))

    def js(self, expression: str):
        r = self.send("Runtime.evaluate", expression=expression, awaitPromise=True,
                      returnByValue=True)  # fmt: skip
        assert "exceptionDetails" not in r, f"{expression}: {r['exceptionDetails']}"
        return r["result"].get("value")

    def key(self, key: str, code: str, keycode: int) -> None:
        for kind in ("keyDown", "keyUp"):
            self.send("Input.dispatchKeyEvent", type=kind, key=key, code=code,
                      windowsVirtualKeyCode=keycode)  # fmt: skip

    def click(self, selector: str) -> None:
        x, y = self.js(f"(function(){{var r=document.querySelector({selector!r})"
                       ".getBoundingClientRect();return [r.x+r.width/2,r.y+r.height/2];})()")  # fmt: skip
        for kind in ("mousePressed", "mouseReleased"):
            self.send("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left",
                      clickCount=1)  # fmt: skip

    def screenshot(self, path: Path) -> np.ndarray:
        from PIL import Image

        path.write_bytes(
            base64.b64decode(self.send("Page.captureScreenshot", format="png")["data"])
        )
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"), dtype=np.float64) / 255.0

    def close(self) -> None:
        try:
            if self.proc.poll() is None:
                self.send("Browser.close")
            self.proc.wait(timeout=20)
        except (OSError, AssertionError, TimeoutError, EOFError, subprocess.TimeoutExpired):
            self.proc.kill()
            self.proc.wait()
        finally:
            os.close(self._w)
            os.close(self._r)


_KEYS = {"right": ("ArrowRight", "ArrowRight", 39), "left": ("ArrowLeft", "ArrowLeft", 37),
         "space": (" ", "Space", 32), "home": ("Home", "Home", 36)}  # fmt: skip
VT, VSIZE = 6, 64  # the viewer test's clip: 6 frames of 64 x 64 at the synthetic clip's 12 fps


def _panel_pixels(shot: np.ndarray, tools: _DevTools, selector: str) -> np.ndarray:
    """The panel's content box in the screenshot, area-averaged to the canvas (H, W, 3)."""
    from PIL import Image

    x, y, w, h = tools.js(
        f"(function(){{var e=document.querySelector({selector!r}),r=e.getBoundingClientRect();"
        "return [r.x+e.clientLeft,r.y+e.clientTop,e.clientWidth,e.clientHeight];})()"
    )
    x, y, w, h = (round(v) for v in (x, y, w, h))
    crop = (shot[y : y + h, x : x + w] * 255).round().astype(np.uint8)
    small = Image.fromarray(crop).resize((VSIZE, VSIZE), Image.BOX)
    return np.asarray(small, dtype=np.float64) / 255.0


def _in_frame(seconds: float, k: int, fps: float) -> bool:
    """A time shows frame k when it lies within half a frame of k's middle, (k + 0.5) / fps."""
    return abs(seconds - (k + 0.5) / fps) < 0.5 / fps


def test_viewer_page_drives_every_panel_from_one_clock(tmp_path):
    """export_all's index.html: step with keys, a button and the slider; every panel shows the
    frame the label names (state and screenshot); paused, nothing moves; the MP4 plays."""
    chromium = _chromium()
    if chromium is None:
        pytest.skip("no chromium binary on PATH (apt-get install chromium)")
    from vecsketch.data import demo_sketch, synthetic_clip
    from vecsketch.export.previews import mp4_codec

    clip = synthetic_clip(frames=VT, size=VSIZE, seed=0)
    video = E.fill_closed(demo_sketch(clip), (1.0, 0.8, 0.2))
    out = E.export_all(video, tmp_path / "out", clip=clip, progress=False)
    fps = video.fps
    truth = {  # what each panel must show, (T, H, W, 3)
        "#vs-panels video[title=input]": clip.frames.permute(0, 2, 3, 1).double().numpy(),
        "#vs-panels svg": E.render(video).permute(0, 2, 3, 1).double().numpy(),
        "#vs-panels video[title=overlay]": E.overlay_frames(video, clip.frames)
        .permute(0, 2, 3, 1).double().numpy(),
    }  # fmt: skip
    tools = _DevTools(chromium, tmp_path, (1100, 700))
    try:
        tools.send("Page.navigate", url=out["html"].as_uri())
        tools.wait_event("Page.loadEventFired")
        state = lambda: tools.js("vecsketchViewer.state()")  # noqa: E731
        key = lambda name: tools.key(*_KEYS[name])  # noqa: E731

        # Playing on load: the label moves through frames, the paused SVG clock follows it
        # (frame -1 until the videos presented their first frame).
        seen = set()
        for _ in range(200):  # bounded: stops once two frames were seen
            s = state()
            assert s["playing"] and s["svgPaused"], s
            if s["frame"] >= 0:
                assert s["label"] == f"frame {s['frame']} / {VT}", s
                assert _in_frame(s["svgTime"], s["frame"], fps), s
                seen.add(s["frame"])
            if len(seen) > 1:
                break
            time.sleep(0.03)
        assert len(seen) > 1, f"the viewer did not advance while playing: {s}"

        def settled_label() -> str:  # panels move once every video presented the frame
            r = tools.send("Runtime.evaluate", expression="vecsketchViewer.settled()",
                           awaitPromise=True, returnByValue=True)  # fmt: skip
            assert "exceptionDetails" not in r, json.dumps(state(), indent=1)
            return state()["label"]

        key("space")  # pause
        assert not state()["playing"]
        tools.js("(function(){var s=document.getElementById('vs-slider');s.value='2';"
                 "s.dispatchEvent(new Event('input'));})()")  # fmt: skip
        assert settled_label() == f"frame 2 / {VT}"
        key("right")
        assert settled_label() == f"frame 3 / {VT}"
        tools.click("#vs-next")
        assert settled_label() == f"frame 4 / {VT}"
        key("left")
        k = 3
        settled_label()
        s = state()
        report = json.dumps(s, indent=1)
        assert s["label"] == f"frame {k} / {VT}" and s["frame"] == k and s["slider"] == k, report
        assert not s["playing"] and _in_frame(s["svgTime"], k, fps), report
        assert len(s["videos"]) == 2, report
        for v in s["videos"]:
            assert _in_frame(v["time"], k, fps) and v["error"] is None, report
            assert v["shown"] == k and v["paused"], report  # the frame it presented
            assert v["width"] == VSIZE and abs(v["duration"] - VT / fps) < 0.5 / fps, report

        # The MP4 is H.264 and Chromium plays it (the page lists it first); Debian's chromium
        # has the decoder. Without it (or with an mp4v file) the WebM must play instead.
        codec = mp4_codec(out["input_mp4"])
        plays = codec and tools.js(f"document.createElement('video').canPlayType("
                                   f"'video/mp4; codecs=\"{codec}\"')")  # fmt: skip
        want = "input.mp4" if plays else "input.webm"
        assert s["videos"][0]["src"].endswith(want), (codec, plays, report)
        print(f"input panel plays {s['videos'][0]['src'].rsplit('/', 1)[1]} (codec {codec})")

        # The screenshot: each panel is nearest to frame k of what it must show.
        shot = tools.screenshot(tmp_path / "viewer.png")
        lines = []
        for selector, frames in truth.items():
            got = _panel_pixels(shot, tools, selector)
            mad = [float(np.abs(got - f).mean()) for f in frames]
            lines.append(f"{selector}: " + " ".join(f"{m:.3f}" for m in mad))
            assert int(np.argmin(mad)) == k, "\n".join(lines)
        print("\n".join(lines))

        # Wrapping: Home is frame 0, left from 0 is the last frame.
        key("home")
        key("left")
        assert settled_label() == f"frame {VT - 1} / {VT}"

        # Play, then pause with the button: after a second nothing has moved, all agree.
        key("space")
        assert state()["playing"]
        tools.click("#vs-play")
        settled_label()
        before = state()
        time.sleep(1.0)
        after = state()
        assert not before["playing"] and after == before, (before, after)
        k = after["frame"]
        assert after["label"] == f"frame {k} / {VT}" and _in_frame(after["svgTime"], k, fps)
        assert all(_in_frame(v["time"], k, fps) and v["shown"] == k for v in after["videos"])
    finally:
        tools.close()

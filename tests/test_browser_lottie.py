"""The Lottie JSON played by lottie-web in headless Chromium, against our render of the frames.

Run with ``pytest -m browser``. Needs Chromium (as ``tests/test_browser.py``) and lottie-web's
SVG player, which ``.ci/run`` installs from the npm registry outside the package
(``npm install --prefix .ci/node lottie-web@5.13.0``) and names in ``VECSKETCH_LOTTIE_WEB``;
without the variable the test looks in that same folder and skips, saying how to install it,
when the player is not there. Nothing is fetched at test time: a local HTTP server on
127.0.0.1 serves the page, the player and ``sketch.json`` from a temporary folder.

The page loads the exported JSON with the SVG renderer (``autoplay: false``) into a container of
the canvas' size; for the first, middle and last frame the test calls
``goToAndStop(frame, true)``, waits two animation frames, screenshots through the DevTools
protocol and compares the canvas with ``vecsketch.export.render`` of that frame.

Thresholds. lottie-web draws SVG paths that Chromium (Skia) anti-aliases with analytic area
coverage of a 1-px box; our rasterizer prefilters with a 2.15-px kernel, so the edge pixels of
the strokes differ while the strokes coincide (the same difference as the animated SVG in
``test_browser.py``). Measured with lottie-web 5.13.0 and Chromium 156 on the scene of
``test_browser.py`` (moving 4-8 px per frame, widths, colours, opacity, one fill): mean absolute
difference 0.0028-0.0033 and ink IoU 0.939-0.963 at the right frame, ink IoU 0.23-0.35 against
the neighbouring frames. Bounds as in ``test_browser.py``: MAD < 0.01 and IoU > 0.9 (about 3x / 0.04
from the measured values, room for other Chromium and lottie-web versions), and the neighbouring
frames must score IoU < 0.7, so a player one frame off cannot pass. Checked once by hand: a page that
seeks frame + 1 instead fails at once (frame 0 compared with frame 1's picture: MAD 0.053,
IoU 0.345).
"""

from __future__ import annotations

import functools
import http.server
import os
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest

from test_browser import INK, IOU_MIN, IOU_WRONG_FRAME_MAX, MAD_MAX, _chromium, _DevTools, _scene
from vecsketch import export as E

pytestmark = pytest.mark.browser

#: Where ``.ci/run`` installs the player when VECSKETCH_LOTTIE_WEB is not set.
DEFAULT_PLAYER = (
    Path(__file__).resolve().parents[1]
    / ".ci/node/node_modules/lottie-web/build/player/lottie_svg.min.js"
)


def _lottie_web() -> Path | None:
    """lottie-web's SVG player: the file VECSKETCH_LOTTIE_WEB names, else .ci/run's install."""
    named = os.environ.get("VECSKETCH_LOTTIE_WEB")
    if named:
        # Set (as .ci/run does) but missing is a broken install, not a reason to skip.
        assert Path(named).is_file(), f"VECSKETCH_LOTTIE_WEB={named} is not a file"
        return Path(named)
    return DEFAULT_PLAYER if DEFAULT_PLAYER.is_file() else None


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format, *args):  # noqa: A002 - the base class' name
        pass  # pytest's captured output stays readable


@pytest.fixture
def served(tmp_path):
    """A local HTTP server for a folder: yields (folder, base URL); shut down afterwards."""
    root = tmp_path / "site"
    root.mkdir()
    handler = functools.partial(_Quiet, directory=str(root))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield root, f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=10)


PAGE = """<!DOCTYPE html><html><head><meta charset="utf-8"><style>
html,body{{margin:0;padding:0;overflow:hidden;background:#fff}}
#anim{{width:{W}px;height:{H}px}}</style>
<script src="lottie_svg.min.js"></script></head><body><div id="anim"></div><script>
window.anim = lottie.loadAnimation({{container: document.getElementById('anim'),
  renderer: 'svg', loop: false, autoplay: false, path: 'sketch.json'}});
window.animReady = new Promise(function (ok, fail) {{
  anim.addEventListener('DOMLoaded', function () {{ ok(anim.totalFrames); }});
  anim.addEventListener('data_failed', function () {{ fail(new Error('data_failed')); }});
  setTimeout(function () {{ fail(new Error('not loaded after 20 s')); }}, 20000);
}});
// Seek, then resolve after two animation frames: the SVG is updated and painted.
window.showFrame = function (f) {{
  anim.goToAndStop(f, true);
  return new Promise(function (ok) {{ requestAnimationFrame(function () {{
    requestAnimationFrame(function () {{ ok(anim.currentFrame); }}); }}); }});
}};
</script></body></html>"""


def _iou_ink(a: np.ndarray, b: np.ndarray) -> float:
    da, db = a.mean(-1) < INK, b.mean(-1) < INK
    return float((da & db).sum() / max((da | db).sum(), 1))


def test_lottie_web_plays_our_json_as_we_render_it(tmp_path, served):
    chromium = _chromium()
    if chromium is None:
        pytest.skip("no chromium binary on PATH (apt-get install chromium)")
    player = _lottie_web()
    if player is None:
        pytest.skip(
            "lottie-web not installed: npm install --prefix .ci/node lottie-web@5.13.0 "
            "(or set VECSKETCH_LOTTIE_WEB to its build/player/lottie_svg.min.js)"
        )
    root, url = served
    video = _scene()
    T, H, W = video.num_frames, video.height, video.width
    E.export_lottie(video, root / "sketch.json")
    shutil.copy(player, root / "lottie_svg.min.js")
    (root / "index.html").write_text(PAGE.format(W=W, H=H), encoding="utf-8")
    ours = E.render(video).permute(0, 2, 3, 1).double().numpy()  # (T, H, W, 3)
    # The window is larger than the canvas (Chromium's headless screenshots of small windows
    # come out partly painted, see test_browser.py); the canvas is its top-left corner.
    size = (max(W, 640), max(H, 480))
    tools = _DevTools(chromium, tmp_path, size)
    report = []
    try:
        tools.send("Page.navigate", url=f"{url}/index.html")
        tools.wait_event("Page.loadEventFired")
        assert tools.js("animReady") == T, "lottie-web read another frame count"
        for frame in (0, T // 2, T - 1):  # first, middle, last
            assert tools.js(f"showFrame({frame})") == frame
            shot = tools.screenshot(tmp_path / f"lottie_{frame}.png")
            assert shot.shape == (size[1], size[0], 3), shot.shape
            assert shot[H:].min() == 1.0 and shot[:, W:].min() == 1.0, (
                "something drawn outside the canvas"
            )
            got = shot[:H, :W]
            mad = float(np.abs(got - ours[frame]).mean())
            iou = _iou_ink(got, ours[frame])
            wrong = max(_iou_ink(got, ours[k]) for k in (frame - 1, frame + 1) if 0 <= k < T)
            report.append(f"frame={frame} mad={mad:.4f} iou={iou:.3f} wrong={wrong:.3f}")
            assert mad < MAD_MAX and iou > IOU_MIN, "\n".join(report)
            assert wrong < IOU_WRONG_FRAME_MAX, "\n".join(report)
    finally:
        tools.close()
    print("\n".join(report))

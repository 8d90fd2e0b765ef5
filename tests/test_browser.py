"""The animated SVG in a real browser: headless Chromium's screenshots against our own render.

Run with ``pytest -m browser`` (``.ci/run`` does when Chromium is installed). Skips when no
Chromium binary exists; fails when one exists and the picture or the timing is wrong.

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

import math
import os
import shutil
import subprocess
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

    from vecsketch.data import synthetic_clip
    from vecsketch.export.demo import demo_sketch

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
    bluish = (a[..., 2] - a[..., 0]) > 0.2
    yellow = (a[..., 0] > 0.9) & (a[..., 1] > 0.7) & (a[..., 2] < 0.4)
    assert bluish[:, :340].sum() > 20_000, "input video not shown"
    assert bluish[:, 710:].sum() > 20_000, "overlay video not shown"
    assert yellow[:, 370:680].sum() > 200 and bluish[:, 370:680].sum() < 1000, "sketch not shown"

"""The ``vecsketch`` command line: every subcommand runs, writes what it says, and fails in one line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from vecsketch import SketchVideo, export, load_svg
from vecsketch.cli import build_parser, main
from vecsketch.data import synthetic_clip
from vecsketch.export.demo import demo_sketch


def _png(path: Path) -> torch.Tensor:
    return torch.from_numpy(np.asarray(Image.open(path).convert("RGB"), np.float32) / 255).permute(
        2, 0, 1
    )


@pytest.fixture(scope="module")
def quick_demo(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--quick", "--out", str(out), "--quiet"]) == 0
    return out


def test_demo_quick_writes_every_output(quick_demo: Path, capsys) -> None:
    for name in ("sketch.npz", "sketch.svg", "sketch.json", "sketch.mp4", "sketch.gif", "sketch.webm", "index.html",
                 "input.mp4", "overlay.mp4", "atlas.pt", "atlas/psnr.json"):  # fmt: skip
        assert (quick_demo / name).stat().st_size > 0, name
    video = SketchVideo.load(quick_demo / "sketch.npz")
    assert video.points.shape == (8, 12, 4, 2)
    assert torch.isfinite(video.points).all()
    # The per-frame SVGs hold exactly the saved strokes, and the PNGs are their renders.
    svgs = sorted((quick_demo / "svg").glob("*.svg"))
    pngs = sorted((quick_demo / "png").glob("*.png"))
    assert len(svgs) == len(pngs) == 8
    s = load_svg(svgs[3])
    assert torch.allclose(s.points, video.points[3], atol=1e-3)
    ref = video.render([3])[0]
    assert (ref - _png(pngs[3])).abs().max() < 1 / 255 + 1e-6
    psnr = json.loads((quick_demo / "atlas" / "psnr.json").read_text())
    assert psnr  # the atlas report is there


def test_resume_of_a_finished_demo_does_not_redo_work(quick_demo: Path, capsys) -> None:
    before = SketchVideo.load(quick_demo / "sketch.npz")
    assert main(["demo", "--quick", "--out", str(quick_demo), "--quiet", "--resume"]) == 0
    after = SketchVideo.load(quick_demo / "sketch.npz")
    assert torch.equal(before.points, after.points)


def test_apply_recolours_resizes_fills_and_composites(quick_demo: Path, tmp_path: Path) -> None:
    bg = tmp_path / "bg.png"
    Image.fromarray(np.full((30, 50, 3), (20, 200, 40), np.uint8)).save(bg)
    out = tmp_path / "applied"
    rc = main(["apply", str(quick_demo / "sketch.npz"), "--out", str(out), "--recolor", "red",
               "--width-scale", "2", "--scale", "2", "--fill", "#0000ff", "--background", str(bg)])  # fmt: skip
    assert rc == 0
    orig = SketchVideo.load(quick_demo / "sketch.npz")
    new = SketchVideo.load(out / "sketch.npz")
    assert (new.height, new.width) == (2 * orig.height, 2 * orig.width)
    assert torch.allclose(new.points, 2 * orig.points)
    assert torch.allclose(new.widths, 4 * orig.widths)  # x2 width, x2 canvas
    assert torch.equal(new.colors[:, :3], torch.tensor([1.0, 0, 0]).expand_as(new.colors[:, :3]))
    comp = _png(sorted((out / "on_background").glob("*.png"))[0])
    assert comp.shape == (3, new.height, new.width)
    # Far from every stroke the composite shows the (resized) background colour.
    cover = (
        new.render([0], background=0.0)[0].sum(0)
        + 1
        - new.render([0], background=1.0)[0].sum(0) / 3
    )
    far = cover < 1e-3
    assert far.any()
    assert torch.allclose(comp[:, far].mean(1), torch.tensor([20, 200, 40]) / 255, atol=0.02)


def test_render_command_draws_strokes_and_fills(tmp_path: Path, capsys) -> None:
    video = export.fill_closed(demo_sketch(synthetic_clip(frames=2, size=96)), "#ffcc00")
    export.frame_svgs(video, tmp_path / "svg")
    out = tmp_path / "r.png"
    assert main(["render", str(tmp_path / "svg" / "frame_00000.svg"), "--png", str(out)]) == 0
    assert "2 filled" in capsys.readouterr().out
    ref = export.render(video, [0])[0]
    assert (ref - _png(out)).abs().max() < 2 / 255  # 8-bit SVG/PNG rounding only
    out2 = tmp_path / "r2.png"
    assert main(["render", str(tmp_path / "svg" / "frame_00000.svg"), "--png", str(out2),
                 "--scale", "2", "--background", "black"]) == 0  # fmt: skip
    img = _png(out2)
    assert img.shape == (3, 192, 192) and img[:, 0, 0].max() == 0


@pytest.mark.parametrize(
    "argv, words",
    [
        (["render", "/no/such.svg", "--png", "x.png"], "not found"),
        (["render", "{svg}", "--png", "{tmp}/x.png", "--background", "nocolour"], "--background"),
        (["sketch", "/no/such/folder", "--out", "{tmp}/o"], "/no/such/folder"),
        (["apply", "/no/such.npz", "--out", "{tmp}/o"], "such.npz"),
    ],
)
def test_errors_are_one_line(argv, words, tmp_path: Path, capsys) -> None:
    svg = tmp_path / "a.svg"
    export.frame_svgs(demo_sketch(synthetic_clip(frames=1, size=32)), tmp_path / "s")
    svg.write_text((tmp_path / "s" / "frame_00000.svg").read_text())
    argv = [a.format(svg=svg, tmp=tmp_path) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"vecsketch {argv[0]}: error:") and words in err[0]


def test_bad_option_values_are_rejected_by_the_parser(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["sketch", "in", "--out", "o", "--strokes", "0"])
    assert exc.value.code == 2
    assert "--strokes" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["sketch", "demo", "render", "apply"])
def test_help_is_complete(command: str) -> None:
    r = subprocess.run([sys.executable, "-m", "vecsketch", command, "--help"],
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 0
    assert "usage: vecsketch " + command in r.stdout
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices[command]
    for action in sub._actions:
        for flag in action.option_strings:
            assert flag in r.stdout
        if action.option_strings and action.dest != "help":
            assert action.help, f"{command} {action.option_strings} has no help text"

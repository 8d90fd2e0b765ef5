"""The ``vecsketch`` command: sketch a clip, run the demo, render an SVG, re-export a sketch.

    vecsketch sketch INPUT --out DIR [--masks DIR] [--strokes N] [--steps K] [--clip-weights PATH]
                     [--device cpu|cuda] [--resume] ...
    vecsketch demo --out DIR
    vecsketch render FILE.svg --png OUT
    vecsketch apply SKETCH.npz --out DIR [--recolor C] [--width-scale F] [--scale F] [--fill C] ...

Errors are one line on stderr (exit status 2); an interruption keeps the last checkpoint and says
how to resume (exit status 130).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

DEMO_HELP = (
    "run the whole pipeline on the library's own synthetic clip (a few minutes on 2 CPU cores)"
)


class CliError(Exception):
    """An error to report as one line."""


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a number >= 1, got {v}")
    return v


def _nonneg_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {v}")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {v}")
    return v


def _size(text: str):
    if "x" in text.lower():
        h, _, w = text.lower().partition("x")
        return (_positive_int(h), _positive_int(w))
    return _positive_int(text)


def _add_application_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("applications (the result is SVG: edit it without re-optimising)")
    g.add_argument(
        "--recolor",
        metavar="COLOR",
        help="draw every stroke in COLOR (name, #rrggbb or r,g,b[,a] in 0-1)",
    )
    g.add_argument(
        "--width-scale", type=_positive_float, metavar="F", help="multiply every stroke width by F"
    )
    g.add_argument("--scale", type=_positive_float, metavar="F",
                   help="resize the canvas (and strokes) by F: vector, no resampling")  # fmt: skip
    g.add_argument(
        "--fill", metavar="COLOR", help="fill closed and self-intersecting strokes with COLOR"
    )
    g.add_argument("--background", metavar="PATH",
                   help="overlay the sketch on this image or video (e.g. an inpainted background)")  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="vecsketch",
        description="Temporally coherent sketch videos of cubic Bézier strokes, exported as SVG.",
        epilog="Run 'vecsketch COMMAND --help' for a command's options.",
    )
    ap.add_argument("--version", action="store_true", help="print the version and exit")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")

    sk = sub.add_parser(
        "sketch",
        help="sketch a video file or a folder of frames",
        description="Sketch a clip: train a layered neural atlas, initialise strokes across frames, "
        "optimise them, and write the animated SVG, per-frame SVGs, PNG/MP4/GIF previews, the "
        "overlay, an HTML page and the atlas outputs into --out.",
    )
    sk.add_argument(
        "input", metavar="INPUT", help="a video file (mp4, ...) or a folder of frames (jpg/png)"
    )
    sk.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    sk.add_argument(
        "--masks", metavar="DIR", help="folder of foreground masks (8-bit, >127 = foreground)"
    )
    sk.add_argument(
        "--strokes",
        type=_positive_int,
        default=64,
        metavar="N",
        help="strokes per frame (default 64)",
    )
    sk.add_argument(
        "--steps",
        type=_nonneg_int,
        default=300,
        metavar="K",
        help="optimisation steps (default 300)",
    )
    sk.add_argument("--refine-steps", type=_nonneg_int, default=0, metavar="K",
                    help="consistency-only steps afterwards (reference code: 500)")  # fmt: skip
    sk.add_argument(
        "--warmup-steps",
        type=_nonneg_int,
        default=300,
        metavar="K",
        help="warm-up steps (paper: 300)",
    )
    sk.add_argument(
        "--width",
        type=_positive_float,
        default=1.5,
        metavar="PX",
        help="stroke width (default 1.5)",
    )
    sk.add_argument("--frames-per-step", type=_positive_int, default=4, metavar="K",
                    help="frames compared per step (default 4; reference: 22 of 49)")  # fmt: skip
    sk.add_argument("--clip-weights", metavar="PATH",
                    help="CLIP weights (e.g. RN101.pt) for the semantic loss; default: $VECSKETCH_CLIP_WEIGHTS "
                    "or ~/.cache/clip, else the weights-free edge loss")  # fmt: skip
    sk.add_argument("--clip-model", default="RN101", choices=["RN50", "RN101", "ViT-B/32", "ViT-B/16"],
                    help="which CLIP tower the weights are (default RN101, the paper's)")  # fmt: skip
    sk.add_argument(
        "--max-frames", type=_positive_int, metavar="N", help="use the first N frames (paper: 50)"
    )
    sk.add_argument("--size", type=_size, default=224, metavar="S|HxW",
                    help="long side, or HxW (default 224, the paper's)")  # fmt: skip
    sk.add_argument("--crop", choices=["mask", "none"],
                    help="'mask': square crop around the masks, white outside them (the paper's; "
                    "default when --masks is given)")  # fmt: skip
    sk.add_argument(
        "--atlas",
        metavar="PATH",
        help="a trained atlas (atlas.pt) of this clip, instead of training one",
    )
    sk.add_argument("--atlas-seconds", type=_positive_float, default=180.0, metavar="S",
                    help="atlas training budget in seconds (default 180)")  # fmt: skip
    sk.add_argument(
        "--frame-wise",
        action="store_true",
        help="the per-frame baseline (no atlas, no consistency)",
    )
    sk.add_argument(
        "--seed", type=int, default=0, help="random seed (default 0; runs are deterministic on CPU)"
    )
    sk.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    sk.add_argument("--threads", type=_positive_int, default=1, metavar="N",
                    help="CPU threads (default 1: fastest on small machines, see benchmarks)")  # fmt: skip
    sk.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    sk.add_argument("--quiet", action="store_true", help="no progress bars")
    _add_application_options(sk)

    dm = sub.add_parser(
        "demo", help=DEMO_HELP, description=DEMO_HELP + "; writes everything 'sketch' writes."
    )
    dm.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    dm.add_argument(
        "--quick", action="store_true", help="a much smaller run (seconds), for a smoke test"
    )
    dm.add_argument(
        "--threads", type=_positive_int, default=1, metavar="N", help="CPU threads (default 1)"
    )
    dm.add_argument("--resume", action="store_true", help="continue an interrupted demo in --out")
    dm.add_argument("--quiet", action="store_true", help="no progress bars")

    rd = sub.add_parser("render", help="rasterize one of our SVG files to PNG",
                        description="Rasterize an SVG written by vecsketch (paths of cubic strokes) with our renderer.")  # fmt: skip
    rd.add_argument(
        "svg", metavar="FILE.svg", help="an SVG of cubic stroke paths (e.g. svg/frame_00000.svg)"
    )
    rd.add_argument("--png", required=True, metavar="OUT", help="output PNG file")
    rd.add_argument(
        "--scale",
        type=_positive_float,
        default=1.0,
        metavar="F",
        help="render at F x the canvas size",
    )
    rd.add_argument(
        "--background", default="white", metavar="COLOR", help="background colour (default white)"
    )

    ap_ = sub.add_parser("apply", help="re-export a saved sketch (sketch.npz) with applications",
                         description="Apply recolouring, width scaling, resizing, fills or a background to a "
                         "saved sketch video and export everything again, without re-optimising.")  # fmt: skip
    ap_.add_argument(
        "sketch", metavar="SKETCH.npz", help="a sketch saved by 'vecsketch sketch' (sketch.npz)"
    )
    ap_.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    ap_.add_argument(
        "--input", metavar="INPUT", help="the original clip, for the overlay and the HTML page"
    )
    ap_.add_argument(
        "--masks",
        metavar="DIR",
        help="the clip's masks (then the clip is cropped as for sketching)",
    )
    _add_application_options(ap_)
    return ap


# ----------------------------------------------------------------------------- commands


def _setup_threads(n: int) -> None:
    import torch

    torch.set_num_threads(n)


def _load_input_clip(args):
    from vecsketch.video import load_clip

    crop = args.crop if getattr(args, "crop", None) else ("mask" if args.masks else None)
    if crop == "none":
        crop = None
    if crop == "mask" and not args.masks:
        raise CliError("--crop mask needs --masks")
    return load_clip(args.input, masks=args.masks, max_frames=getattr(args, "max_frames", None),
                     size=getattr(args, "size", None), crop=crop)  # fmt: skip


def _apply(video, args):
    """The application options, in a fixed order; the background is loaded at the final size."""
    from vecsketch import export

    if args.recolor:
        video = export.recolor(video, args.recolor)
    if args.width_scale:
        video = export.scale_widths(video, args.width_scale)
    if args.fill:
        video = export.fill_closed(video, args.fill)
    if args.scale:
        video = export.resize(video, scale=args.scale)
    background = _load_background(args.background, video) if args.background else None
    return video, background


_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")


def _load_background(path: str, video):
    """A still (3, H, W) or frames (T, 3, H, W) at the sketch's canvas size."""
    from vecsketch.video import load_clip

    p = Path(path)
    if not p.exists():
        raise CliError(f"background not found: {p}")
    if p.is_dir() or p.suffix.lower() not in _IMAGE_SUFFIXES:
        bg = load_clip(p, size=(video.height, video.width))
        if bg.num_frames < video.num_frames:
            raise CliError(f"background {p} has {bg.num_frames} frames, the sketch has "
                           f"{video.num_frames}: give a still image or a long enough video")  # fmt: skip
        return bg.frames[: video.num_frames]
    import numpy as np
    import torch
    from PIL import Image

    try:
        img = Image.open(p).convert("RGB").resize((video.width, video.height), Image.LANCZOS)
    except OSError as exc:
        raise CliError(f"cannot read background image {p}: {exc}") from None
    return torch.from_numpy(np.asarray(img, dtype=np.float32) / 255.0).permute(2, 0, 1).contiguous()


def _export(video, out: Path, clip, background, quiet: bool) -> dict:
    from vecsketch import export

    frames = None
    if clip is not None:
        frames = clip.frames
        if frames.shape[-2:] != (video.height, video.width):
            # A resized sketch (--scale) is overlaid on the clip resampled to its canvas.
            import torch.nn.functional as F

            frames = F.interpolate(frames, size=(video.height, video.width), mode="bilinear",
                                   align_corners=False, antialias=True).clamp(0, 1)  # fmt: skip
    paths = export.export_all(video, out, clip=frames, progress=not quiet)
    if background is not None:
        comp = export.on_background(video, background.to(video.points.dtype))
        paths["background_png"] = export.write_png_frames(comp, out / "on_background")
        paths["background_mp4"] = export.write_mp4(comp, out / "on_background.mp4", fps=video.fps)
        paths["background_gif"] = export.write_gif(comp, out / "on_background.gif", fps=video.fps)
    return paths


def _print_outputs(paths: dict, out: Path) -> None:
    print(f"wrote into {out}:")
    for name, p in paths.items():
        if isinstance(p, (list, tuple)):
            print(
                f"  {name:<14} {len(p)} files in {Path(p[0]).parent}"
                if p
                else f"  {name:<14} (none)"
            )
        else:
            print(f"  {name:<14} {p}")


def cmd_sketch(args) -> int:
    from vecsketch import SketchConfig

    _setup_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    clip = _load_input_clip(args)
    print(f"clip: {clip.num_frames} frames of {clip.height}x{clip.width} from {args.input}"
          + (" with masks" if clip.masks is not None else " (no masks)"))  # fmt: skip
    cfg = SketchConfig(
        num_strokes=args.strokes, steps=args.steps, refine_steps=args.refine_steps,
        warmup_steps=args.warmup_steps, width=args.width, frames_per_step=args.frames_per_step,
        clip_weights=args.clip_weights, clip_model=args.clip_model, atlas_seconds=args.atlas_seconds,
        frame_wise=args.frame_wise, seed=args.seed, device=args.device, progress=not args.quiet,
    )  # fmt: skip
    return _run(cfg, clip, out, args, t0, atlas_path=args.atlas)


def _run(cfg, clip, out: Path, args, t0: float, atlas_path=None) -> int:
    from vecsketch import VideoSketcher

    atlas = None
    if atlas_path:
        from vecsketch.atlas import LayeredAtlas

        atlas = LayeredAtlas.load(atlas_path, map_location=cfg.device)
    sketcher = VideoSketcher(cfg)
    try:
        video = sketcher.fit(
            clip, atlas=atlas, checkpoint_dir=out / "checkpoints", resume=args.resume
        )
    except KeyboardInterrupt:
        print(f"\ninterrupted: progress is saved in {out / 'checkpoints'}; "
              f"run the same command with --resume to continue", file=sys.stderr)  # fmt: skip
        return 130
    video.save(out / "sketch.npz")  # the result is safe before any export runs
    paths = {}
    if sketcher.atlas is not None:
        paths["atlas"] = sketcher.atlas.save(out / "atlas.pt")
        sketcher.atlas.export(out / "atlas", clip)
        paths["atlas outputs"] = out / "atlas"
    video, background = _apply(video, args)
    paths.update(_export(video, out, clip, background, args.quiet))
    _print_outputs(paths, out)
    print(f"done in {time.perf_counter() - t0:.0f} s")
    return 0


def cmd_demo(args) -> int:
    from vecsketch import SketchConfig
    from vecsketch.data import synthetic_clip

    _setup_threads(args.threads)
    t0 = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.quick:
        clip = synthetic_clip(frames=8, size=64)
        cfg = SketchConfig(num_strokes=12, steps=20, warmup_steps=20, atlas_steps=150, atlas_seconds=None,
                           progress=not args.quiet)  # fmt: skip
    else:
        clip = synthetic_clip(frames=24, size=128)
        cfg = SketchConfig(num_strokes=32, steps=300, warmup_steps=150, atlas_seconds=100.0,
                           progress=not args.quiet)  # fmt: skip
    print(f"demo: the synthetic clip, {clip.num_frames} frames of {clip.height}x{clip.width}")
    for name in ("recolor", "width_scale", "scale", "fill", "background"):
        setattr(args, name, None)
    return _run(cfg, clip, out, args, t0)


def cmd_render(args) -> int:
    import numpy as np
    import torch
    from PIL import Image

    from vecsketch import SketchVideo, load_svg
    from vecsketch.atomic import atomic_target
    from vecsketch.export import Fills, render, with_fills
    from vecsketch.export.color import parse_color

    s = load_svg(args.svg)
    rgb = parse_color("--background", args.background, 1, dtype=torch.float32, device="cpu")[0, :3]
    video = SketchVideo(s.points[None], s.widths[None], s.colors, s.height, s.width, 1.0, {})
    filled = (s.fills[:, 3] > 0).nonzero().flatten().tolist()
    if filled:
        fills = Fills(tuple(filled), tuple(tuple(s.fills[k].tolist()) for k in filled), s.fill_rule)
        video = with_fills(video, fills)
    img = render(video, background=rgb, scale=args.scale)[0]
    out = Path(args.png)
    with atomic_target(out) as tmp:  # a failed or interrupted write leaves no partial PNG
        Image.fromarray((img.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)).save(
            tmp, format="PNG"
        )
    print(f"wrote {out} ({img.shape[2]}x{img.shape[1]}, {s.points.shape[0]} strokes"
          + (f", {len(filled)} filled)" if filled else ")"))  # fmt: skip
    return 0


def cmd_apply(args) -> int:
    from vecsketch import SketchVideo

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    video = SketchVideo.load(args.sketch)
    clip = None
    if args.input:
        args.size = (video.height, video.width)
        args.crop = "mask" if args.masks else None
        args.max_frames = video.num_frames
        clip = _load_input_clip(args)
    video, background = _apply(video, args)
    paths = _export(video, out, clip, background, False)
    _print_outputs(paths, out)
    return 0


def _one_line_warnings() -> None:
    """Library warnings on the command line read as one line each, without source excerpts."""
    import warnings

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"vecsketch: warning: {message}", file=file or sys.stderr)

    warnings.showwarning = show


def main(argv: list[str] | None = None) -> int:
    _one_line_warnings()
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        from vecsketch import __version__

        print(f"vecsketch {__version__}")
        return 0
    if args.command is None:
        parser.print_help()
        return 2
    commands = {"sketch": cmd_sketch, "demo": cmd_demo, "render": cmd_render, "apply": cmd_apply}
    try:
        return commands[args.command](args)
    except KeyboardInterrupt:
        print("\ninterrupted", file=sys.stderr)
        return 130
    except (CliError, ValueError, TypeError, FileNotFoundError, NotADirectoryError, IsADirectoryError,
            PermissionError, ImportError, FloatingPointError, RuntimeError, OSError) as exc:  # fmt: skip
        if os.environ.get("VECSKETCH_DEBUG"):
            raise
        msg = str(exc).strip().splitlines()
        print(
            f"vecsketch {args.command}: error: {msg[0] if msg else type(exc).__name__}",
            file=sys.stderr,
        )
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""The ``vecsketch`` command: sketch a clip, run the demo, render an SVG, re-export a sketch.

    vecsketch sketch INPUT --out DIR [--masks DIR] [--strokes N] [--steps K] [--clip-weights PATH]
                     [--device cpu|cuda] [--resume | --force] ...
    vecsketch demo --out DIR [--quick] [--resume | --force]
    vecsketch render FILE.svg --png OUT
    vecsketch apply SKETCH.npz --out DIR [--recolor C] [--width-scale F] [--scale F] [--fill C] ...

The defaults shown are :class:`~vecsketch.SketchConfig`'s. Every input is checked before any
training starts. An ``--out`` folder that holds an earlier run is refused unless ``--resume``
continues it or ``--force`` replaces it, so after a run the folder holds exactly what that run
wrote (beside any files of the user's). What a run wrote is listed, with checksums, in
``--out/vecsketch-manifest.json`` (:mod:`vecsketch.outputs`): ``--force`` removes only those
files, unchanged; a run never writes through a symbolic link in ``--out``, never overwrites one
of its own inputs, and holds a lock on ``--out`` so that a second run there stops at once.

A clip longer than ``--chunk-frames`` is sketched in overlapping chunks
(:func:`vecsketch.long_clip.sketch_long_clip`): a line per chunk, checkpoints per chunk in
``--out/checkpoints/chunk_003/``, ``--resume`` from the first unfinished chunk; its frames are
read, and its previews written, a chunk at a time (no GIFs, no atlas outputs; see
docs/getting-started.md, "Long clips").

User errors are one line on stderr (exit status 2). Anything else is a bug in vecsketch: its
traceback is kept, followed by a line asking to report it (exit status 1). ``VECSKETCH_DEBUG=1``
re-raises every error. Ctrl-C and SIGTERM stop after the current step, keep the checkpoint and
say how to resume (exit status 130).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import functools
import math
import os
import signal
import sys
import threading
import time
import traceback
import uuid
from collections.abc import Iterator
from pathlib import Path

DEMO_HELP = (
    "run the whole pipeline on the library's own synthetic clip (a few minutes on 2 CPU cores)"
)

BUG_REPORT = "this is a bug in vecsketch; please report it with the traceback above"

#: What ``vecsketch sketch VIDEO`` sketches without --max-frames and --fps: this many frames
#: (fewer than the default --chunk-frames, so one atlas, and on 2 CPU cores a phone clip at
#: the default --size finishes in under 15 minutes: docs/getting-started.md), at the clip's own
#: rate lowered until they cover the whole clip, but not below MIN_SKETCH_FPS: at lower rates
#: the motion between frames outgrows what the optical flow follows.
DEFAULT_SKETCH_FRAMES = 48
MIN_SKETCH_FPS = 8.0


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


def _count_or_all(text: str) -> int | None:
    """A positive count, or ``all`` (None: every frame)."""
    return None if text.strip().lower() == "all" else _positive_int(text)


def _frames_or_all(text: str) -> int | str:
    """A positive count, or ``all`` (kept as the word: not giving the option means otherwise)."""
    return "all" if text.strip().lower() == "all" else _positive_int(text)


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):  # inf, a scale or time no run can reach, too
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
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


def _add_out_options(p: argparse.ArgumentParser, *, resumable: bool) -> None:
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    g = p.add_mutually_exclusive_group()
    if resumable:
        g.add_argument("--resume", action="store_true",
                       help="continue the run in --out (after Ctrl-C, SIGTERM or a crash)")  # fmt: skip
    g.add_argument("--force", action="store_true",
                   help="replace the earlier run in --out: removes the files its manifest "
                   "(vecsketch-manifest.json) lists that are unchanged since; never other "
                   "files, never through a symbolic link, never this run's inputs, and it "
                   "refuses when a file with a name vecsketch writes is not its own")  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    from vecsketch.clip.loading import MODEL_NAMES
    from vecsketch.long_clip import DEFAULT_CHUNK_FRAMES, DEFAULT_OVERLAP
    from vecsketch.sketcher import SketchConfig

    d = SketchConfig.defaults()  # the one source of the defaults shown and used here

    def default(name: str, none: str = "none") -> str:
        v = d[name]
        if v is None:
            return none
        return f"{v:g}" if isinstance(v, float) else str(v)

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
        "overlay, an HTML page and the atlas outputs into --out. Every input is checked before "
        "training starts.",
    )
    sk.add_argument(
        "input", metavar="INPUT", help="a video file (mp4, ...) or a folder of frames (jpg/png)"
    )
    _add_out_options(sk, resumable=True)
    sk.add_argument(
        "--masks", metavar="DIR", help="folder of foreground masks (8-bit, >127 = foreground)"
    )
    sk.add_argument("--strokes", type=_positive_int, default=d["num_strokes"], metavar="N",
                    help=f"strokes per frame (default {default('num_strokes')})")  # fmt: skip
    sk.add_argument("--steps", type=_nonneg_int, default=d["steps"], metavar="K",
                    help=f"optimisation steps (default {default('steps')})")  # fmt: skip
    sk.add_argument("--refine-steps", type=_nonneg_int, default=d["refine_steps"], metavar="K",
                    help=f"consistency-only steps afterwards (default {default('refine_steps')}; "
                    "reference code: 500)")  # fmt: skip
    sk.add_argument("--warmup-steps", type=_nonneg_int, default=d["warmup_steps"], metavar="K",
                    help=f"warm-up steps through the atlas (default {default('warmup_steps')}; "
                    "paper: 300)")  # fmt: skip
    sk.add_argument("--width", type=_positive_float, default=d["width"], metavar="PX",
                    help=f"stroke width (default {default('width')})")  # fmt: skip
    sk.add_argument("--frames-per-step", type=_count_or_all, default=d["frames_per_step"],
                    metavar="K|all", help="frames compared per step (default "
                    f"{default('frames_per_step', 'all')}; reference: 22 of 49)")  # fmt: skip
    sk.add_argument("--frames-per-chunk", type=_positive_int, default=d["frames_per_chunk"],
                    metavar="K", help="evaluate a step's frames K at a time, a backward pass each: "
                    "the same result in less memory (default "
                    f"{default('frames_per_chunk', 'all at once')})")  # fmt: skip
    sk.add_argument("--clip-weights", metavar="PATH",
                    help="CLIP weights (e.g. RN101.pt) for the semantic loss; default: $VECSKETCH_CLIP_WEIGHTS "
                    "or ~/.cache/clip, else the weights-free edge loss")  # fmt: skip
    sk.add_argument("--clip-model", default=d["clip_model"], choices=MODEL_NAMES,
                    help=f"which CLIP tower the weights are (default {default('clip_model')}, "
                    "the paper's)")  # fmt: skip
    sk.add_argument("--max-frames", type=_frames_or_all, metavar="N|all",
                    help="at most N frames: the first N (at --fps, or the clip's own rate); "
                    "'all': every one (default: a folder's every frame; for a video file "
                    f"{DEFAULT_SKETCH_FRAMES}, at a rate chosen from its length, said in one "
                    "line; paper: 50)")  # fmt: skip
    sk.add_argument("--fps", type=_positive_float, metavar="R",
                    help="sketch R frames per second of the clip, sampled by the frames' time "
                    "stamps (also a variable frame rate); the outputs play at R (default for a "
                    f"video file: its own rate, lowered so that {DEFAULT_SKETCH_FRAMES} frames "
                    f"cover the clip, but not below {MIN_SKETCH_FPS:g}; a folder: every frame, "
                    "at 24)")  # fmt: skip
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
    sk.add_argument("--atlas-steps", type=_positive_int, default=d["atlas_steps"], metavar="N",
                    help=f"atlas training steps (default {default('atlas_steps')})")  # fmt: skip
    sk.add_argument("--atlas-seconds", type=_positive_float, default=d["atlas_seconds"],
                    metavar="S", help="also stop the atlas training after S seconds (then the "
                    "result depends on the machine's speed)")  # fmt: skip
    sk.add_argument(
        "--frame-wise",
        action="store_true",
        help="the per-frame baseline (no atlas, no consistency)",
    )
    sk.add_argument("--seed", type=int, default=d["seed"],
                    help=f"random seed (default {default('seed')}); on CPU two runs with the same "
                    "options give identical results (unless --atlas-seconds stops the atlas)")  # fmt: skip
    sk.add_argument("--device", default=d["device"],
                    help=f"cpu or cuda (default {default('device')})")  # fmt: skip
    sk.add_argument("--threads", type=_positive_int, default=1, metavar="N",
                    help="CPU threads (default 1: fastest on small machines, see benchmarks); "
                    "runs with the same options, N included, write the same sketch.svg and "
                    "strokes (sketch.npz differs only in its recorded timings)")  # fmt: skip
    sk.add_argument("--checkpoint-every", type=_positive_int, default=d["checkpoint_every"],
                    metavar="K", help="steps between checkpoints in --out/checkpoints (default "
                    f"{default('checkpoint_every')}); Ctrl-C and SIGTERM save too")  # fmt: skip
    sk.add_argument("--quiet", action="store_true", help="no progress bars")
    lg = sk.add_argument_group("long clips (more frames than --chunk-frames)")
    lg.add_argument("--chunk-frames", type=_positive_int, default=DEFAULT_CHUNK_FRAMES,
                    metavar="K", help="a longer clip is sketched in overlapping chunks of at most "
                    f"K frames, each with its own atlas (default {DEFAULT_CHUNK_FRAMES})")  # fmt: skip
    lg.add_argument("--chunk-overlap", type=_positive_int, default=DEFAULT_OVERLAP, metavar="K",
                    help="frames shared by neighbouring chunks, which carry the strokes from one "
                    f"chunk to the next (default {DEFAULT_OVERLAP}; at most a third of "
                    "--chunk-frames)")  # fmt: skip
    _add_application_options(sk)

    dm = sub.add_parser(
        "demo", help=DEMO_HELP, description=DEMO_HELP + "; writes everything 'sketch' writes."
    )
    _add_out_options(dm, resumable=True)
    dm.add_argument(
        "--quick", action="store_true", help="a much smaller run (seconds), for a smoke test"
    )
    dm.add_argument(
        "--threads", type=_positive_int, default=1, metavar="N", help="CPU threads (default 1)"
    )
    dm.add_argument("--quiet", action="store_true", help="no progress bars")

    rd = sub.add_parser("render", help="rasterize one of our SVG files to PNG",
                        description="Rasterize an SVG written by vecsketch (paths of cubic strokes) with our renderer.")  # fmt: skip
    rd.add_argument(
        "svg", metavar="FILE.svg", help="an SVG of cubic stroke paths (e.g. svg/frame_00000.svg)"
    )
    rd.add_argument("--png", required=True, metavar="OUT",
                    help="output PNG file (a folder: OUT/NAME.png, NAME the SVG's)")  # fmt: skip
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
    _add_out_options(ap_, resumable=False)
    ap_.add_argument(
        "--input", metavar="INPUT", help="the original clip, for the overlay and the HTML page"
    )
    ap_.add_argument(
        "--masks",
        metavar="DIR",
        help="the clip's masks (then the clip is cropped as for sketching)",
    )
    _add_application_options(ap_)
    ap_.add_argument("--lottie", metavar="OUT.json",
                     help="also write the sketch (after the applications) as a Lottie animation "
                     "to OUT.json (--out gets sketch.json in any case)")  # fmt: skip
    ap_.add_argument("--quiet", action="store_true", help="no progress bars")
    return ap


# ----------------------------------------------------------------------------- commands


def _setup_threads(n: int) -> None:
    import torch

    torch.set_num_threads(n)


# What the commands write into --out lives in vecsketch.outputs (the names, the manifest of what
# a run wrote, the lock); the functions below are the CLI's use of it.
_CHECKPOINTS = "checkpoints"  # vecsketch.outputs.CHECKPOINTS
_PROBE = ".vecsketch-write-probe"
# What the running command holds on its --out until it ends (see _one_run_per_folder): the
# ExitStack that releases the lock and stops the recorder, and the live manifest.
_held: dict = {}


def _one_run_per_folder(command):
    """Run ``command`` holding what its :func:`_prepare_out` takes (the lock on ``--out``, the
    manifest's recorder) until it returns or raises."""

    @functools.wraps(command)
    def run(args) -> int:
        outer = dict(_held)
        with contextlib.ExitStack() as stack:
            _held.clear()
            _held["stack"] = stack
            try:
                return command(args)
            finally:
                _held.clear()
                _held.update(outer)

    return run


def _run_outputs(out: Path) -> list[Path]:
    """The files of an earlier vecsketch run in ``out``: those its manifest lists, unchanged
    (and the manifest), or, in a folder from before manifests, those with the names it writes."""
    from vecsketch.outputs import survey

    return [out / rel for rel in survey(out).ours]


def _remove_run_outputs(out: Path, *, keep_checkpoints: bool, inputs=()) -> None:
    """Remove what earlier runs wrote into ``out`` and is unchanged since (the manifest says
    which), and the output folders left empty; never a file this run reads (``inputs``), one
    that changed, or anything reached through a symbolic link."""
    from vecsketch.outputs import CHECKPOINTS, Manifest, survey

    manifest = _held.get("manifest")
    if manifest is None or manifest.root != out:  # not in a command: the folder's own manifest
        found = survey(out)
        manifest = found.manifest
        if manifest is None:
            manifest = Manifest(out)
            for rel in found.ours:
                manifest.record(rel)
    keep = {Path(p).resolve() for p in inputs if p}

    def select(rel: str) -> bool:
        if keep_checkpoints and rel.split("/")[0] == CHECKPOINTS:
            return False
        return (out / rel).resolve() not in keep

    manifest.remove_unchanged(select)


def _few(paths: list[str], limit: int = 4) -> str:
    shown = ", ".join(paths[:limit])
    return shown + (f" and {len(paths) - limit} more" if len(paths) > limit else "")


def _inputs(args) -> dict:
    """The files a command reads, by how the user named them (never written or removed)."""
    sketch = getattr(args, "command", None) == "sketch"
    names = {"sketch": "the sketch", "input": "the clip" if sketch else "--input",
             "masks": "--masks", "atlas": "--atlas", "background": "--background"}  # fmt: skip
    return {label: getattr(args, name) for name, label in names.items()
            if getattr(args, name, None)}  # fmt: skip


def _lock_out(out: Path, lead: bool) -> None:
    """Take the lock on ``out`` for the running command (rank 0 alone under torchrun; the other
    ranks learn whether it could)."""
    from vecsketch.outputs import FolderInUse, FolderLock, describe_holder

    failure = None
    if lead:
        lock = FolderLock(out)
        try:
            _held["stack"].enter_context(lock)
        except FolderInUse as exc:
            failure = (f"--out {out} is in use by another vecsketch run ({describe_holder(exc.holder)}); "
                       "wait for it to end, or choose another --out")  # fmt: skip
        except OSError as exc:
            if exc.errno == errno.ELOOP:  # O_NOFOLLOW met a link
                failure = (f"--out {out}: {lock.path.name} is a symbolic link; vecsketch never "
                           "writes through a link there: remove it")  # fmt: skip
            else:
                failure = f"--out {out} is not writable: {exc.strerror or exc}"
        if failure is None and lock.taken_over is not None:
            print(f"vecsketch: taking over --out {out} from the run that left its lock "
                  f"({describe_holder(lock.taken_over)}), which no longer runs", file=sys.stderr)  # fmt: skip
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        said = [failure]
        dist.broadcast_object_list(said, src=0)
        if not lead and said[0] is not None:
            failure = said[0]
    if failure is not None:
        raise CliError(failure)


def _prepare_out(path: str, *, resume: bool = False, force: bool = False,
                 resumable: bool = True, inputs: dict | None = None) -> Path:  # fmt: skip
    """Create ``--out``, lock it for the running command and prove it is writable (through the
    atomic writer, as every output); refuse one where this run would lose a file: an input of
    this run where it writes (``inputs``: {option: path}), a symbolic link where it writes, a
    file with one of its names that vecsketch did not write (or that changed since), or an
    earlier run unless ``--resume`` or ``--force`` says what to do. Then every file written
    into it is recorded in its manifest (vecsketch.outputs) until the command ends.

    Nothing is removed here: ``--force`` removes the earlier run once every input is checked.
    """
    from vecsketch.atomic import clean_stale_temporaries, write_bytes_atomic
    from vecsketch.distributed import is_main_process
    from vecsketch.outputs import input_clashes, recording, survey

    out = Path(path)
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out} is a file, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"--out {out} is not writable: {exc.strerror or exc}") from None
    lead = is_main_process("auto")
    in_command = "stack" in _held  # a bare call (no command running) takes no lock
    if in_command:
        _lock_out(out, lead)
    try:
        # One probe name per process: under torchrun every rank probes the same folder at once.
        write_bytes_atomic(out / f"{_PROBE}-{os.getpid()}-{uuid.uuid4().hex[:8]}", b"").unlink()
    except OSError as exc:
        raise CliError(f"--out {out} is not writable: {exc.strerror or exc}") from None
    try:
        found = survey(out)
    except ValueError as exc:
        raise CliError(f"--out {out}: {exc}; remove it to fall back on the names vecsketch "
                       "writes, or choose another --out") from None  # fmt: skip
    links = found.links
    if links:
        target = os.readlink(out / links[0])
        raise CliError(f"--out {out}: {links[0]} is a symbolic link (to {target}"
                       + (f"; {len(links) - 1} more links" if len(links) > 1 else "")
                       + "); vecsketch never writes or removes through a link there: remove "
                       "the link or choose another --out")  # fmt: skip
    clashes = input_clashes(out, {k: v for k, v in (inputs or {}).items() if v}, found.manifest)
    if clashes:
        name, rel = clashes[0]
        where = "is --out itself" if rel == "./" else f"lies in --out {out} as {rel}"
        what = "a folder this run writes into" if rel.endswith("/") else "a file this run writes"
        more = [r for n, r in clashes[1:] if n == name]
        assert inputs is not None  # a clash names one of the inputs
        raise CliError(f"{name} {inputs[name]} {where}" + ("" if rel == "./" else f", {what}")
                       + (f" (and {len(more)} more of its files)" if more else "")
                       + "; vecsketch never overwrites or removes its own inputs: choose another "
                       "--out")  # fmt: skip
    if found.foreign:
        listed = found.manifest
        theirs = [rel + (" (changed since vecsketch wrote it)"
                         if listed is not None and rel in listed else "") for rel in found.foreign]  # fmt: skip
        raise CliError(f"--out {out} holds files with names vecsketch writes that are not its "
                       f"own: {_few(theirs)}; vecsketch never removes or overwrites them"
                       + (" (not with --force either)" if force else "")
                       + ": move them away or choose another --out")  # fmt: skip
    clean_stale_temporaries(out)
    if not (resume or force) and found.earlier_run:
        hint = "use --resume to continue it or --force to replace it" if resumable else (
            "use --force to replace it")  # fmt: skip
        raise CliError(f"--out {out} holds an earlier run; {hint}")
    if in_command and lead:
        adopt = found.ours if found.legacy else ()  # a run from before manifests: ours by name
        _held["manifest"] = _held["stack"].enter_context(recording(out, adopt=adopt))
    return out


def _check_device(name: str) -> None:
    import torch

    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise CliError(f"--device must be cpu or cuda (or cuda:N), got {name!r}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise CliError(f"--device {name}: CUDA is not available here (torch "
                       f"{torch.__version__}); use --device cpu")  # fmt: skip
    if device.type == "cuda" and (device.index or 0) >= torch.cuda.device_count():
        raise CliError(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA "
                       "device(s), numbered from 0")  # fmt: skip
    if device.type not in ("cpu", "cuda"):
        raise CliError(f"--device must be cpu or cuda, got {name!r}")


def _load_input_clip(args):
    """The ``--input`` clip: a :class:`~vecsketch.video.Clip`, or, when it has more frames than
    ``args.chunk_frames`` (if set), an open :class:`~vecsketch.video.ClipReader` (a long clip
    is read a chunk at a time). Every input file is checked here."""
    from vecsketch.video import ClipReader

    crop = args.crop if getattr(args, "crop", None) else ("mask" if args.masks else None)
    if crop == "none":
        crop = None
    if crop == "mask" and not args.masks:
        raise CliError("--crop mask needs --masks")
    reader = ClipReader(args.input, masks=args.masks, max_frames=getattr(args, "max_frames", None),
                        size=getattr(args, "size", None), crop=crop,
                        sample_fps=getattr(args, "sample_fps", None))  # fmt: skip
    chunk = getattr(args, "chunk_frames", None)
    if chunk is not None and reader.num_frames > chunk:
        return reader
    with reader:
        return reader.read()


def _load_atlas(path: str, clip, device: str):
    """The ``--atlas`` file, checked against the clip it is to sketch."""
    from vecsketch.atlas import LayeredAtlas

    atlas = LayeredAtlas.load(path, map_location=device)
    if (atlas.num_frames, atlas.height, atlas.width) != (len(clip), clip.height, clip.width):
        raise CliError(f"--atlas {path} was trained on {atlas.num_frames} frames of "
                       f"{atlas.width}x{atlas.height}, the clip is {len(clip)} frames of "
                       f"{clip.width}x{clip.height} (check --size, --max-frames, --crop)")  # fmt: skip
    return atlas


def _apply(video, args, stream: bool = False):
    """The application options, in a fixed order; the background is loaded at the final size
    (with ``stream``, a background video is read a chunk at a time)."""
    from vecsketch import export

    if args.recolor:
        video = export.recolor(video, args.recolor)
    if args.width_scale:
        video = export.scale_widths(video, args.width_scale)
    if args.fill:
        video = export.fill_closed(video, args.fill)
    if args.scale:
        video = export.resize(video, scale=args.scale)
    background = _load_background(args.background, video, stream) if args.background else None
    return video, background


def _load_background(path: str, video, stream: bool = False):
    """The ``--background`` at the sketch's canvas (a still, frames, or with ``stream`` an open
    reader of a video: :func:`vecsketch.export.load_background`)."""
    from vecsketch import export

    return export.load_background(path, video.height, video.width, video.num_frames,
                                  stream=stream)  # fmt: skip


def _on_canvas(frames, video):
    """Input frames at the sketch's canvas size (a resized sketch, --scale, is overlaid on the
    clip resampled to its canvas)."""
    from vecsketch.export.background import on_canvas

    return on_canvas(frames, video)


def _export(video, out: Path, clip, background, quiet: bool) -> dict:
    from vecsketch import export

    frames = _on_canvas(clip.frames, video) if clip is not None else None
    paths = export.export_all(video, out, clip=frames, progress=not quiet)
    if background is not None:
        paths.update(export.export_on_background(video, background, out))
    return paths


def _export_streamed(video, out: Path, reader, background, quiet: bool, chunk: int) -> dict:
    """:func:`_export` for a long sketch: frames read, rendered and written ``chunk`` at a time;
    no GIFs (a GIF is assembled in memory)."""
    from vecsketch import export

    frames = None
    if reader is not None:

        def frames(a, b):
            return _on_canvas(reader.read(a, b).frames, video)

    paths = export.export_streamed(video, out, frames=frames, chunk=chunk, progress=not quiet)
    if background is not None:
        paths.update(export.export_on_background(video, background, out, chunk=chunk))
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


def _sketcher(cfg):
    """A :class:`VideoSketcher` whose semantic loss is built now: CLIP weights that are missing,
    unreadable, unsafe or of another architecture fail before the atlas trains."""
    from vecsketch import VideoSketcher

    sketcher = VideoSketcher(cfg)
    sketcher.semantic_loss()  # cached: fit uses this one
    return sketcher


@_one_run_per_folder
def cmd_sketch(args) -> int:
    from vecsketch import SketchConfig
    from vecsketch.video import Clip

    _setup_threads(args.threads)
    t0 = time.perf_counter()
    out = _prepare_out(args.out, resume=args.resume, force=args.force, inputs=_inputs(args))
    _check_device(args.device)
    if args.atlas and args.frame_wise:
        raise CliError("--atlas is not used by --frame-wise (the baseline has no atlas)")
    if args.clip_weights and not Path(args.clip_weights).expanduser().exists():
        raise CliError(f"--clip-weights {args.clip_weights}: no such file")
    plan = _check_chunks(args)
    _choose_frames(args)  # which frames, at what rate: said in one line
    _check_resources(args, out, plan)  # memory and disk, from the clip's headers
    clip = _load_input_clip(args)
    _check_loaded_clip(clip, args)
    print(f"clip: {clip.num_frames} frames of {clip.height}x{clip.width} from {args.input}"
          + (" with masks" if clip.has_masks else " (no masks)"))  # fmt: skip
    cfg = SketchConfig(
        num_strokes=args.strokes, steps=args.steps, refine_steps=args.refine_steps,
        warmup_steps=args.warmup_steps, width=args.width, frames_per_step=args.frames_per_step,
        frames_per_chunk=args.frames_per_chunk, clip_weights=args.clip_weights,
        clip_model=args.clip_model, atlas_steps=args.atlas_steps, atlas_seconds=args.atlas_seconds,
        frame_wise=args.frame_wise, seed=args.seed, device=args.device,
        checkpoint_every=args.checkpoint_every, progress=not args.quiet,
    )  # fmt: skip
    if isinstance(clip, Clip):
        atlas = _load_atlas(args.atlas, clip, cfg.device) if args.atlas else None
        return _run(_sketcher(cfg), clip, out, args, t0, atlas=atlas)
    with clip:  # a long clip: a ClipReader, sketched in chunks
        chunks = plan(clip.num_frames)
        if args.atlas:
            raise CliError(f"--atlas is one atlas of the whole clip, but this clip's "
                           f"{clip.num_frames} frames are sketched in {len(chunks)} chunks, each "
                           f"with its own atlas (--chunk-frames {args.chunk_frames}); leave "
                           "--atlas out, or give --max-frames / a larger --chunk-frames")  # fmt: skip
        if args.frame_wise:
            raise CliError(f"--frame-wise is not sketched in chunks: this clip has "
                           f"{clip.num_frames} frames, more than --chunk-frames "
                           f"{args.chunk_frames} (raise it to sketch the clip in one piece)")  # fmt: skip
        print(f"long clip: {len(chunks)} chunks of up to {max(b - a for a, b in chunks)} frames, "
              f"{args.chunk_overlap} shared by neighbours (--chunk-frames {args.chunk_frames}, "
              f"--chunk-overlap {args.chunk_overlap})")  # fmt: skip
        return _run(_sketcher(cfg), None, out, args, t0, reader=clip)


def _check_resources(args, out: Path, plan) -> None:
    """Before anything is decoded: the clip's frames (a chunk's, for a long clip) must fit in
    memory, and what the run writes must fit in ``out``'s free space. Sets
    ``args.estimated_bytes`` (what a full disk's message asks to free)."""
    from vecsketch.atlas import AtlasConfig, LayeredAtlas
    from vecsketch.export import estimate_run_bytes, require_free_space
    from vecsketch.video import available_memory, format_bytes, probe_clip

    crop = args.crop if args.crop else ("mask" if args.masks else None)
    info = probe_clip(args.input, max_frames=args.max_frames, size=args.size,
                      crop=None if crop == "none" else crop,
                      sample_fps=getattr(args, "sample_fps", None))  # fmt: skip
    T = max(info.num_frames, 1)  # 0: the header does not say; checked again as it is read
    held = min(T, args.chunk_frames)
    avail = available_memory()
    if avail is not None and held * 3 * info.height * info.width * 4 > avail:
        raise CliError(f"{held} frames of {info.width}x{info.height} (--size {_shown_size(args.size)}"
                       f") need {format_bytes(held * 3 * info.height * info.width * 4)} of memory "
                       f"({held} x 3 x {info.height} x {info.width} x 4 bytes), more than the "
                       f"{format_bytes(avail)} available: give a smaller --size or --max-frames")  # fmt: skip
    chunks = plan(T)
    scale = args.scale or 1.0
    params = 0
    if not args.frame_wise:
        longest = max(b - a for a, b in chunks)
        atlas = LayeredAtlas(AtlasConfig.default(), info.height, info.width, longest)
        params = sum(p.numel() for p in atlas.parameters()) * len(chunks)
    need = estimate_run_bytes(T, max(1, round(info.height * scale)),
                              max(1, round(info.width * scale)), num_strokes=args.strokes,
                              gif=len(chunks) == 1, atlas_parameters=params,
                              background=bool(args.background))  # fmt: skip
    args.estimated_bytes = need
    earlier = sum(p.stat().st_size for p in _run_outputs(out)) if (args.resume or args.force) else 0
    require_free_space(out, need, reclaimable=earlier)


def _choose_frames(args) -> None:
    """Which frames of the clip to sketch, at what rate: sets ``args.max_frames`` (None: every
    one) and ``args.sample_fps`` (None: every frame in order, at the clip's own rate) from
    --max-frames and --fps, and for a video file given neither, the default: at most
    DEFAULT_SKETCH_FRAMES frames at the clip's rate lowered to cover the whole clip, not below
    MIN_SKETCH_FPS (a frame folder keeps every frame, as before). For a video file it says
    what it chose in one line, naming the options that change it."""
    from vecsketch.video import probe_clip

    given, rate = args.max_frames, args.fps
    args.max_frames = None if given == "all" else given
    args.sample_fps = rate
    if Path(args.input).is_dir():
        return
    info = probe_clip(args.input)  # the header's rate, count and upright size
    source_fps, length = info.source_fps, info.duration
    if rate is None and given is None:
        args.max_frames = DEFAULT_SKETCH_FRAMES
        whole = DEFAULT_SKETCH_FRAMES / length if length > 0 else 0.0
        # Whole frames per second below the clip's own rate: previews and players keep them.
        args.sample_fps = source_fps if whole >= source_fps else min(
            source_fps, max(MIN_SKETCH_FPS, float(math.floor(whole))))  # fmt: skip
    elif rate is None:
        return  # --max-frames alone: the first N frames at the clip's own rate, as before
    elif given is None:
        args.max_frames = DEFAULT_SKETCH_FRAMES
    crop = args.crop if args.crop else ("mask" if args.masks else None)
    kept = probe_clip(args.input, max_frames=args.max_frames, size=args.size,
                      crop=None if crop == "none" else crop, sample_fps=args.sample_fps)  # fmt: skip
    n, r = kept.num_frames, args.sample_fps
    span = (info.num_frames - 1) / source_fps if info.num_frames else 0.0
    # Whole when the next sample would lie past the last frame.
    covers = "the whole clip" if n / r > span - 1e-6 else f"its first {n / r:.1f} s"
    print(f"{Path(args.input).name}: {length:.1f} s at {source_fps:.4g} fps, "
          f"{info.width}x{info.height} -> sketching {n} frames at {r:.4g} fps ({covers}) at "
          f"{kept.width}x{kept.height} (--max-frames, --fps, --size to change)")  # fmt: skip


def _shown_size(size) -> str:
    return f"{size[0]}x{size[1]}" if isinstance(size, tuple) else str(size)


def _check_loaded_clip(clip, args) -> None:
    """What the clip's frames say, before training: empty masks (no stroke could start there)
    and a frame rate the previews are written at another rate for (a warning)."""
    from vecsketch.export import preview_rates

    empty = clip.empty_masks
    if empty:
        shown = ", ".join(map(str, empty[:10])) + (", ..." if len(empty) > 10 else "")
        raise CliError(f"--masks {args.masks}: {len(empty)} of the {clip.num_frames} masks are "
                       f"empty (no pixel > 127: frames {shown}); strokes start on the foreground, "
                       "so every frame needs some: fix those masks, or leave --masks out")  # fmt: skip
    preview_rates(clip.fps)  # a rate players do not take: the previews' warning, said now


def _check_chunks(args):
    """The chunk settings, checked before anything is read: a plan for a clip's frame count.

    The rule is :func:`vecsketch.long_clip.plan_chunks`'s, said here in the options' names; a
    rule of the library's that this check does not know is reported with its own words."""
    from vecsketch.long_clip import plan_chunks

    C, O = args.chunk_frames, args.chunk_overlap
    if O >= C:
        raise CliError(f"--chunk-overlap must be smaller than --chunk-frames, got "
                       f"--chunk-overlap {O} and --chunk-frames {C}")  # fmt: skip
    if C < 3 * O:
        raise CliError(f"--chunk-frames must be at least 3 x --chunk-overlap, so that the {O} "
                       "frames a chunk shares with the previous chunk and those it shares with "
                       f"the next never meet; got --chunk-frames {C} and --chunk-overlap {O}: "
                       "lower --chunk-overlap or raise --chunk-frames")  # fmt: skip
    try:
        plan_chunks(C + 1, C, O)
    except ValueError as exc:
        raise CliError(f"--chunk-frames {C} with --chunk-overlap {O}: {exc}") from None
    return lambda n: plan_chunks(n, C, O)


def _run(sketcher, clip, out: Path, args, t0: float, atlas=None, reader=None) -> int:
    """Fit and export into ``out``; every input has been checked. With ``reader`` (a long
    clip, ``clip`` None) the clip is sketched in chunks and exported a chunk at a time. Under
    ``torchrun`` every process fits (data-parallel over frames); rank 0 alone removes, writes
    and prints."""
    from vecsketch.distributed import is_main_process

    lead = is_main_process("auto")
    inputs = _inputs(args).values()
    if args.force and lead:
        _remove_run_outputs(out, keep_checkpoints=False, inputs=inputs)
    _barrier()
    try:
        if reader is None:
            video = sketcher.fit(
                clip, atlas=atlas, checkpoint_dir=out / _CHECKPOINTS, resume=args.resume
            )
        else:
            from vecsketch.long_clip import sketch_long_clip

            video = sketch_long_clip(reader, sketcher=sketcher, chunk_frames=args.chunk_frames,
                                     overlap=args.chunk_overlap, checkpoint_dir=out / _CHECKPOINTS,
                                     resume=args.resume, progress=not args.quiet)  # fmt: skip
        if not lead:
            return 0
        # A resumed run's earlier exports go: the folder then holds exactly this run's files.
        _remove_run_outputs(out, keep_checkpoints=True, inputs=inputs)
        video.save(out / "sketch.npz")  # the result is safe before any export runs
        paths = {}
        if reader is None and video.atlas is not None:
            paths["atlas"] = video.atlas.save(out / "atlas.pt")
            video.atlas.export(out / "atlas", clip, progress=not args.quiet)
            paths["atlas outputs"] = out / "atlas"
        video, background = _apply(video, args, stream=reader is not None)
        if reader is None:
            paths.update(_export(video, out, clip, background, args.quiet))
        else:
            with contextlib.ExitStack() as stack:
                if hasattr(background, "close"):  # a background video, read a chunk at a time
                    stack.enter_context(background)
                paths.update(_export_streamed(video, out, reader, background, args.quiet,
                                              args.chunk_frames))  # fmt: skip
    except KeyboardInterrupt:
        how = "--resume" + (" (instead of --force)" if args.force else "")
        print(f"\ninterrupted: progress is saved in {out / _CHECKPOINTS}; "
              f"run the same command with {how} to continue", file=sys.stderr)  # fmt: skip
        return 130
    _print_outputs(paths, out)
    if reader is not None:
        print(_LONG_NOTE.format(ck=out / _CHECKPOINTS))
    print(f"done in {time.perf_counter() - t0:.0f} s; the results are in {out}")
    # The last line names the one file to look at: the page shows everything side by side.
    page = paths.get("html") or paths.get("svg") or out / "index.html"
    print(f"open {page} in a browser")
    return 0


_LONG_NOTE = (
    "long clip: no GIFs (they are assembled in memory) and no atlas outputs (every "
    "chunk has its own atlas: {ck}/chunk_*/atlas.pt)"
)


@_one_run_per_folder
def cmd_demo(args) -> int:
    from vecsketch import SketchConfig
    from vecsketch.data import synthetic_clip

    _setup_threads(args.threads)
    t0 = time.perf_counter()
    out = _prepare_out(args.out, resume=args.resume, force=args.force)
    # Step budgets throughout (no time limits), so the demo gives the same sketch everywhere.
    if args.quick:
        clip = synthetic_clip(frames=8, size=64)
        cfg = SketchConfig(num_strokes=12, steps=20, atlas_steps=150,
                           progress=not args.quiet)  # fmt: skip
    else:
        clip = synthetic_clip(frames=24, size=128)
        cfg = SketchConfig(num_strokes=32, steps=300, atlas_steps=1200,
                           progress=not args.quiet)  # fmt: skip
    print(f"demo: the synthetic clip, {clip.num_frames} frames of {clip.height}x{clip.width}")
    for name in ("recolor", "width_scale", "scale", "fill", "background"):
        setattr(args, name, None)
    return _run(_sketcher(cfg), clip, out, args, t0)


def cmd_render(args) -> int:
    import torch

    from vecsketch import SketchVideo, load_svg
    from vecsketch.export import Fills, render, with_fills
    from vecsketch.export.color import parse_color
    from vecsketch.video import write_image

    out = Path(args.png)
    if out.is_dir():  # a folder: the PNG goes into it, named after the SVG
        out = out / (Path(args.svg).stem + ".png")
    s = load_svg(args.svg)
    rgb = parse_color("--background", args.background, 1, dtype=torch.float32, device="cpu")[0, :3]
    video = SketchVideo(s.points[None], s.widths[None], s.colors, s.height, s.width, 1.0, {})
    filled = (s.fills[:, 3] > 0).nonzero().flatten().tolist()
    if filled:
        fills = Fills(tuple(filled), tuple(tuple(s.fills[k].tolist()) for k in filled), s.fill_rule)
        video = with_fills(video, fills)
    img = render(video, background=rgb, scale=args.scale)[0]
    write_image(out, img)  # atomic: a failed or interrupted write leaves no partial PNG
    print(f"wrote {out} ({img.shape[2]}x{img.shape[1]}, {s.points.shape[0]} strokes"
          + (f", {len(filled)} filled)" if filled else ")"))  # fmt: skip
    return 0


@_one_run_per_folder
def cmd_apply(args) -> int:
    from vecsketch import SketchVideo
    from vecsketch.long_clip import DEFAULT_CHUNK_FRAMES
    from vecsketch.video import IMAGE_EXTENSIONS, probe_clip

    out = _prepare_out(args.out, force=args.force, resumable=False, inputs=_inputs(args))
    video = SketchVideo.load(Path(args.sketch))
    # A long sketch is exported a chunk of frames at a time, as 'sketch' exports it.
    long = video.num_frames > DEFAULT_CHUNK_FRAMES
    clip = None
    if args.input:
        args.size = (video.height, video.width)
        args.crop = "mask" if args.masks else None
        args.max_frames = video.num_frames
        # A video sketched at another rate than its own was sampled by time: so is the overlay.
        args.sample_fps = None
        if Path(args.input).is_file() and Path(args.input).suffix.lower() not in IMAGE_EXTENSIONS:
            own = probe_clip(args.input).source_fps
            if abs(own - video.fps) > 1e-9 * own:
                args.sample_fps = float(video.fps)
        args.chunk_frames = DEFAULT_CHUNK_FRAMES if long else None
        clip = _load_input_clip(args)
    with contextlib.ExitStack() as stack:
        if long and clip is not None:
            stack.enter_context(clip)
        video, background = _apply(video, args, stream=long)
        if hasattr(background, "close"):
            stack.enter_context(background)
        if args.force:
            _remove_run_outputs(out, keep_checkpoints=False, inputs=_inputs(args).values())
        if long:
            paths = _export_streamed(video, out, clip, background, args.quiet, DEFAULT_CHUNK_FRAMES)
        else:
            paths = _export(video, out, clip, background, args.quiet)
        if args.lottie:
            from vecsketch.export import export_lottie

            paths["lottie_file"] = export_lottie(video, args.lottie)
    _print_outputs(paths, out)
    if long:
        print(f"long sketch ({video.num_frames} frames): no GIFs (they are assembled in memory)")
    return 0


def _one_line_warnings() -> None:
    """Library warnings on the command line read as one line each, without source excerpts."""
    import warnings

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"vecsketch: warning: {message}", file=file or sys.stderr)

    warnings.showwarning = show


@contextlib.contextmanager
def _sigterm_as_ctrl_c() -> Iterator[None]:
    """SIGTERM (kill, Slurm, container runtimes) stops a command as Ctrl-C does: training saves
    after the current step (its own handler, :class:`vecsketch.interrupt.InterruptFlag`, takes
    over while it runs), and anywhere else the command ends with status 130, not killed."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _disk_full_line(exc, args) -> str:
    """A full disk in one line: by how much, and how to go on (``--resume`` keeps the
    checkpoints already written: the training done is not lost)."""
    import shutil

    if exc.needed is not None and exc.free is not None:
        short = math.ceil((exc.needed - exc.free) / 1e6)
        return (f"not enough space in {exc.folder}: this run writes about "
                f"{math.ceil(exc.needed / 1e6)} MB and {exc.free / 1e6:.0f} MB are free: free "
                f"{short} MB, or give a smaller --size or --max-frames")  # fmt: skip
    need = getattr(args, "estimated_bytes", None)
    try:
        free = shutil.disk_usage(exc.folder).free
    except OSError:
        free = 0
    short = max(1, math.ceil(((need or 0) - free) / 1e6))
    again = " with --resume" if getattr(args, "command", None) in ("sketch", "demo") else ""
    # (capitalised as the system says it: scripts grep for "No space left")
    return f"No space left on device writing into {exc.folder}: free {short} MB and run again{again}"


def _is_user_error(exc: BaseException) -> bool:
    """Errors the user can act on (bad files, options, folders, a missing extra, memory);
    anything else (TypeError, RuntimeError, ...) from inside vecsketch is a bug."""
    if isinstance(exc, (CliError, ValueError, OSError, ImportError, MemoryError)):
        return True
    import torch

    return isinstance(exc, torch.cuda.OutOfMemoryError)


def _barrier() -> None:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def _peer_stopped(exc: BaseException) -> bool:
    """Whether ``exc`` is a collective failing because another rank's process went away."""
    text = str(exc).lower()
    return isinstance(exc, RuntimeError) and any(
        cue in text for cue in ("closed by peer", "connection reset", "broken pipe")
    )


def _start_distributed(args) -> bool:
    """Join the process group ``torchrun`` (or Slurm with the same variables) describes:
    ``WORLD_SIZE`` > 1 in the environment. Backend gloo for the CPU, NCCL for CUDA (one GPU per
    process: ``LOCAL_RANK`` picks it). Returns True when this process started the group."""
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if world <= 1 or args.command != "sketch":
        return False
    import torch
    import torch.distributed as dist

    if dist.is_initialized():
        return False
    cuda = str(getattr(args, "device", "cpu")).startswith("cuda")
    if cuda:
        local = int(os.environ.get("LOCAL_RANK", "0"))
        args.device = f"cuda:{local}"
        torch.cuda.set_device(local)
    from vecsketch.distributed import init_process_group

    # vecsketch's, not torch's: the group is then freed at destroy_process_group (see there)
    init_process_group("nccl" if cuda else "gloo", init_method="env://")
    if dist.get_rank() != 0:  # one process speaks: the others' progress bars and lines go
        args.quiet = True
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - for the process's lifetime
    return True


def _version() -> str:
    """The installed distribution's version (what pip installed, also for a wheel), else the
    package's own ``__version__`` (a checkout on ``PYTHONPATH``, never installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("vecsketch")
    except PackageNotFoundError:
        from vecsketch import __version__

        return __version__


def main(argv: list[str] | None = None) -> int:
    _one_line_warnings()
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        print(f"vecsketch {_version()}")
        return 0
    if args.command is None:
        parser.print_help()
        return 2
    commands = {"sketch": cmd_sketch, "demo": cmd_demo, "render": cmd_render, "apply": cmd_apply}
    started = False
    try:
        with _sigterm_as_ctrl_c():
            started = _start_distributed(args)
            return commands[args.command](args)
    except KeyboardInterrupt:
        print("\ninterrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if os.environ.get("VECSKETCH_DEBUG"):
            raise
        # One line: a message's lines (e.g. the places searched for CLIP weights) joined.
        msg = " ".join(line.strip() for line in str(exc).strip().splitlines() if line.strip())
        msg = msg or type(exc).__name__
        from vecsketch.atomic import DiskFullError

        if isinstance(exc, DiskFullError):
            msg = _disk_full_line(exc, args)
        if _is_user_error(exc):
            print(f"vecsketch {args.command}: error: {msg}", file=sys.stderr)
            return 2
        if started and _peer_stopped(exc):
            # Not this process's fault: another rank stopped (its own message says why).
            print(f"vecsketch {args.command}: error: another process of this run stopped "
                  f"(its message is above); this one stops too", file=sys.stderr)  # fmt: skip
            return 1
        traceback.print_exc()
        print(f"vecsketch {args.command}: internal error: {type(exc).__name__}: {msg}; "
              f"{BUG_REPORT}", file=sys.stderr)  # fmt: skip
        return 1
    finally:
        if started:
            import torch.distributed as dist

            dist.destroy_process_group()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""Long clips: sketched in overlapping chunks of frames, as one sketch video with the same N strokes.

    plan     = plan_chunks(T, chunk_frames, overlap)   [(0, e_0), (e_0 - O, e_1), ...]
    chunk 0  = VideoSketcher.fit(frames [0, e_0))                     its own atlas, flow, init
    chunk k  = VideoSketcher.fit(frames [e_{k-1} - O, e_k),
                                 anchor = chunk k-1's strokes in the O shared frames)
    video    = stitch_chunks(chunks)                    the shared frames from chunk k

Every chunk trains its own atlas and computes its own flow, so memory follows the chunk, not the
clip: a :class:`~vecsketch.video.ClipReader` decodes a chunk's frames when it is sketched, the
overlap frames are kept from the previous chunk, and only the strokes (T x N x 8 floats) of the
whole clip are held. Stroke identity carries across chunks through a
:class:`~vecsketch.StrokeAnchor`: the strokes of a chunk's first O frames start from the previous
chunk's result there (the other frames from them, carried along the optical flow) and an
:class:`~vecsketch.losses.AnchorLoss` holds them to it. The stitched video takes the shared
frames from the later chunk (``stitch="next"``: optimised with the rest of that chunk and held
to the earlier one's, it had the least flicker and jitter at the seams), from the earlier one
(``"previous"``), or cross-fades them from one chunk's strokes to the next's with smoothstep
weights (``"blend"``): docs/benchmarks.md measures the three.

Chunks run one after another: chunk k+1 starts from chunk k's result. Inside a chunk the
sketcher runs data-parallel over a ``torch.distributed`` process group as usual (every process
holds the chunk, renders its share of each step's frames; rank 0 writes every file).

Checkpoints (with ``checkpoint_dir``): ``chunks.json`` (the plan), and per chunk a folder
``chunk_003/`` with the sketcher's own checkpoints (``sketch.pt``, ``atlas.pt``, atlas training)
and ``result.pt`` once the chunk is finished. ``resume=True`` loads the finished chunks' results
(nothing is recomputed) and continues the first unfinished chunk from its own checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from vecsketch._checks import describe, require_number, require_positive_int
from vecsketch.atomic import write_text_atomic
from vecsketch.checkpoint import (
    check_resumable,
    check_same_input,
    input_fingerprint,
    load_checkpoint,
    save_checkpoint,
)
from vecsketch.outputs import PLAN_FILE, RESULT_FILE, chunk_checkpoints
from vecsketch.sketch_video import SketchVideo
from vecsketch.sketcher import RESUMABLE, SketchConfig, StrokeAnchor, VideoSketcher
from vecsketch.video import Clip, ClipReader

__all__ = [
    "DEFAULT_CHUNK_FRAMES",
    "DEFAULT_OVERLAP",
    "STITCH_MODES",
    "ChunkResult",
    "plan_chunks",
    "stitch_chunks",
    "sketch_long_clip",
]

#: Frames per chunk (the paper's clips are 50 frames) and frames shared by neighbouring chunks.
DEFAULT_CHUNK_FRAMES = 50
DEFAULT_OVERLAP = 8
#: How the shared frames are stitched: the later chunk's (the default), the earlier chunk's, or
#: a smooth cross-fade from one to the other.
STITCH_MODES = ("next", "previous", "blend")

# What a chunk's folder holds is vecsketch.outputs.CHUNK_FILES (a fresh run removes exactly
# those, never other files).
_PLAN_FILE = PLAN_FILE
_RESULT_FILE = RESULT_FILE
_RESULT_FORMAT = "vecsketch.long_clip.chunk/1"


def chunk_folder(checkpoint_dir: str | os.PathLike, index: int) -> Path:
    """``checkpoint_dir/chunk_003`` for chunk 3: its checkpoints and finished result."""
    return Path(checkpoint_dir) / f"chunk_{index:03d}"


def _check_settings(chunk_frames: object, overlap: object) -> tuple[int, int]:
    chunk_frames = require_positive_int("chunk_frames", chunk_frames)
    overlap = require_positive_int("overlap", overlap)
    if overlap >= chunk_frames:
        raise ValueError(
            f"overlap must be smaller than chunk_frames, got overlap={overlap} and "
            f"chunk_frames={chunk_frames}"
        )
    if chunk_frames < 3 * overlap:
        # With chunks of at most C frames, the plan's chunks reach at least (C - O) / 2 frames
        # past the previous one: at least O when C >= 3 O, so the frames a chunk shares with
        # the previous chunk and those it shares with the next never meet.
        raise ValueError(
            f"chunk_frames must be at least 3 x overlap, so that the {overlap} frames a chunk "
            "shares with the previous chunk and those it shares with the next never meet; got "
            f"chunk_frames={chunk_frames} and overlap={overlap}: lower overlap or raise "
            "chunk_frames"
        )
    return chunk_frames, overlap


def plan_chunks(num_frames: int, chunk_frames: int = DEFAULT_CHUNK_FRAMES,
                overlap: int = DEFAULT_OVERLAP) -> list[tuple[int, int]]:  # fmt: skip
    """The chunks of a ``num_frames``-frame clip: ``[(start, stop), ...]``, frames ``start:stop``.

    One chunk ``(0, T)`` when ``T <= chunk_frames``. Otherwise the fewest chunks of at most
    ``chunk_frames`` frames, of about equal length, each sharing exactly ``overlap`` frames with
    the next (``start_{k+1} = stop_k - overlap``) and reaching at least ``overlap`` frames past
    the previous one (``stop_k - stop_{k-1} >= overlap``: its two shared parts never meet).

    Raises:
        ValueError: ``overlap >= chunk_frames``, ``chunk_frames < 3 * overlap``, or a count < 1.
    """
    T = require_positive_int("num_frames", num_frames)
    C, O = _check_settings(chunk_frames, overlap)
    if T <= C:
        return [(0, T)]
    n = math.ceil((T - O) / (C - O))
    # chunk k's new frames end at O + (k+1)(T-O)/n (rounded down): lengths differ by one at most
    stops = [O + ((k + 1) * (T - O)) // n for k in range(n)]
    return [(0 if k == 0 else stops[k - 1] - O, stop) for k, stop in enumerate(stops)]


@dataclass
class ChunkResult:
    """One chunk's sketch: frames ``start:stop`` of the clip.

    Attributes:
        index: the chunk's number k (0-based).
        start, stop: its frames in the clip.
        points: (L, N, 4, 2) float control points, L = stop - start.
        widths: (L, N) the widths shown (visibility fade included).
        base_widths: (L, N) the widths before the fade (what the next chunk's anchor holds).
        colors: (N, 4) straight RGBA.
        meta: JSON-serialisable summary (the loss terms, their last values, timings).
    """

    index: int
    start: int
    stop: int
    points: torch.Tensor
    widths: torch.Tensor
    base_widths: torch.Tensor
    colors: torch.Tensor
    meta: dict[str, Any] = field(default_factory=dict)

    def state(self) -> dict[str, Any]:
        """The checkpoint form (tensors, numbers, strings; loads with ``weights_only``)."""
        d = dataclasses.asdict(self)
        d["meta"] = json.dumps(self.meta)
        return dict(d, format=_RESULT_FORMAT)


def _blend_weights(n: int, dtype: torch.dtype) -> torch.Tensor:
    """(n,) weights of the later chunk over the n shared frames: smoothstep from ~0 to ~1, so
    the strokes move from one chunk's to the next's with no jump in position or speed."""
    x = torch.arange(1, n + 1, dtype=torch.float64) / (n + 1)
    return (x * x * (3 - 2 * x)).to(dtype)


def stitch_chunks(
    chunks: Sequence[ChunkResult], *, mode: str = "next"
) -> tuple[torch.Tensor, torch.Tensor]:
    """The whole clip's strokes from its chunks' (in order, as :func:`plan_chunks` cut them).

    Args:
        chunks: the chunks' results; chunk k+1 starts inside chunk k (the shared frames).
        mode: ``"next"`` / ``"previous"``: the frames chunk k shares with chunk k+1 are chunk
            k+1's / chunk k's; ``"blend"``: they cross-fade from chunk k's strokes to chunk
            k+1's with smoothstep weights (positions and widths).
    Returns:
        points (T, N, 4, 2) and widths (T, N), T = the last chunk's stop.
    """
    if mode not in STITCH_MODES:
        raise ValueError(f"mode must be one of {', '.join(STITCH_MODES)}, got {mode!r}")
    if not isinstance(chunks, Sequence) or not chunks:
        raise ValueError(
            f"chunks must be a non-empty sequence of ChunkResult, got {describe(chunks)}"
        )
    for k, c in enumerate(chunks):
        if not isinstance(c, ChunkResult):
            raise TypeError(f"chunks[{k}] must be a ChunkResult, got {describe(c)}")
        if tuple(c.points.shape[:1]) != (c.stop - c.start,) or c.widths.shape != c.points.shape[:2]:
            raise ValueError(f"chunks[{k}] holds {tuple(c.points.shape)} points and "
                             f"{tuple(c.widths.shape)} widths for frames {c.start}:{c.stop}")  # fmt: skip
        if c.points.shape[1:] != chunks[0].points.shape[1:]:
            raise ValueError(f"chunks[{k}] has {c.points.shape[1]} strokes, chunk 0 "
                             f"{chunks[0].points.shape[1]}: every chunk has the same strokes")  # fmt: skip
    if chunks[0].start != 0:
        raise ValueError(f"the first chunk must start at frame 0, got {chunks[0].start}")
    for a, b in zip(chunks[:-1], chunks[1:], strict=True):
        if not a.start < b.start < a.stop < b.stop:
            raise ValueError(f"chunk {b.index} (frames {b.start}:{b.stop}) must start inside "
                             f"chunk {a.index} (frames {a.start}:{a.stop}) and end after it")  # fmt: skip
    T = chunks[-1].stop
    ref = chunks[0]
    points = torch.empty((T, *ref.points.shape[1:]), dtype=ref.points.dtype)
    widths = torch.empty((T, ref.widths.shape[1]), dtype=ref.widths.dtype)
    for c in reversed(chunks) if mode == "previous" else chunks:
        points[c.start : c.stop] = c.points
        widths[c.start : c.stop] = c.widths
    if mode == "blend":
        for a, b in zip(chunks[:-1], chunks[1:], strict=True):
            o = a.stop - b.start
            w = _blend_weights(o, points.dtype)
            points[b.start : a.stop] = torch.lerp(a.points[-o:], b.points[:o].to(points),
                                                  w[:, None, None, None])  # fmt: skip
            widths[b.start : a.stop] = torch.lerp(a.widths[-o:], b.widths[:o].to(widths),
                                                  w[:, None].to(widths))  # fmt: skip
    return points, widths


class _InMemory:
    """A :class:`~vecsketch.video.Clip` read like a :class:`~vecsketch.video.ClipReader`."""

    def __init__(self, clip: Clip) -> None:
        self.clip = clip
        self.num_frames, self.height, self.width = len(clip), clip.height, clip.width
        self.fps, self.source = float(clip.fps), clip.source

    def read(self, start: int, stop: int) -> Clip:
        return self.clip.subclip(start, stop)

    def close(self) -> None:
        pass


def _join(tail: Clip, new: Clip) -> Clip:
    """The previous chunk's last frames followed by newly read ones, as one clip."""

    def cat(a, b):
        return None if a is None or b is None else torch.cat([a, b])

    return dataclasses.replace(
        new,
        frames=torch.cat([tail.frames, new.frames]),
        masks=cat(tail.masks, new.masks),
        foreground_affine=cat(tail.foreground_affine, new.foreground_affine),
        background_affine=cat(tail.background_affine, new.background_affine),
    )


def _summary(video: SketchVideo) -> dict[str, Any]:
    history = video.meta.get("history", [])
    last = history[-1] if history else {}
    return dict(losses=video.meta.get("losses", {}),
                final={k: v for k, v in last.items() if isinstance(v, float)},
                timings=dict(video.meta.get("timings", {})))  # fmt: skip


def _load_result(path: Path, index: int, span: tuple[int, int], config: SketchConfig):
    state = load_checkpoint(path, map_location="cpu")
    if not isinstance(state, dict) or state.get("format") != _RESULT_FORMAT:
        raise ValueError(f"cannot resume from {path}: it is not a long-clip chunk result")
    if (state["index"], state["start"], state["stop"]) != (index, *span):
        raise ValueError(f"cannot resume from {path}: it holds chunk {state['index']} (frames "
                         f"{state['start']}:{state['stop']}), the plan's chunk {index} is frames "
                         f"{span[0]}:{span[1]}")  # fmt: skip
    check_resumable(path, json.loads(state["config"]), config.to_dict(),
                    may_change=RESUMABLE + ("clip_weights",),
                    also=" (they apply to the chunks still to run)",
                    defaults=SketchConfig().to_dict())  # fmt: skip
    res = ChunkResult(index=index, start=span[0], stop=span[1], points=state["points"],
                      widths=state["widths"], base_widths=state["base_widths"],
                      colors=state["colors"], meta=json.loads(state["meta"]))  # fmt: skip
    return res, state.get("input")  # what it was made from (None before fingerprints)


def _check_plan(ckdir: Path, plan_doc: dict[str, Any]) -> None:
    """On resume: the checkpoints must be of the same clip, cut into the same chunks."""
    path = ckdir / _PLAN_FILE
    if not path.is_file():
        return
    try:
        saved = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ValueError(f"cannot resume from {path}: it is damaged ({exc})") from exc
    if not isinstance(saved, dict):
        raise ValueError(f"cannot resume from {path}: it is not a chunk plan")
    changed = [f"{k} {saved.get(k)} then, {plan_doc[k]} now" for k in plan_doc
               if k != "chunks" and saved.get(k) != plan_doc[k]]  # fmt: skip
    if changed or saved.get("chunks") != plan_doc["chunks"]:
        raise ValueError(f"cannot resume from {path}: the run was chunked differently "
                         f"({'; '.join(changed) or 'other chunks'}); resume with the same clip, "
                         "chunk_frames and overlap")  # fmt: skip


def _clear(ckdir: Path) -> None:
    """A fresh run: remove what an earlier run left in the chunk folders (our files only), so
    that a later resume cannot pick up an older run's chunks."""
    for p in chunk_checkpoints(ckdir):  # never through a symbolic link
        p.unlink()


def _kept(clip: Clip, start: int) -> Clip:
    """Frames ``start:`` of a chunk, copied (a view would keep the whole chunk in memory)."""
    part = clip.subclip(start)

    def copy(x):
        return None if x is None else x.clone()

    return dataclasses.replace(part, frames=part.frames.clone(), masks=copy(part.masks),
                               foreground_affine=copy(part.foreground_affine),
                               background_affine=copy(part.background_affine))  # fmt: skip


def sketch_long_clip(
    source: str | os.PathLike | Clip | ClipReader,
    config: SketchConfig | None = None,
    *,
    masks: str | os.PathLike | None = None,
    size: int | tuple[int, int] | None = None,
    crop: str | tuple[int, int, int, int] | None = None,
    max_frames: int | None = None,
    chunk_frames: int = DEFAULT_CHUNK_FRAMES,
    overlap: int = DEFAULT_OVERLAP,
    stitch: str = "next",
    anchor_weight: float = 1.0,
    checkpoint_dir: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    sketcher: VideoSketcher | None = None,
    atlas: Callable[[Clip], Any] | None = None,
    process_group: object = "auto",
    on_chunk: Callable[[ChunkResult], None] | None = None,
) -> SketchVideo:
    """Sketch a clip of any length in overlapping chunks (module docstring): one sketch video.

    Args:
        source: a video file or folder of frames (read a chunk at a time with a
            :class:`~vecsketch.video.ClipReader` made from ``masks``, ``size``, ``crop`` and
            ``max_frames``, as :func:`~vecsketch.video.load_clip` takes them), a ClipReader, or
            a :class:`~vecsketch.video.Clip` in memory.
        config: the :class:`~vecsketch.SketchConfig` of every chunk (default settings if None).
        chunk_frames: frames per chunk at most (a clip of at most this many is one chunk).
        overlap: frames shared by neighbouring chunks (>= 1; chunk_frames >= 3 x overlap).
        stitch: how the shared frames are stitched, one of :data:`STITCH_MODES`.
        anchor_weight: weight of the :class:`~vecsketch.losses.AnchorLoss` holding a chunk's
            shared frames to the previous chunk's strokes (per pixel).
        checkpoint_dir: folder of ``chunks.json`` and the ``chunk_003/`` folders; a fresh run
            (``resume=False``) removes the checkpoints an earlier run left there.
        resume: load the finished chunks' results and continue the first unfinished chunk.
        progress: a line per chunk on stderr (the sketcher's bars follow ``config.progress``).
        sketcher: a :class:`~vecsketch.VideoSketcher` to fit every chunk with (its semantic
            loss is built once), instead of one made from ``config`` and ``process_group``.
        atlas: ``atlas(chunk_clip)`` gives a trained atlas of a chunk; None trains one per
            chunk with the config's atlas settings (checkpointed in the chunk's folder).
        process_group: as in :class:`~vecsketch.VideoSketcher` (every chunk runs data-parallel
            in it; rank 0 writes every file).
        on_chunk: called with each chunk's :class:`ChunkResult`, in order (finished chunks
            loaded on resume included).
    Returns:
        a :class:`~vecsketch.SketchVideo` of all T frames: points (T, N, 4, 2), widths (T, N)
        (visibility fade included), the same N strokes throughout; ``meta["long_clip"]``
        holds the plan and each chunk's loss summary.

    Raises:
        ValueError: bad chunk settings (:func:`plan_chunks`), ``frame_wise`` settings (they
            have no strokes to carry across chunks), or checkpoints of another run on resume.
        KeyboardInterrupt: Ctrl-C or SIGTERM, after the current step was saved.
    """
    from vecsketch.distributed import rank_world, resolve_process_group

    chunk_frames, overlap = _check_settings(chunk_frames, overlap)
    if stitch not in STITCH_MODES:
        raise ValueError(f"stitch must be one of {', '.join(STITCH_MODES)}, got {stitch!r}")
    anchor_weight = require_number("anchor_weight", anchor_weight, minimum=0)
    if sketcher is not None:
        if not isinstance(sketcher, VideoSketcher):
            raise TypeError(f"sketcher must be a VideoSketcher, got {describe(sketcher)}")
        if config is not None and config != sketcher.config:
            raise ValueError("give config or a sketcher (which has its own config), not both")
    else:
        if config is not None and not isinstance(config, SketchConfig):
            raise TypeError(f"config must be a SketchConfig, got {describe(config)}")
        sketcher = VideoSketcher(config, process_group=process_group)
    config = sketcher.config
    if config.frame_wise:
        raise ValueError("frame_wise sketches have no strokes to carry across chunks: sketch "
                         "the clip with frame_wise=False, or in one piece")  # fmt: skip
    if atlas is not None and not callable(atlas):
        raise TypeError(f"atlas must be a callable chunk_clip -> atlas, got {describe(atlas)}")
    if resume and checkpoint_dir is None:
        raise ValueError("resume=True needs a checkpoint_dir")

    own_reader = not isinstance(source, (Clip, ClipReader))
    frames: _InMemory | ClipReader
    if isinstance(source, Clip):
        frames = _InMemory(source)
    elif isinstance(source, ClipReader):
        frames = source
    else:
        frames = ClipReader(source, masks, max_frames=max_frames, size=size, crop=crop)
    if not own_reader and (masks, size, crop, max_frames) != (None, None, None, None):
        raise ValueError("masks, size, crop and max_frames apply to a path source; a Clip or "
                         "ClipReader is used as it is")  # fmt: skip
    try:
        return _sketch_chunks(frames, sketcher, chunk_frames, overlap, stitch, anchor_weight,
                              checkpoint_dir, resume, progress, atlas, on_chunk,
                              resolve_process_group, rank_world)  # fmt: skip
    finally:
        if own_reader:
            frames.close()


def _sketch_chunks(frames, sketcher, chunk_frames, overlap, stitch, anchor_weight, checkpoint_dir,
                   resume, progress, atlas, on_chunk, resolve_process_group, rank_world):  # fmt: skip
    config = sketcher.config
    T = frames.num_frames
    plan = plan_chunks(T, chunk_frames, overlap)
    group = resolve_process_group(sketcher.process_group)
    lead = rank_world(group)[0] == 0
    ckdir = Path(checkpoint_dir) if checkpoint_dir is not None else None
    plan_doc = dict(num_frames=T, chunk_frames=chunk_frames, overlap=overlap,
                    size=[frames.height, frames.width], chunks=[list(s) for s in plan])  # fmt: skip
    if ckdir is not None:
        if resume:
            _check_plan(ckdir, plan_doc)
        if lead:
            if not resume:
                _clear(ckdir)
            write_text_atomic(ckdir / _PLAN_FILE, json.dumps(plan_doc, indent=1) + "\n")

    def say(text: str) -> None:
        if progress and lead:
            from tqdm.auto import tqdm

            tqdm.write(text, file=sys.stderr)  # between the sketcher's bars, like them

    results: list[ChunkResult] = []
    tail: Clip | None = None  # the last frames of the chunk just sketched (the next one's start)
    for k, (start, stop) in enumerate(plan):
        head = f"chunk {k + 1}/{len(plan)}: frames {start}-{stop - 1} of {T}"
        result_path = chunk_folder(ckdir, k) / _RESULT_FILE if ckdir is not None else None
        if resume and result_path is not None and result_path.is_file():
            res, made_from = _load_result(result_path, k, (start, stop), config)
            # the finished chunk must be of this clip: its frames are read again to tell
            check_same_input(result_path, made_from, input_fingerprint(frames.read(start, stop)))
            say(f"{head}: finished earlier, loaded from {result_path}")
            results.append(res)
            tail = None
            if on_chunk is not None:
                on_chunk(res)
            continue
        shared = 0 if k == 0 else plan[k - 1][1] - start
        say(f"{head}" + (f" ({shared} shared with chunk {k})" if shared else ""))
        t0 = time.perf_counter()
        if tail is not None and shared and len(tail) == shared:
            clip = _join(tail, frames.read(start + shared, stop))
        else:
            clip = frames.read(start, stop)
        tail = None
        anchor = None
        if shared:
            prev = results[-1]
            anchor = StrokeAnchor(frames=torch.arange(shared), points=prev.points[-shared:],
                                  widths=prev.base_widths[-shared:], weight=float(anchor_weight))  # fmt: skip
        video = sketcher.fit(
            clip,
            atlas=atlas(clip) if atlas is not None else None,
            checkpoint_dir=chunk_folder(ckdir, k) if ckdir is not None else None,
            resume=resume,
            anchor=anchor,
        )
        res = ChunkResult(index=k, start=start, stop=stop, points=video.points,
                          widths=video.widths, base_widths=video.base_widths.to(video.widths),
                          colors=video.colors, meta=_summary(video))  # fmt: skip
        if result_path is not None and lead:
            save_checkpoint(result_path, dict(res.state(), config=json.dumps(config.to_dict()),
                                              input=input_fingerprint(clip)))  # fmt: skip
        results.append(res)
        if k + 1 < len(plan):
            nxt = plan[k + 1][0]
            tail = _kept(clip, nxt - start)  # the next chunk's shared frames
        del clip, video
        say(f"{head}: done in {time.perf_counter() - t0:.0f} s")
        if on_chunk is not None:
            on_chunk(res)

    points, widths = stitch_chunks(results, mode=stitch)
    meta = dict(config=config.to_dict(), source=frames.source,
                long_clip=dict(chunk_frames=chunk_frames, overlap=overlap, stitch=stitch,
                               anchor_weight=float(anchor_weight),
                               chunks=[dict(start=r.start, stop=r.stop, **r.meta) for r in results]))  # fmt: skip
    return SketchVideo(points, widths, results[0].colors, frames.height, frames.width,
                       frames.fps, meta)  # fmt: skip

"""Long clips in overlapping chunks: the plan, the stitching, one sketch video with the same
strokes throughout, continuity across the seams, exact resume, memory bounded by the chunk."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from PIL import Image

from affine_atlas import AffineAtlas
from spawned import run_spawned
from vecsketch import SketchConfig, SketchVideo, VideoSketcher
from vecsketch.data import synthetic_clip
from vecsketch.long_clip import (
    ChunkResult,
    chunk_folder,
    plan_chunks,
    sketch_long_clip,
    stitch_chunks,
)
from vecsketch.metrics import motion_from_affine, stroke_jitter
from vecsketch.video import ClipReader, load_clip

pytestmark = pytest.mark.filterwarnings("ignore:no CLIP weights")

CHUNK, OVERLAP = 12, 4


@pytest.fixture(scope="module")
def clip():
    return synthetic_clip(frames=30, size=48, seed=1)


def small(**kw) -> SketchConfig:
    base = dict(num_strokes=6, steps=8, warmup_steps=5, frames_per_step=3, progress=False,
                checkpoint_every=3)  # fmt: skip
    base.update(kw)
    return SketchConfig(**base)


class StillAtlas(torch.nn.Module):
    """An atlas of a clip without ground truth: every frame maps to itself (cheap, exact)."""

    def __init__(self, clip):
        super().__init__()
        self.scale = 2.0 / max(clip.height, clip.width)

    def map_foreground(self, xy, t):
        return xy * self.scale - 1.0


def long_sketch(source, cfg=None, **kw):
    kw = dict(dict(chunk_frames=CHUNK, overlap=OVERLAP, atlas=AffineAtlas, progress=False), **kw)
    return sketch_long_clip(source, cfg or small(), **kw)


# -- the plan -----------------------------------------------------------------------------------


@given(st.integers(2, 40), st.integers(1, 12), st.integers(1, 400))
def test_plan_covers_the_clip_with_exact_overlaps(overlap, extra, num_frames):
    chunk = 3 * overlap + extra
    plan = plan_chunks(num_frames, chunk, overlap)
    assert plan[0][0] == 0 and plan[-1][1] == num_frames
    assert all(0 < b - a <= chunk for a, b in plan)
    for (_, b0), (a1, _) in zip(plan[:-1], plan[1:], strict=True):
        assert b0 - a1 == overlap  # exactly the overlap is shared
    stops = [0] + [b for _, b in plan]
    # every chunk reaches at least `overlap` frames past the previous one (its two shared
    # parts never meet), and no fewer chunks of at most `chunk` frames would do
    assert all(b - a >= overlap for a, b in zip(stops[1:-1], stops[2:], strict=True))
    if len(plan) > 1:
        assert overlap + (len(plan) - 1) * (chunk - overlap) < num_frames


def test_plan_by_hand():
    assert plan_chunks(30, 12, 4) == [(0, 10), (6, 17), (13, 23), (19, 30)]
    assert plan_chunks(12, 12, 4) == [(0, 12)]
    assert plan_chunks(150, 50, 8) == [(0, 43), (35, 79), (71, 114), (106, 150)]


@pytest.mark.parametrize("chunk, overlap, match", [
    (12, 12, "overlap must be smaller than chunk_frames"),
    (12, 20, "overlap must be smaller than chunk_frames"),
    (11, 4, "chunk_frames must be at least 3 x overlap"),
    (12, 0, "overlap must be >= 1"),
    (0, 1, "chunk_frames must be >= 1"),
])  # fmt: skip
def test_bad_chunk_settings_are_refused(clip, chunk, overlap, match):
    with pytest.raises(ValueError, match=match):
        plan_chunks(30, chunk, overlap)
    with pytest.raises(ValueError, match=match):
        long_sketch(clip, chunk_frames=chunk, overlap=overlap)


def test_bad_arguments_are_refused(clip, tmp_path):
    with pytest.raises(TypeError, match="overlap must be an int"):
        plan_chunks(30, 12, 4.0)
    with pytest.raises(ValueError, match="stitch must be one of next, previous, blend"):
        long_sketch(clip, stitch="mean")
    with pytest.raises(ValueError, match="frame_wise sketches have no strokes to carry"):
        long_sketch(clip, small(frame_wise=True))
    with pytest.raises(ValueError, match="resume=True needs a checkpoint_dir"):
        long_sketch(clip, resume=True)
    with pytest.raises(ValueError, match="masks, size, crop and max_frames apply to a path"):
        long_sketch(clip, size=24)
    with pytest.raises(ValueError, match="anchor_weight must be a number >= 0"):
        long_sketch(clip, anchor_weight=-1.0)


# -- stitching ----------------------------------------------------------------------------------


def _constant_chunk(k, start, stop, value, n=2):
    L = stop - start
    return ChunkResult(k, start, stop, torch.full((L, n, 4, 2), float(value)),
                       torch.full((L, n), float(value)), torch.full((L, n), 1.0),
                       torch.zeros(n, 4))  # fmt: skip


def test_stitch_modes_against_hand_computed_weights():
    chunks = [_constant_chunk(0, 0, 10, 0.0), _constant_chunk(1, 6, 17, 1.0),
              _constant_chunk(2, 13, 20, 3.0)]  # fmt: skip
    x = np.arange(1, 5) / 5.0
    smooth = x * x * (3 - 2 * x)  # smoothstep at 1/5 .. 4/5
    p, w = stitch_chunks(chunks, mode="blend")
    assert p.shape == (20, 2, 4, 2) and w.shape == (20, 2)
    expect = np.concatenate([np.zeros(6), smooth, np.ones(3), 1 + 2 * smooth, np.full(3, 3.0)])
    np.testing.assert_allclose(p[:, 0, 0, 0].numpy(), expect, rtol=0, atol=1e-6)
    np.testing.assert_allclose(w[:, 1].numpy(), expect, rtol=0, atol=1e-6)
    p, _ = stitch_chunks(chunks, mode="previous")
    assert p[:, 0, 0, 0].tolist() == [0.0] * 10 + [1.0] * 7 + [3.0] * 3
    p, _ = stitch_chunks(chunks, mode="next")
    assert p[:, 0, 0, 0].tolist() == [0.0] * 6 + [1.0] * 7 + [3.0] * 7


def test_stitch_refuses_chunks_that_do_not_chain():
    with pytest.raises(ValueError, match="must start inside chunk 0"):
        stitch_chunks([_constant_chunk(0, 0, 10, 0), _constant_chunk(1, 10, 15, 1)])
    with pytest.raises(ValueError, match="first chunk must start at frame 0"):
        stitch_chunks([_constant_chunk(0, 2, 10, 0)])
    with pytest.raises(ValueError, match="every chunk has the same strokes"):
        stitch_chunks([_constant_chunk(0, 0, 10, 0), _constant_chunk(1, 6, 15, 1, n=3)])


# -- one sketch video, continuous across the seams ----------------------------------------------


def _seam_pairs(plan) -> torch.Tensor:
    """(T-1,) bool: frame pairs (t, t+1) that touch a shared stretch (where the chunks meet)."""
    seam = torch.zeros(plan[-1][1] - 1, dtype=torch.bool)
    for (_, stop), (start, _) in zip(plan[:-1], plan[1:], strict=True):
        seam[start - 1 : stop] = True
    return seam


def test_one_sketch_video_continuous_across_the_seams(clip):
    chunks = []
    video = long_sketch(clip, on_chunk=chunks.append)
    assert isinstance(video, SketchVideo)
    assert video.points.shape == (30, 6, 4, 2) and video.widths.shape == (30, 6)
    assert torch.isfinite(video.points).all() and (video.widths >= 0).all()
    assert [(c.start, c.stop) for c in chunks] == plan_chunks(30, CHUNK, OVERLAP)
    assert video.meta["long_clip"]["chunks"][1]["start"] == 6
    # The shared frames start from the previous chunk's widths before its visibility fade
    # (the next chunk fades them itself: passing the faded ones would fade them twice).
    assert not torch.equal(chunks[0].widths, chunks[0].base_widths)  # the fade is at work here
    for a, b in zip(chunks[:-1], chunks[1:], strict=True):
        assert torch.equal(b.base_widths[:OVERLAP], a.base_widths[-OVERLAP:])
    seam = _seam_pairs(plan_chunks(30, CHUNK, OVERLAP))
    motion = motion_from_affine(clip)

    def jitter(points):  # each pair's point error against the exact motion of the object
        return stroke_jitter(points, motion=motion, masks=None, size=(48, 48)).per_pair

    def continuous(points) -> bool:  # the seams' pairs no worse than 1.5x the others'
        j = jitter(points)
        return bool(
            j[seam].mean() <= 1.5 * j[~seam].mean() and j[seam].max() <= 1.5 * j[~seam].max()
        )

    assert continuous(video.points)
    # The check sees a broken seam: chunks sketched on their own (no anchor) have unrelated
    # strokes with the same indices, and the same stitching jumps far beyond that.
    alone = []
    for k, (a, b) in enumerate(plan_chunks(30, CHUNK, OVERLAP)):
        part = clip.subclip(a, b)
        v = VideoSketcher(small(seed=k)).fit(part, atlas=AffineAtlas(part))
        alone.append(ChunkResult(k, a, b, v.points, v.widths, v.base_widths, v.colors))
    assert not continuous(stitch_chunks(alone, mode="blend")[0])


def test_resume_after_an_interruption_in_chunk_2_is_exact(clip, tmp_path):
    whole = long_sketch(clip, checkpoint_dir=tmp_path / "a")

    class Interrupted(VideoSketcher):
        fits = 0

        def fit(self, clip, atlas=None, **kw):
            Interrupted.fits += 1
            if Interrupted.fits == 2:  # chunk 2, after its 5th step

                def stop(info):
                    if info.step == 4:
                        raise KeyboardInterrupt

                kw["callback"] = stop
            return super().fit(clip, atlas, **kw)

    with pytest.raises(KeyboardInterrupt):
        long_sketch(clip, None, sketcher=Interrupted(small()), checkpoint_dir=tmp_path / "b")
    assert (chunk_folder(tmp_path / "b", 0) / "result.pt").is_file()
    assert not (chunk_folder(tmp_path / "b", 1) / "result.pt").exists()
    assert not chunk_folder(tmp_path / "b", 2).exists()

    class Spy(VideoSketcher):
        fitted: list = []

        def fit(self, clip, atlas=None, **kw):
            first = []
            kw["callback"] = lambda info: first.append(info.step) if not first else None
            out = super().fit(clip, atlas, **kw)
            Spy.fitted.append((len(clip), first[0]))
            return out

    resumed = long_sketch(clip, None, sketcher=Spy(small()), checkpoint_dir=tmp_path / "b",
                          resume=True)  # fmt: skip
    # chunk 1 loaded, not refitted; chunk 2 continued after its 5th step; 3 and 4 fresh
    assert Spy.fitted == [(11, 5), (10, 0), (11, 0)]
    assert torch.equal(resumed.points, whole.points) and torch.equal(resumed.widths, whole.widths)
    # a finished run resumes to its result with nothing refitted
    Spy.fitted = []
    again = long_sketch(clip, None, sketcher=Spy(small()), checkpoint_dir=tmp_path / "b",
                        resume=True)  # fmt: skip
    assert Spy.fitted == [] and torch.equal(again.points, whole.points)


def test_resume_refuses_other_chunking_and_settings(clip, tmp_path):
    long_sketch(clip, small(steps=2), checkpoint_dir=tmp_path)
    with pytest.raises(
        ValueError, match=r"chunks.json: the run was chunked differently \(overlap 4"
    ):
        long_sketch(clip, small(steps=2), overlap=3, checkpoint_dir=tmp_path, resume=True)
    with pytest.raises(ValueError, match=r"result.pt: settings changed \(\['num_strokes'\]\)"):
        long_sketch(clip, small(steps=2, num_strokes=5), checkpoint_dir=tmp_path, resume=True)
    # a fresh run (no resume) clears the earlier chunks: nothing of them can be resumed later
    stale = chunk_folder(tmp_path, 3) / "result.pt"
    assert stale.is_file()

    def stop_after_the_first(chunk):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        long_sketch(clip, small(steps=2), checkpoint_dir=tmp_path, on_chunk=stop_after_the_first)
    assert (chunk_folder(tmp_path, 0) / "result.pt").is_file() and not stale.exists()


# -- reading: never more than a chunk, from a file ----------------------------------------------


def test_frames_are_read_a_chunk_at_a_time_from_disk(clip, tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for t, f in enumerate(clip.frames):
        arr = (f.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        Image.fromarray(arr).save(folder / f"{t:05d}.png")
    reads = []

    class Reader(ClipReader):
        def read(self, start=0, stop=None):
            reads.append((start, stop))
            return super().read(start, stop)

    from_disk = long_sketch(Reader(folder), atlas=StillAtlas)
    # every read is at most a chunk, and reading goes forward: the shared frames are kept
    # from the chunk before, never decoded twice
    assert all(b - a <= CHUNK for a, b in reads)
    assert reads == [(0, 10), (10, 17), (17, 23), (23, 30)]
    in_memory = long_sketch(load_clip(folder), atlas=StillAtlas)
    assert torch.equal(from_disk.points, in_memory.points)


# -- torch.distributed: chunks in turn, each data-parallel; rank 0 alone writes ----------------


def _dist_clip():
    return synthetic_clip(frames=14, size=32, seed=4, dtype=torch.float64)


def _dist_config():
    return small(steps=4, warmup_steps=3, frames_per_step=4, dtype="float64")


def _dist_worker(rank: int, store: str, out: str, ckdir: str) -> None:
    import os

    import vecsketch.long_clip as long_clip
    from spawned import end_process_group
    from vecsketch.distributed import init_process_group

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    torch.set_num_threads(1)
    init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=2)
    try:
        if rank == 1:  # a second writer would race rank 0 for the same files

            def refuse(*args, **kwargs):
                raise AssertionError("rank 1 wrote a file")

            long_clip.save_checkpoint = long_clip.write_text_atomic = refuse
        clip = _dist_clip()
        video = sketch_long_clip(clip, _dist_config(), chunk_frames=6, overlap=2,
                                 atlas=AffineAtlas, checkpoint_dir=ckdir, progress=False)  # fmt: skip
        torch.save({"points": video.points}, f"{out}.{rank}")
    finally:
        end_process_group()


@pytest.mark.slow  # two processes and a process group (the default suite stays under 15 minutes)
def test_two_processes_sketch_the_chunks_as_one(tmp_path):
    args = (str(tmp_path / "store"), str(tmp_path / "run"), str(tmp_path / "ck"))
    run_spawned(_dist_worker, [(r, *args) for r in range(2)])
    two = [torch.load(f"{tmp_path / 'run'}.{r}", weights_only=True)["points"] for r in range(2)]
    clip = _dist_clip()
    one = sketch_long_clip(clip, _dist_config(), chunk_frames=6, overlap=2, atlas=AffineAtlas,
                           process_group=None, progress=False)  # fmt: skip
    assert len(plan_chunks(14, 6, 2)) == 3
    assert torch.equal(two[0], two[1])  # every rank ends with the same strokes
    torch.testing.assert_close(two[0], one.points, rtol=0, atol=1e-9)
    assert all((chunk_folder(tmp_path / "ck", k) / "result.pt").is_file() for k in range(3))

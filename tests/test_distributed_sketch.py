"""Sketching data-parallel over frames with torch.distributed: 2 CPU processes (gloo) end with
exactly the points of 1 process with the same seed and frames per step."""

from __future__ import annotations

import os

import pytest
import torch

from affine_atlas import AffineAtlas
from spawned import end_process_group, run_spawned
from vecsketch import SketchConfig, VideoSketcher
from vecsketch.data import synthetic_clip
from vecsketch.distributed import init_process_group

pytestmark = pytest.mark.filterwarnings("ignore:no CLIP weights")


def _config(**kw) -> SketchConfig:
    base = dict(num_strokes=6, steps=5, warmup_steps=4, frames_per_step=4, progress=False,
                dtype="float64", w_motion=0.05, checkpoint_every=2)  # fmt: skip
    base.update(kw)
    return SketchConfig(**base)


def _clip():
    return synthetic_clip(frames=6, size=40, seed=4, dtype=torch.float64)


class _Stop:
    """A callback that interrupts the run after a given step (as Ctrl-C would)."""

    def __init__(self, at: int | None) -> None:
        self.at = at

    def __call__(self, info) -> None:
        if self.at is not None and info.step == self.at:
            raise KeyboardInterrupt


def _worker(rank: int, world: int, store: str, out: str, ckdir: str | None, stop_at) -> None:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    torch.set_num_threads(1)
    init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=world)
    try:
        clip = _clip()
        sk = VideoSketcher(_config())
        try:
            video = sk.fit(clip, atlas=AffineAtlas(clip), checkpoint_dir=ckdir,
                           resume=ckdir is not None, callback=_Stop(stop_at))  # fmt: skip
        except KeyboardInterrupt:
            return
        torch.save({"points": video.points, "rank": sk.rank, "world": sk.world_size,
                    "history": [h["total"] for h in video.meta["history"]]}, f"{out}.{rank}")  # fmt: skip
    finally:
        end_process_group()


def _spawn(tmp_path, name, stop_at=None, ckdir=None):
    store = tmp_path / f"{name}.store"
    out = tmp_path / name
    ck = None if ckdir is None else str(ckdir)
    run_spawned(_worker, [(r, 2, str(store), str(out), ck, stop_at) for r in range(2)])
    if stop_at is not None:
        return None
    return [torch.load(f"{out}.{r}", weights_only=True) for r in range(2)]


def test_two_processes_equal_one(tmp_path):
    clip = _clip()
    one = VideoSketcher(_config(), process_group=None).fit(clip, atlas=AffineAtlas(clip))
    two = _spawn(tmp_path, "run")
    assert [r["rank"] for r in two] == [0, 1] and two[0]["world"] == 2
    assert torch.equal(two[0]["points"], two[1]["points"])  # every rank took the same steps
    assert torch.allclose(two[0]["points"], one.points, rtol=0, atol=1e-9)
    totals = [h["total"] for h in one.meta["history"]]
    assert two[0]["history"] == pytest.approx(totals, rel=1e-9)


@pytest.mark.slow
def test_two_processes_resume_with_rank_0_checkpoints(tmp_path):
    ck = tmp_path / "ck"
    _spawn(tmp_path, "first", stop_at=2, ckdir=ck)  # both ranks stop after step 2 (of 5)
    from vecsketch.checkpoint import load_checkpoint

    saved = load_checkpoint(ck / "sketch.pt")
    assert saved["done"]["main"] == 3 and saved["world_size"] == 2
    resumed = _spawn(tmp_path, "again", ckdir=ck)
    clip = _clip()
    straight = VideoSketcher(_config(), process_group=None).fit(clip, atlas=AffineAtlas(clip))
    assert torch.allclose(resumed[0]["points"], straight.points, rtol=0, atol=1e-9)

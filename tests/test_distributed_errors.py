"""An exception on one rank ends every rank with that error (two gloo processes): the others
must not wait for ever in the step's agreement."""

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


class _FailOn:
    """A callback that raises on one rank at one step."""

    def __init__(self, rank: int, step: int) -> None:
        self.rank, self.step = rank, step

    def __call__(self, info) -> None:
        import torch.distributed as dist

        if dist.get_rank() == self.rank and info.step == self.step:
            raise ArithmeticError("the user's callback broke")


def _worker(rank: int, world: int, store: str, out: str) -> None:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    torch.set_num_threads(1)
    init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=world)
    try:
        clip = synthetic_clip(frames=4, size=32, seed=4)
        cfg = SketchConfig(num_strokes=3, steps=6, frames_per_step=4, progress=False)
        steps = []

        def callback(info):
            steps.append(info.step)
            _FailOn(1, 2)(info)

        try:
            VideoSketcher(cfg).fit(clip, atlas=AffineAtlas(clip), callback=callback)
            raised = "no exception"
        except Exception as exc:  # what each rank ended with
            raised = f"{type(exc).__name__}: {exc}"
        with open(f"{out}.{rank}", "w") as f:
            f.write(f"{steps}\n{raised}")
    finally:
        end_process_group()


def test_a_failing_callback_on_one_rank_ends_every_rank_with_its_error(tmp_path):
    out = tmp_path / "failed"
    run_spawned(_worker, [(r, 2, str(tmp_path / "store"), str(out)) for r in range(2)],
                timeout=120)  # fmt: skip
    ends = [(out.parent / f"failed.{r}").read_text().splitlines() for r in range(2)]
    assert ends[1] == ["[0, 1, 2]", "ArithmeticError: the user's callback broke"]
    steps0, raised0 = ends[0]
    assert steps0 == "[0, 1, 2]"  # rank 0 stopped after the same step
    assert raised0.startswith("PeerError: the callback after sketch (main) step 3 failed on rank 1")
    assert raised0.endswith("ArithmeticError: the user's callback broke")

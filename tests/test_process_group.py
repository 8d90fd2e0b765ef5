"""vecsketch.distributed.init_process_group: torch's init, after which destroying the group
frees it (its gloo threads end), even once an optimiser has imported torch._dynamo."""

from __future__ import annotations

import sys

import pytest
import torch

from spawned import end_process_group, gloo_threads, run_spawned
from vecsketch.distributed import all_reduce_sum, init_process_group, rank_world

pytestmark = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="thread names are read from /proc"
)


def _worker(store: str, out: str) -> None:
    import torch.distributed as dist

    torch.set_num_threads(1)
    # a fresh process: torch._dynamo is not loaded yet, as in a user's script
    assert "torch._dynamo" not in sys.modules
    init_process_group("gloo", init_method=f"file://{store}", rank=0, world_size=1)
    assert dist.is_initialized() and dist.get_backend() == "gloo"
    assert gloo_threads(), "a gloo group runs threads (else the check below proves nothing)"
    x = torch.ones(3, requires_grad=True)
    opt = torch.optim.Adam([x], lr=0.1)  # the first optimiser imports torch._dynamo
    assert "torch.distributed.nn.functional" in sys.modules
    x.sum().backward()
    all_reduce_sum([x.grad], "default")
    opt.step()
    rank, world = rank_world("default")
    end_process_group()  # raises if a gloo thread is left
    torch.save({"rank": rank, "world": world}, out)


def test_destroying_the_group_frees_it(tmp_path):
    out = tmp_path / "out.pt"
    run_spawned(_worker, [(str(tmp_path / "store"), str(out))])
    assert torch.load(out, weights_only=True) == {"rank": 0, "world": 1}


"""Data-parallel atlas training over torch.distributed (gloo, 2 CPU processes) against one process.

The two-process runs all happen in one spawn (a module fixture: starting a process and importing
torch costs more than the tiny trainings), each job's result saved per rank; the tests read them.
"""

from __future__ import annotations

import time
import types
from datetime import timedelta
from pathlib import Path

import pytest
import torch

from spawned import end_process_group
from vecsketch.atlas import AtlasConfig, fit_atlas
from vecsketch.atlas import losses as L
from vecsketch.checkpoint import load_checkpoint, save_checkpoint
from vecsketch.data import synthetic_clip
from vecsketch.distributed import (
    all_reduce_gradients,
    broadcast_tensors,
    init_process_group,
    rank_world,
    resolve_process_group,
)

WORLD = 2
STEPS = 20
TINY = dict(
    samples=256,
    color_grid_finest=32,
    color_grid_levels=2,
    alpha_grid_finest=16,
    alpha_grid_levels=2,
    mapping_grid_finest=8,
    mapping_grid_levels=2,
    checkpoint_every=5,
)
# float64 run: alpha weights carry a gradient through the flow terms' denominators (NLA's way).
TINY64 = dict(TINY, detach_alpha_weights=False)
HANG_GUARD_S = 300  # a deadlocked collective fails the test instead of hanging the suite


def _clip():
    return synthetic_clip(frames=4, size=24, seed=5)


def _fit(steps, *, cfg=TINY, **kw):
    return fit_atlas(_clip(), AtlasConfig.default(**cfg), steps=steps, progress=False, **kw)


def _save(out: Path, name: str, rank: int, value) -> None:
    save_checkpoint(out / f"{name}_{rank}.pt", {"value": value})


def _load(out: Path, name: str, rank: int):
    return load_checkpoint(out / f"{name}_{rank}.pt")["value"]


def _expect(exc_type, fn) -> str:
    try:
        fn()
    except exc_type as exc:
        return f"{type(exc).__name__}: {exc}"
    return "no exception"


def _worker(rank: int, init_file: str, out_dir: str) -> None:
    """One of the WORLD processes: every job of the module, results in out_dir."""
    torch.set_num_threads(1)
    init_process_group(
        "gloo",
        init_method=f"file://{init_file}",
        rank=rank,
        world_size=WORLD,
        timeout=timedelta(seconds=60),
    )
    try:
        _jobs(rank, Path(out_dir))  # its groups and atlases are freed when it returns
    finally:
        end_process_group()


def _jobs(rank: int, out: Path) -> None:
    import torch.distributed as dist

    # float32, the default group found by "auto"
    _save(out, "f32", rank, _fit(STEPS).state_dict())
    # float64 in an explicitly created group (the same two ranks)
    pair = dist.new_group([0, 1])
    atlas = _fit(STEPS, cfg=TINY64, dtype=torch.float64, process_group=pair)
    _save(out, "f64", rank, atlas.state_dict())
    # 10 steps with checkpoints, then a restart resuming to 20
    ck = out / "ck_a"
    _fit(10, checkpoint_dir=ck)
    resumed = _fit(STEPS, checkpoint_dir=ck, resume=True)
    _save(out, "resumed", rank, resumed.state_dict())
    # a stop requested on rank 1 alone stops both ranks after the same step
    seen = []

    def stop_on_rank1(step, logs, atlas):
        seen.append(step)
        if rank == 1 and step == 7:
            raise KeyboardInterrupt

    ck_b = out / "ck_b"
    msg = _expect(
        KeyboardInterrupt, lambda: _fit(STEPS, checkpoint_dir=ck_b, callback=stop_on_rank1)
    )
    step_saved = load_checkpoint(ck_b / "atlas_train.pt")["step"]  # as every rank reads it
    _save(out, "stopped", rank, {"steps": seen, "raised": msg, "saved": step_saved})
    _save(out, "stop_resumed", rank, _fit(STEPS, checkpoint_dir=ck_b, resume=True).state_dict())
    # a checkpoint of a one-process run (written by the test) is refused
    msg = _expect(ValueError, lambda: _fit(STEPS, checkpoint_dir=out / "ck_single", resume=True))
    _save(out, "refused", rank, msg)

    # a failing callback on rank 1: rank 1 raises it, rank 0 a RuntimeError, nobody hangs
    def fail_on_rank1(step, logs, atlas):
        if rank == 1 and step == 3:
            raise ArithmeticError("callback failed")

    msg = _expect(Exception, lambda: _fit(STEPS, callback=fail_on_rank1))
    _save(out, "callback_failed", rank, msg)
    # different settings on the two ranks are refused on both, before any training
    cfg = dict(TINY, seed=rank)
    _save(out, "mismatch", rank, _expect(ValueError, lambda: _fit(STEPS, cfg=cfg)))
    # rank 1's clock runs a million times fast: rank 0's clock decides for both
    import vecsketch.atlas.train as train_module

    real_time = train_module.time
    if rank == 1:
        fast = types.SimpleNamespace(perf_counter=lambda: 1e6 * real_time.perf_counter())
        train_module.time = fast
    try:
        atlas = _fit(6, max_seconds=3600.0)
    finally:
        train_module.time = real_time
    _save(out, "clock", rank, atlas.state_dict())
    _save(out, "clock_info", rank, [atlas.info["stopped_by"], atlas.info["steps"]])


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    import torch.multiprocessing as mp

    out = tmp_path_factory.mktemp("dist")
    with pytest.MonkeyPatch.context() as mpatch:
        # one flow cache for the parent and the children, inside the test's folder
        mpatch.setenv("VECSKETCH_CACHE", str(out / "cache"))
        # the one-process references (and a one-process checkpoint the 2 ranks must refuse)
        single = {
            "f32": _fit(STEPS).state_dict(),
            "f64": _fit(STEPS, cfg=TINY64, dtype=torch.float64).state_dict(),
        }
        _fit(5, checkpoint_dir=out / "ck_single")
        # a restart in one process: 10 steps, then resumed to 20 (the learning-rate schedule
        # follows the step budget, so this is not the straight 20-step run)
        _fit(10, checkpoint_dir=out / "ck_single_restart")
        single["resumed"] = _fit(
            STEPS, checkpoint_dir=out / "ck_single_restart", resume=True
        ).state_dict()
        ctx = mp.start_processes(
            _worker,
            args=(str(out / "init"), str(out)),
            nprocs=WORLD,
            join=False,
            start_method="spawn",
        )
        deadline = time.monotonic() + HANG_GUARD_S
        # join raises as soon as a child fails (and ends the others): no hang on a failure.
        while not ctx.join(timeout=1.0):
            if time.monotonic() > deadline:
                for p in ctx.processes:
                    p.kill()
                pytest.fail(f"the {WORLD} training processes did not finish in {HANG_GUARD_S} s")
        yield out, single


def _assert_close(a: dict, b: dict, rtol: float, atol: float) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.allclose(a[k], b[k], rtol=rtol, atol=atol), (k, (a[k] - b[k]).abs().max())


def _assert_equal_on_ranks(out: Path, name: str) -> dict:
    first = _load(out, name, 0)
    for r in range(1, WORLD):
        other = _load(out, name, r)
        # identical gradients on every rank: the parameters stay bit-identical
        assert all(torch.equal(first[k], other[k]) for k in first), (name, r)
    return first


def test_two_processes_equal_one_process_float32(runs):
    out, single = runs
    two = _assert_equal_on_ranks(out, "f32")
    _assert_close(two, single["f32"], rtol=1e-4, atol=1e-5)


def test_two_processes_equal_one_process_float64(runs):
    out, single = runs
    two = _assert_equal_on_ranks(out, "f64")
    _assert_close(two, single["f64"], rtol=1e-9, atol=1e-11)


def test_a_restart_with_two_processes_matches_one_process(runs):
    out, single = runs
    resumed = _assert_equal_on_ranks(out, "resumed")
    _assert_close(resumed, single["resumed"], rtol=1e-4, atol=1e-5)
    ckpt = load_checkpoint(out / "ck_a" / "atlas_train.pt")
    assert ckpt["world_size"] == WORLD and ckpt["step"] == STEPS


def test_a_stop_on_one_rank_stops_all_at_the_same_step(runs):
    out, _ = runs
    for r in range(WORLD):
        stopped = _load(out, "stopped", r)
        assert stopped["steps"] == list(range(1, 8)), r  # both ranks ended after step 7
        assert stopped["raised"] != "no exception", r  # KeyboardInterrupt on both ranks
        assert stopped["saved"] == 7, r  # rank 0 wrote the stopped step before anyone left
    resumed = _assert_equal_on_ranks(out, "stop_resumed")
    _assert_close(resumed, _load(out, "f32", 0), rtol=0, atol=1e-6)


def test_resume_refuses_another_number_of_processes(runs):
    out, _ = runs
    for r in range(WORLD):
        msg = _load(out, "refused", r)
        assert msg.startswith("ValueError") and "1 process(es)" in msg and "has 2" in msg, msg
    # and the other way round: one process cannot resume the two-process checkpoint
    with pytest.raises(ValueError, match="2 process"):
        _fit(STEPS + 5, checkpoint_dir=out / "ck_a", resume=True)


def test_a_failing_callback_fails_every_rank(runs):
    out, _ = runs
    assert _load(out, "callback_failed", 1) == "ArithmeticError: callback failed"
    # the other rank ends with that error, quoted (a PeerError is a RuntimeError)
    assert _load(out, "callback_failed", 0) == (
        "PeerError: the callback after atlas step 3 failed on rank 1: "
        "ArithmeticError: callback failed"
    )


def test_different_settings_on_the_ranks_are_refused(runs):
    out, _ = runs
    for r in range(WORLD):
        msg = _load(out, "mismatch", r)
        assert msg.startswith("ValueError") and "different ['config']" in msg, msg


def test_rank_zeros_clock_decides_the_time_budget(runs):
    out, _ = runs
    for r in range(WORLD):
        assert _load(out, "clock_info", r) == ["steps", 6], r
    _assert_equal_on_ranks(out, "clock")  # same steps and same learning rates on both


# ----------------------------------------------------------------------------- one process


def _shares(x: torch.Tensor, k: int) -> list[torch.Tensor]:
    n = x.shape[0]
    return [x[r * n // k : (r + 1) * n // k] for r in range(k)]


@pytest.mark.parametrize("k", [2, 3, 7])
def test_loss_shares_sum_to_the_whole_loss_and_gradient(k):
    """Every term split over k 'processes' (sum of shares, the weighted means through
    ratio_share) has the value and the gradient of the term on all samples."""
    g = torch.Generator().manual_seed(k)
    n = 40
    uv_p = torch.randn(n, 2, generator=g, dtype=torch.float64, requires_grad=True)
    uv_q = torch.randn(n, 2, generator=g, dtype=torch.float64)
    # weights with a gradient (NLA's alpha weights), partly masked
    logit = torch.randn(n, generator=g, dtype=torch.float64, requires_grad=True)
    valid = (torch.rand(n, generator=g, dtype=torch.float64) > 0.3).double()
    jac = torch.randn(n, 2, 2, generator=g, dtype=torch.float64, requires_grad=True)

    def whole():
        w = valid * torch.sigmoid(logit)
        return L.flow_loss(uv_p, uv_q, w, 0.1) + L.rigidity_loss(jac) + L.rgb_loss(uv_p, uv_q)

    def split():
        w = valid * torch.sigmoid(logit)
        sums = [L.flow_loss_sums(a, b, c, 0.1) for a, b, c in
                zip(_shares(uv_p, k), _shares(uv_q, k), _shares(w, k), strict=True)]  # fmt: skip
        num_t = sum(s[0].detach() for s in sums)
        den_t = sum(s[1].detach() for s in sums)
        total = sum(L.ratio_share(num, den, num_t, den_t) for num, den in sums)
        total = total + sum(L.rigidity_loss(j, count=n) for j in _shares(jac, k))
        return total + sum(L.rgb_loss(a, b, count=n) for a, b in
                           zip(_shares(uv_p, k), _shares(uv_q, k), strict=True))  # fmt: skip

    params = (uv_p, logit, jac)
    ref, got = whole(), split()
    assert torch.allclose(got, ref, rtol=1e-12, atol=1e-12)
    g_ref = torch.autograd.grad(ref, params)
    g_got = torch.autograd.grad(got, params)
    for a, b in zip(g_ref, g_got, strict=True):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-12)


def test_ratio_share_where_the_weights_sum_below_one():
    """max(sum w, 1) clamps: the denominator is then the constant 1 (no gradient through it)."""
    w = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64, requires_grad=True)
    d = torch.tensor([1.0, 2.0, 4.0], dtype=torch.float64)
    ref = (w * d).sum() / w.sum().clamp_min(1.0)
    shares = [((w[:1] * d[:1]).sum(), w[:1].sum()), ((w[1:] * d[1:]).sum(), w[1:].sum())]
    num_t = sum(s[0].detach() for s in shares)
    den_t = sum(s[1].detach() for s in shares)
    got = sum(L.ratio_share(a, b, num_t, den_t) for a, b in shares)
    assert got.item() == pytest.approx(ref.item(), rel=1e-12)
    (g_ref,) = torch.autograd.grad(ref, w)
    (g_got,) = torch.autograd.grad(got, w)
    assert torch.allclose(g_got, d) and torch.allclose(g_ref, g_got)


def test_one_process_without_torch_distributed():
    assert resolve_process_group("auto") is None and resolve_process_group(None) is None
    assert rank_world(None) == (0, 1) and rank_world("auto") == (0, 1)
    x = torch.ones(3, requires_grad=True)
    x.grad = torch.full((3,), 2.0)
    all_reduce_gradients([x], None)  # nothing to reduce
    broadcast_tensors([x.grad], None)
    assert torch.equal(x.grad, torch.full((3,), 2.0))


def test_process_group_errors():
    with pytest.raises(ValueError, match="process_group.*'world'"):
        resolve_process_group("world")
    with pytest.raises(TypeError, match="process_group.*int"):
        resolve_process_group(3)
    with pytest.raises(ValueError, match="init_process_group"):
        resolve_process_group("default")
    with pytest.raises(ValueError, match="process_group"):
        fit_atlas(
            _clip(), AtlasConfig.default(**TINY), steps=1, progress=False, process_group="all"
        )


def test_torchrun_variables_alone_do_not_make_a_group(monkeypatch, tmp_path):
    """Without an initialised group, "auto" is one process (no launcher needed), whatever the
    environment says: it trains and writes its checkpoint as rank 0 of 1."""
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    atlas = _fit(2, checkpoint_dir=tmp_path)
    assert atlas.info["steps"] == 2
    assert load_checkpoint(tmp_path / "atlas_train.pt")["world_size"] == 1

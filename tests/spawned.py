"""Test workers in fresh ``spawn`` processes: a worker that hangs or fails fails the test (with
its exit codes), never hangs the suite."""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Sequence
from typing import Any

import pytest


def run_spawned(target: Callable[..., Any], args_per_process: Sequence[Sequence[Any]], *,
                timeout: float = 240.0, context: Any = None) -> None:  # fmt: skip
    """Run ``target(*args)`` in one spawned process per ``args`` and wait for all of them.

    ``context``: the multiprocessing context that also made any Barrier/Queue in ``args``
    (default: a fresh ``spawn`` one). A process still running ``timeout`` seconds after its
    turn to be joined is killed and fails the test; so does any non-zero exit code.
    """
    ctx = context if context is not None else multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=target, args=tuple(args)) for args in args_per_process]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=timeout)
    hung = [i for i, p in enumerate(procs) if p.is_alive()]
    for i in hung:
        procs[i].kill()
    if hung:
        pytest.fail(f"spawned worker(s) {hung} hung for more than {timeout} s")
    codes = [p.exitcode for p in procs]
    assert codes == [0] * len(procs), f"workers exited with {codes}"


def gloo_threads() -> list[str]:
    """The names of this process's threads that belong to a gloo process group (its work loops
    and its socket loop): none are left once every group is destroyed *and freed*. Linux names
    threads in /proc; elsewhere this cannot tell and returns []."""
    import os

    tasks = "/proc/self/task"
    if not os.path.isdir(tasks):
        return []
    names = []
    for tid in os.listdir(tasks):
        try:
            with open(f"{tasks}/{tid}/comm") as f:
                names.append(f.read().strip())
        except OSError:  # the thread ended meanwhile
            continue
    return sorted(n for n in names if "gloo" in n)


def end_process_group() -> None:
    """Destroy the default group and check that it is gone: a group still referenced after
    destroy_process_group keeps its gloo threads into the interpreter's shutdown, which can
    abort the process (see vecsketch.distributed.init_process_group)."""
    import torch.distributed as dist

    dist.destroy_process_group()
    left = gloo_threads()
    assert not left, f"gloo threads still running after destroy_process_group: {left}"

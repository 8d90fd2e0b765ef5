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

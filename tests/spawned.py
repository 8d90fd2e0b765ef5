"""Test workers in fresh processes: a worker that hangs or fails fails the test (with its exit
codes), never hangs the suite. ``spawn`` workers (:func:`run_spawned`), and fresh command-line
processes: their environment (:func:`fresh_env`) and a SIGTERM sent at a chosen moment
(:func:`sigterm_when`)."""

from __future__ import annotations

import multiprocessing
import os
import signal
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import pytest

#: Variables a fresh process must not inherit from the test run: CLIP weights (the runs must be
#: the weightless ones the tests expect), debugging switches, and torchrun's rank variables (a
#: one-process run inside a torchrun test would think it is one of several).
INHERITED_NOT = ("VECSKETCH_CLIP_WEIGHTS", "VECSKETCH_DEBUG", "WORLD_SIZE", "RANK")

SRC = Path(__file__).resolve().parents[1] / "src"


def fresh_env(tmp: Path, *, backend: str = "torch") -> dict[str, str]:
    """The environment of a fresh vecsketch process: this checkout's source first on the path,
    its own home and flow cache under ``tmp``, the OpenMP wait policy of the tests, and the
    rasterizer ``backend`` (the tensor path needs no compiling in a fresh process)."""
    env = {k: v for k, v in os.environ.items() if k not in INHERITED_NOT}
    env.update(HOME=str(tmp / "home"), VECSKETCH_CACHE=str(tmp / "cache"),
               PYTHONPATH=os.pathsep.join([str(SRC), env.get("PYTHONPATH", "")]),
               OMP_WAIT_POLICY="PASSIVE", VECSKETCH_RASTER_BACKEND=backend)  # fmt: skip
    return env


def sigterm_when(
    command: Sequence[str], env: dict[str, str], ready: Path, *, timeout: float = 120.0
) -> tuple[int, str]:
    """Start ``command``, send it SIGTERM as soon as the file ``ready`` exists, and wait.

    Returns ``(exit status, stderr)``. Fails the test if the process ended before ``ready``
    appeared (the signal would have tested nothing); a process still running ``timeout`` seconds
    after the signal is killed and fails the test.
    """
    proc = subprocess.Popen(list(command), env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        while not ready.exists() and proc.poll() is None:
            time.sleep(0.01)
        assert proc.poll() is None, proc.communicate()[1]
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, err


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

"""``PhaseRunner``: the one loop of the library's long jobs (atlas training, sketch optimisation).

A phase is ``total`` numbered steps. The runner owns what every phase needs and no phase
should write again::

    runner = PhaseRunner(total, first=done, desc="atlas", checkpoint_every=50, save=save)
    runner.run(step, callback=callback)      # step(i) -> logs; callback(i, logs)

- resume: it starts at ``first`` (the finished steps of an earlier run);
- a progress bar (tqdm) on the lead process, with the step's logs as its postfix;
- ``save("checkpoint")`` every ``checkpoint_every`` finished steps;
- Ctrl-C or SIGTERM (:class:`~vecsketch.interrupt.InterruptFlag`): the step in progress
  finishes, ``save("interrupted")`` records it and ``KeyboardInterrupt`` is raised;
- a time budget (``max_seconds``) that callbacks and checkpoints do not count against;
- distributed (a ``torch.distributed`` process group): after every step the processes agree,
  in one collective, on rank 0's clock, on whether any of them was asked to stop and on whether
  any callback failed. They all stop after the same step, and an exception on one rank ends
  every rank with that error (the others raise a :class:`PeerError` that quotes it), so none
  is left waiting in a collective the failed one never joins.

The maths of a step is the caller's: the runner never touches tensors it is not given.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Mapping
from typing import Any

import torch

from vecsketch._checks import require_positive_int
from vecsketch.interrupt import InterruptFlag

__all__ = ["PhaseRunner", "PeerError", "cosine_lr", "raise_on_every_rank"]

Logs = Mapping[str, float] | None


class PeerError(RuntimeError):
    """Raised on every process of a distributed run when another process failed; the message
    names that rank and quotes its exception."""


def cosine_lr(step: int, total: int, final: float) -> float:
    """The learning-rate factor at ``step`` of ``total``: cosine decay from 1 to ``final``.

    ``f(s) = final + (1 - final) (1 + cos(pi s / (total - 1))) / 2``, so f(0) = 1 and
    f(total - 1) = final.

    Example:
        >>> from vecsketch.phases import cosine_lr
        >>> cosine_lr(0, 11, 0.1), round(cosine_lr(5, 11, 0.1), 6), cosine_lr(10, 11, 0.1)
        (1.0, 0.55, 0.1)
    """
    return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * step / max(total - 1, 1)))


def raise_on_every_rank(error: BaseException | None, group: Any, device: Any, what: str) -> None:
    """Raise ``error`` here and a :class:`PeerError` on every other process of ``group`` that
    had none (call it on every process at the same point). ``group`` None: just raise ``error``.

    Example:
        >>> from vecsketch.phases import raise_on_every_rank
        >>> raise_on_every_rank(None, None, "cpu", "writing")     # nothing failed: returns
    """
    if group is not None:
        failed, message = _agree_on_failure(group, torch.device(device), error)
        if error is None and failed is not None:
            raise PeerError(f"{what} failed on rank {failed}: {message}")
    if error is not None:
        try:
            raise error
        finally:
            # no reference from this frame to the exception (whose traceback holds the
            # frame): the cycle would keep the process group alive until a gc
            error = None


def _agree_on_failure(group: Any, device: torch.device, error: BaseException | None):
    """The lowest failed rank and its error as text, or (None, None): two collectives."""
    import torch.distributed as dist

    flags = torch.zeros(dist.get_world_size(group), dtype=torch.float64, device=device)
    flags[dist.get_rank(group)] = float(error is not None)
    dist.all_reduce(flags, op=dist.ReduceOp.SUM, group=group)
    failed = [r for r, f in enumerate(flags.tolist()) if f > 0]
    if not failed:
        return None, None
    texts: list[Any] = [None] * len(flags)
    mine = None if error is None else f"{type(error).__name__}: {error}"
    dist.all_gather_object(texts, mine, group=group)
    return failed[0], texts[failed[0]]


class PhaseRunner:
    """Steps ``first .. total - 1`` of one phase (see the module docstring).

    Args:
        total: the phase's number of steps (a resumed run may raise it).
        first: steps already finished (0 for a fresh run).
        desc: the progress bar's label.
        progress: show a bar (only where ``lead`` is True).
        lead: this process shows progress (rank 0 of a distributed run).
        leave: keep the finished bar on screen.
        checkpoint_every: call ``save("checkpoint")`` after every this many finished steps
            (counted from 0, not from ``first``); None: never.
        save: ``save(reason)`` with reason "checkpoint" or "interrupted" (the caller saves at
            the end itself). Called on every process; writing is the caller's business (after
            an interruption, :attr:`agreed` says whether the processes stopped together).
        process_group: a ``torch.distributed`` group, or None (this process alone).
        device: where the agreement's small tensors live (the group's backend device).
        max_seconds: stop before a step once ``elapsed`` reaches it (None: no time budget).
        elapsed: seconds already spent (an earlier run's), counted towards ``max_seconds``.
        postfix_every: refresh the bar's postfix every this many steps.
        postfix: what the bar shows of a step's logs (default: every value, 4 digits).

    After :meth:`run`, ``done`` is the number of finished steps, ``elapsed`` the seconds spent
    in steps (rank 0's, distributed) and ``reason`` why it ended ("steps" or "max_seconds").

    Example:
        >>> from vecsketch.phases import PhaseRunner
        >>> seen = []
        >>> runner = PhaseRunner(5, first=2, progress=False, checkpoint_every=2, save=seen.append)
        >>> runner.run(lambda i: {"loss": float(i)})
        'steps'
        >>> runner.done, seen                    # a checkpoint after steps 2 and 4 were done
        (5, ['checkpoint'])
    """

    def __init__(
        self,
        total: int,
        *,
        first: int = 0,
        desc: str = "steps",
        progress: bool = True,
        lead: bool = True,
        leave: bool = True,
        checkpoint_every: int | None = None,
        save: Callable[[str], None] | None = None,
        process_group: Any = None,
        device: torch.device | str = "cpu",
        max_seconds: float | None = None,
        elapsed: float = 0.0,
        postfix_every: int = 1,
        postfix: Callable[[Mapping[str, float]], Mapping[str, Any]] | None = None,
    ) -> None:
        self.total = require_positive_int("total", total, minimum=0)
        self.done = require_positive_int("first", first, minimum=0)
        if checkpoint_every is not None:
            require_positive_int("checkpoint_every", checkpoint_every)
        self.checkpoint_every = checkpoint_every
        self.desc, self.leave = desc, leave
        self.progress = bool(progress) and bool(lead)
        self.save = save
        self.group = process_group
        self.device = torch.device(device)
        self.max_seconds = max_seconds
        self.elapsed = float(elapsed)
        self.postfix_every = require_positive_int("postfix_every", postfix_every)
        self.postfix = postfix
        self.reason: str | None = None
        #: True when the processes stopped together (an agreed Ctrl-C/SIGTERM or callback stop).
        self.agreed = False
        self._bar = None
        self._clock: tuple[float, float] | None = None  # (seconds before, start of counting)

    @property
    def world_size(self) -> int:
        if self.group is None:
            return 1
        import torch.distributed as dist

        return dist.get_world_size(self.group)

    def clock(self) -> float:
        """Seconds spent in steps so far (``elapsed`` as it will be after the current step)."""
        if self._clock is None:
            return self.elapsed
        base, start = self._clock
        return base + (time.perf_counter() - start)

    def write(self, text: str) -> None:
        """A line of news between the bar's updates (shown only where the bar is)."""
        if self._bar is not None:
            self._bar.write(text)

    def run(
        self,
        step: Callable[[int], Logs],
        *,
        callback: Callable[[int, Logs], None] | None = None,
        flag: InterruptFlag | None = None,
    ) -> str:
        """Run the remaining steps: ``step(i)`` (0-based) returns the step's logs (floats, or
        None), then ``callback(i, logs)``; returns ``reason``. ``flag``: an entered
        :class:`~vecsketch.interrupt.InterruptFlag` to watch (several phases of one job share
        one, so that a signal between them is not lost); default: one of its own."""
        if self.done >= self.total:
            self.reason = "steps"
            return self.reason
        if self.progress:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=self.total, initial=self.done, desc=self.desc, unit="step",
                             leave=self.leave, dynamic_ncols=True)  # fmt: skip
        world = self.world_size
        self.agreed = False
        reason = "steps"
        try:
            with contextlib.nullcontext(flag) if flag is not None else InterruptFlag() as flag:
                t_start = time.perf_counter()
                base = self.elapsed
                self._clock = (base, t_start)
                while self.done < self.total:
                    if self.max_seconds is not None and self.elapsed >= self.max_seconds:
                        reason = "max_seconds"
                        break
                    i = self.done
                    logs = step(i)
                    self.done = i + 1
                    self.elapsed = base + (time.perf_counter() - t_start)
                    self._show(i, logs)
                    # Callbacks and checkpoints do not count towards the time budget.
                    t_pause = time.perf_counter()
                    stop = self._after_step(i, logs, callback, flag, world)
                    if self.save is not None and self.checkpoint_every is not None and (
                        self.done % self.checkpoint_every == 0
                    ):
                        self.save("checkpoint")
                    t_start += time.perf_counter() - t_pause
                    self._clock = (base, t_start)
                    if stop:
                        # Distributed, only the agreed flag counts: a signal that arrives after
                        # the exchange is seen by the next step's.
                        self.agreed = True
                        raise KeyboardInterrupt
        except KeyboardInterrupt:
            # An agreed stop leaves every process at the same point; a second signal may have
            # hit one of them inside a collective (``agreed`` is then False: save tells).
            self._clock = None
            self._close()
            if self.save is not None:
                self.save("interrupted")
            raise
        except BaseException:
            self._clock = None
            self._close()
            raise
        self._clock = None
        self._close()
        self.reason = reason
        return reason

    # ------------------------------------------------------------------------------ internals

    def _show(self, i: int, logs: Logs) -> None:
        if self._bar is None:
            return
        self._bar.update(1)
        if logs and (i + 1) % self.postfix_every == 0:
            shown = self.postfix(logs) if self.postfix else {k: f"{v:.4g}" for k, v in logs.items()}
            self._bar.set_postfix(shown)

    def _after_step(self, i, logs, callback, flag: InterruptFlag, world: int) -> bool:
        """Run the callback; distributed, agree on the clock, a stop and a failure."""
        if world == 1:
            if callback is not None:
                callback(i, logs)
            return flag.hit
        stop, failed = False, None
        if callback is not None:
            try:
                callback(i, logs)
            except KeyboardInterrupt:
                stop = True
            except Exception as exc:  # raised on every process below
                failed = exc
        import torch.distributed as dist

        rank = dist.get_rank(self.group)
        v = torch.tensor([self.elapsed if rank == 0 else 0.0, float(stop or flag.hit),
                          float(failed is not None)], dtype=torch.float64, device=self.device)  # fmt: skip
        dist.all_reduce(v, op=dist.ReduceOp.SUM, group=self.group)
        elapsed, any_stop, any_failed = v.tolist()
        self.elapsed = elapsed
        if any_failed > 0:
            try:
                raise_on_every_rank(failed, self.group, self.device,
                                    f"the callback after {self.desc} step {self.done}")
            finally:
                failed = None  # see raise_on_every_rank
        return any_stop > 0

    def _close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

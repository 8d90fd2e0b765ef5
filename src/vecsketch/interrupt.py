"""Graceful stops for long jobs: Ctrl-C (SIGINT) and SIGTERM end the job after a finished step.

Atlas training and sketch optimisation check :attr:`InterruptFlag.hit` after every step; when it
is set they save a checkpoint of that finished step and raise ``KeyboardInterrupt``, so a resumed
run continues exactly where the stopped one ended. SIGTERM (what ``kill``, Slurm and container
runtimes send before SIGKILL) is treated like Ctrl-C. A second signal stops at once (the last
checkpoint written still stands).
"""

from __future__ import annotations

import signal
import threading
from types import FrameType

__all__ = ["InterruptFlag", "STOP_SIGNALS"]

#: The signals that request a graceful stop.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class InterruptFlag:
    """``with InterruptFlag() as flag: ... if flag.hit: save(); raise KeyboardInterrupt``.

    Handlers are installed only in the main thread (Python delivers signals there) and the
    previous handlers are restored on exit; in other threads the flag never sets and signals
    behave as before. ``signum`` records which signal arrived.
    """

    def __init__(self) -> None:
        self.hit = False
        self.signum: int | None = None
        self._old: dict[int, object] = {}

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        if self.hit:  # a second request: stop at once
            raise KeyboardInterrupt
        self.hit = True
        self.signum = signum

    def __enter__(self) -> InterruptFlag:
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                try:
                    self._old[sig] = signal.signal(sig, self._handler)
                except (ValueError, OSError):  # not settable here (e.g. embedded interpreters)
                    pass
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)  # type: ignore[arg-type]
        self._old.clear()

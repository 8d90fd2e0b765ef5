"""Atomic file writes: the one way vecsketch writes a file.

Every file is written under a temporary name in the target's folder, flushed to disk (fsync) and
renamed into place, so an interruption (Ctrl-C, ``kill -9``, a full disk) never leaves a
zero-byte or shortened file under the final name: a reader sees the old file or the complete new
one. The temporary file is removed when the write fails. A killed process cannot remove its own
temporary file; :func:`clean_stale_temporaries` removes such leftovers, and the commands call it
on their output folders before writing.

    with atomic_target("out/frame.png") as tmp:      # any writer that takes a path
        cv2.imwrite(str(tmp), image)
    write_text_atomic("out/page.html", html)
    write_bytes_atomic("out/data.bin", payload)

A full disk is raised as :class:`DiskFullError` (an ``OSError``, ENOSPC) naming the folder,
whichever writer met it. :func:`on_written` lets a caller see every file written so
(``vecsketch.outputs`` keeps the output manifest with it).
"""

from __future__ import annotations

import contextlib
import contextvars
import os
import re
from collections.abc import Callable, Iterator
from pathlib import Path

from vecsketch._file_errors import DiskFullError, failed_for_space, space_left

__all__ = [
    "TEMP_MARKER",
    "DiskFullError",
    "atomic_target",
    "write_text_atomic",
    "write_bytes_atomic",
    "clean_stale_temporaries",
    "on_written",
]

#: Part of every temporary name: ``.{stem}.vstmp{pid}{suffix}`` (the suffix stays last because
#: some writers, OpenCV and Pillow among them, choose the format from it).
TEMP_MARKER = ".vstmp"

# The callback of the innermost on_written block (a context variable: each thread or task has its
# own, so a recorder never sees another run's files).
_on_written: contextvars.ContextVar[Callable[[Path, Path], None] | None] = contextvars.ContextVar(
    "vecsketch_atomic_on_written", default=None
)


def _temporary_name(path: Path) -> Path:
    return path.with_name(f".{path.stem}{TEMP_MARKER}{os.getpid()}{path.suffix}")


def _fsync_file(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def _fsync_dir(folder: Path) -> None:
    # The rename itself is made durable by syncing the folder (not possible on every platform).
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_target(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path to write to; on success it replaces ``path``.

    The parent folders are created. The temporary file lies in ``path``'s folder (a rename is
    atomic only within one file system) and keeps ``path``'s suffix. After the block it is
    fsynced and renamed over ``path``; on an exception it is removed and ``path`` is untouched.
    A block that writes nothing to the temporary path raises ``FileNotFoundError``; a full
    disk, met by the block's writer or by the fsync, raises :class:`DiskFullError`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary_name(path)
    try:
        try:
            yield tmp
            if not tmp.is_file():
                raise FileNotFoundError(f"nothing was written for {path} (expected {tmp.name})")
            if space_left(path.parent) == 0:
                # OpenCV's video writer drops what does not fit without a word: a file that
                # reached the last free byte may be shortened, and is never put in place.
                raise DiskFullError(path.parent, path)
            _fsync_file(tmp)
            _notify(path, tmp)
            os.replace(tmp, path)
            _fsync_dir(path.parent)
        except DiskFullError:
            raise
        except Exception as exc:
            if failed_for_space(exc, path.parent):
                raise DiskFullError(path.parent, path) from exc
            raise
    finally:
        if tmp.exists():
            tmp.unlink()


def _notify(path: Path, tmp: Path) -> None:
    callback = _on_written.get()
    if callback is not None:
        callback(path, tmp)


@contextlib.contextmanager
def on_written(callback: Callable[[Path, Path], None]) -> Iterator[None]:
    """While the block runs, call ``callback(path, content)`` for every file written atomically.

    ``content`` is the complete temporary file that is about to be renamed over ``path``: the
    call comes just before the rename, so what the callback records about it (its checksum, say)
    is in place before the file is; a callback that raises abandons the write (``path`` is left
    as it was). Blocks nest: the outer blocks' callbacks are called too, outermost first.
    """
    outer = _on_written.get()

    def both(path: Path, content: Path) -> None:
        if outer is not None:
            outer(path, content)
        callback(path, content)

    token = _on_written.set(both)
    try:
        yield
    finally:
        _on_written.reset(token)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    path = Path(path)
    with atomic_target(path) as tmp:
        tmp.write_bytes(data)
    return path


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    return write_bytes_atomic(path, text.encode("utf-8"))


def clean_stale_temporaries(folder: str | os.PathLike, *, recursive: bool = True) -> list[Path]:
    """Remove temporary files that killed writers left in ``folder``; returns what was removed.

    Only names made by :func:`atomic_target` whose writing process no longer runs are removed,
    so a concurrent writer's file is left alone.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    pattern = f".*{TEMP_MARKER}*"
    for p in folder.rglob(pattern) if recursive else folder.glob(pattern):
        # ".{stem}.vstmp{pid}{suffix}": the writer's pid is the digits right after the marker
        # (a target without a suffix ends in them).
        digits = re.match(r"\d*", p.name.rsplit(TEMP_MARKER, 1)[1]).group()  # type: ignore[union-attr]  # r"\d*" matches any string
        if not digits or not p.is_file():
            continue
        if _process_alive(int(digits)):  # our own or a concurrent writer's
            continue
        try:
            p.unlink()
            removed.append(p)
        except OSError:
            pass
    return removed


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return True

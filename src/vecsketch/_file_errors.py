"""Saying in one line what is wrong with a file that could not be read, or written.

Readers (checkpoints, CLIP weights, sketch videos) catch the exceptions a bad file produces and
raise a ``ValueError`` built from these phrases: what the file looks like (empty, an HTML page
from a failed download, text) and the reader's own complaint, cleaned of advice to load unsafely
(torch suggests ``weights_only=False`` or allowlisting globals; vecsketch never does either).

Writers (every one goes through :mod:`vecsketch.atomic`) turn a full disk into
:class:`DiskFullError`, whichever library met it: torch says only "file write failed", ffmpeg
exits with the system's words, OpenCV's video writer says nothing at all.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path


class DiskFullError(OSError):
    """No space left on the device (or the quota) while writing a file into ``folder``.

    An ``OSError`` with ``errno`` ENOSPC; ``folder`` and ``path`` (the file being written) are
    attributes, and ``str()`` is one line: ``"No space left on device writing into DIR"``.
    Raised before a run starts (:func:`vecsketch.export.require_free_space`), ``needed`` and
    ``free`` (bytes) say by how much it falls short; else they are None.
    """

    def __init__(self, folder: str | os.PathLike, path: str | os.PathLike | None = None, *,
                 needed: int | None = None, free: int | None = None) -> None:  # fmt: skip
        super().__init__(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path or folder))
        self.folder = Path(folder)
        self.path = Path(path) if path is not None else None
        self.needed, self.free = needed, free

    def __str__(self) -> str:
        if self.needed is not None and self.free is not None:
            return (f"No space left on device for {self.folder}: about {self.needed / 1e6:.1f} MB "
                    f"are needed, {self.free / 1e6:.1f} MB are free")  # fmt: skip
        return f"No space left on device writing into {self.folder}"

    def __reduce__(self):  # pickled across processes as it was made (not as a plain OSError)
        return (_rebuild, (self.folder, self.path, self.needed, self.free))


def _rebuild(folder, path, needed, free) -> DiskFullError:
    return DiskFullError(folder, path, needed=needed, free=free)


_FULL_ERRNOS = {errno.ENOSPC} | ({errno.EDQUOT} if hasattr(errno, "EDQUOT") else set())
_FULL_TEXT = (os.strerror(errno.ENOSPC).lower(), "disk quota exceeded")
#: A write that failed with less than this left in its file system failed for want of space
#: (torch reports a full disk only as "file write failed").
_NEARLY_FULL = 1 << 20


def space_left(folder: Path) -> int | None:
    """Bytes this process may still write in ``folder``'s file system (root may use the
    reserved blocks), or None when the platform cannot tell."""
    try:
        st = os.statvfs(folder)
    except (OSError, AttributeError):
        return None
    blocks = st.f_bfree if hasattr(os, "geteuid") and os.geteuid() == 0 else st.f_bavail
    return blocks * st.f_frsize


def failed_for_space(exc: BaseException, folder: Path) -> bool:
    """Whether a write into ``folder`` that raised ``exc`` failed because the disk is full: the
    errno (ENOSPC, EDQUOT) on it or on what caused it, the system's words for it in a writer's
    own message (ffmpeg), or (torch's "file write failed") hardly any space left. Call it
    before the failed write's temporary file is removed (removing it frees the space)."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in _FULL_ERRNOS:
            return True
        if any(t in str(e).lower() for t in _FULL_TEXT):
            return True
        e = e.__cause__ or e.__context__
    left = space_left(folder)
    return left is not None and left < _NEARLY_FULL

_HEAD_BYTES = 512


def describe_content(path: Path, kind: str, *, text_format: bool = False) -> str | None:
    """A phrase for content that is obviously not a ``kind``, or None when it may be one.

    ``"the file is empty (0 bytes)"``, ``"this looks like an HTML page, not a <kind> (a failed
    download?)"`` or, unless ``kind`` is itself a text format, ``"the file is text, not a <kind>
    (it begins '...')"``.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(_HEAD_BYTES)
    except OSError as exc:
        return f"it cannot be read ({exc.strerror or exc})"
    if not head:
        return "the file is empty (0 bytes)"
    start = head.lstrip(b"\xef\xbb\xbf \t\r\n").lower()
    if start.startswith((b"<!doctype", b"<html")):
        return f"this looks like an HTML page, not a {kind} (a failed download?)"
    if text_format:
        return None
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError as exc:
        if exc.start < len(head) - 3:  # not just a character cut at the 512-byte boundary
            return None
        text = head[: exc.start].decode("utf-8")
    if text and all(ch.isprintable() or ch in "\t\r\n" for ch in text):
        snippet = " ".join(text.split())[:40]
        return f"the file is text, not a {kind} (it begins {snippet!r})"
    return None


def torch_error_text(exc: BaseException) -> str:
    """``torch.load``'s complaint in one line, without its advice to load unsafely."""
    text = str(exc)
    if "WeightsUnpickler error:" in text:  # the part after torch's preamble about weights_only
        text = text.split("WeightsUnpickler error:", 1)[1]
    text = " ".join(text.split())
    for tail in (
        " Please use `torch.serialization",  # allowlisting globals: never suggested here
        " Check the documentation of torch.load",
        " This is an internal miniz error",
    ):
        text = text.split(tail, 1)[0]
    text = text.strip(" .")
    if not text or "weights_only" in text or "safe_globals" in text:
        return f"torch could not unpickle it ({type(exc).__name__})"
    return text

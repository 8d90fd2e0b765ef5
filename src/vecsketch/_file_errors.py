"""Saying in one line what is wrong with a file that could not be read.

Readers (checkpoints, CLIP weights, sketch videos) catch the exceptions a bad file produces and
raise a ``ValueError`` built from these phrases: what the file looks like (empty, an HTML page
from a failed download, text) and the reader's own complaint, cleaned of advice to load unsafely
(torch suggests ``weights_only=False`` or allowlisting globals; vecsketch never does either).
"""

from __future__ import annotations

from pathlib import Path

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

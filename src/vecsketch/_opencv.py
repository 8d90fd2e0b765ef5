"""The one lazy import of OpenCV, with the error that says how to install it.

OpenCV is a declared dependency, but a broken or missing install should fail with the command
that fixes it, naming what needed it, rather than with a bare ``ModuleNotFoundError`` from deep
inside a call. The import is lazy because ``import cv2`` costs a noticeable fraction of a second
and most of vecsketch never needs it.
"""

from __future__ import annotations

from types import ModuleType

__all__ = ["INSTALL", "require_cv2"]

#: What to run when OpenCV is missing (headless: no GUI libraries needed on servers).
INSTALL = "pip install opencv-python-headless"


def require_cv2(purpose: str) -> ModuleType:
    """The ``cv2`` module; an ImportError ``"<purpose> needs OpenCV: pip install ..."`` if absent.

    Args:
        purpose: what needs it, for the message (e.g. ``"optical flow"``).
    """
    try:
        import cv2
    except ImportError as exc:
        raise ImportError(f"{purpose} needs OpenCV: {INSTALL}") from exc
    return cv2

"""Crash-safe checkpoint files for long jobs (atlas training, sketch optimisation).

Files are written to a temporary name and renamed into place, so an interruption while saving
never leaves a truncated checkpoint behind, and read with ``torch.load(weights_only=True)`` so
that loading a file never executes code from it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from vecsketch.atomic import atomic_target


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> Path:
    """Atomically write ``state`` (tensors, numbers, strings, lists, dicts) to ``path``."""
    path = Path(path)
    with atomic_target(path) as tmp:
        torch.save(state, tmp)
    return path


def load_checkpoint(path: str | os.PathLike, map_location: Any = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` without executing any code."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # corrupted or foreign file
        raise ValueError(f"cannot read checkpoint {path}: {exc}") from exc
